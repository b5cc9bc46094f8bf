"""The llm service: LLM serving, embeddings and NL2FL (instruction to formal goal). It imports the
shared core and its own modules; others reach it through htnlift.llm.client."""
