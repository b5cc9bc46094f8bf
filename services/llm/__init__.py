"""LLM serving and NL2FL: Generate, Embed, ParseInstruction, ClassifyTask."""
