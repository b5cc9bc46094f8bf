"""LLM keyphrases for method sentences (dissertation 4.7.1 after Viswanathan et al. 2024): the
dissertation's few-shot prompt asks for the unique action of a sentence as a JSON list; the
answer is constrained to a short list of short strings, and cached per model and sentence, so a
rerun asks nothing twice. The keyphrases are appended to the sentence before encoding."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Sequence
from pathlib import Path

from ..common.json_cache import fill_cache, read_json_cache
from ..common.pb import llm_pb2

PROMPT = """What is the unique action between each of these sentences? For a given user query, provide a comprehensive set of keyphrases that could describe this query's intent. These keyphrases should be distinct from those that might describe queries with different intents. Generate the set of keyphrases as a JSON-formatted list.

Query: "put GotoLocation PickupObject GotoLocation SliceObject GotoLocation PutObject GotoLocation PickupObject GotoLocation CoolObject GotoLocation PutObject."

Keyphrases: ["Cool", "cool object"]

Query: "examine GotoLocation PickupObject GotoLocation ToggleObject"

Keyphrases: ["Toggle", "examine object"]

Query: "heat GotoLocation PickupObject GotoLocation SliceObject GotoLocation PutObject GotoLocation PickupObject GotoLocation HeatObject GotoLocation PutObject."

Keyphrases: ["Heat", "heat object"]

Query: "{query}"

Keyphrases: """
SCHEMA = {"type": "array", "items": {"type": "string", "maxLength": 24}, "minItems": 1, "maxItems": 4}
GenerateFn = Callable[[llm_pb2.GenerateRequest], llm_pb2.GenerateResponse]


def keyphrase_request(sentence: str) -> llm_pb2.GenerateRequest:
    return llm_pb2.GenerateRequest(
        prompt=PROMPT.replace("{query}", sentence), max_tokens=40, temperature=0.0, json_schema=json.dumps(SCHEMA)
    )


def keyphrases(
    sentences: Sequence[str],
    generate: GenerateFn,
    cache_file: Path | None = None,
    progress: bool = False,
    concurrency: int = 1,
) -> dict[str, list[str]]:
    """sentence -> keyphrases for the distinct sentences, from the cache where it has them."""
    cache: dict[str, list[str]] = read_json_cache(cache_file) or {}

    def ask(s: str) -> list[str]:
        return [k.strip() for k in json.loads(generate(keyphrase_request(s)).text) if k.strip()]

    fill_cache(
        sentences,
        ask,
        cache,
        cache_file,
        concurrency=concurrency,
        desc="keyphrases",
        progress=progress,
        valid=lambda v: isinstance(v, list) and all(isinstance(k, str) for k in v),
    )
    return {s: cache[s] for s in sentences}


def cache_file_for(cache_dir: Path, model: str, variation: str) -> Path:
    tag = hashlib.sha256(f"{model}|{PROMPT}|{json.dumps(SCHEMA)}".encode()).hexdigest()[:12]
    return Path(cache_dir) / f"keyphrases-{variation}-{tag}.json"
