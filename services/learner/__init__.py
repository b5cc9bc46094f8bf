"""The learner service: offline learning of generalized HTN domains from demonstrations. It imports
the shared core, its own modules and htnlift.llm.client (NL2FL names, embeddings)."""
