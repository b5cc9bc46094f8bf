"""Text generation backends behind one interface. Every backend takes the protobuf
GenerateRequest and answers a GenerateResponse, so the service, the tools and the tests speak
the same contract; constrained output (json_schema or choices) is guaranteed by every backend:
locally by constrained decoding, remotely by the endpoint's structured output and a check."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Protocol

from ...common.pb import llm_pb2
from .. import constrained
from ..constrained import SchemaError, choices_node, compile_schema


class BackendError(RuntimeError):
    """The backend cannot answer (not installed, endpoint down, model missing)."""


class GenerateBackend(Protocol):
    name: str

    def generate(self, req: llm_pb2.GenerateRequest) -> llm_pb2.GenerateResponse: ...


MAX_SCHEMA_CHARS = 64 * 1024


def constraint_of(req: llm_pb2.GenerateRequest):
    """The compiled constraint of a request, or None. SchemaError on a bad schema."""
    if req.json_schema and req.choices:
        raise SchemaError("give json_schema or choices, not both")
    if req.json_schema:
        if len(req.json_schema) > MAX_SCHEMA_CHARS:
            raise SchemaError(f"json_schema is longer than {MAX_SCHEMA_CHARS} characters")
        try:
            schema = json.loads(req.json_schema)
        except json.JSONDecodeError as exc:
            raise SchemaError(f"json_schema is not JSON: {exc}") from None
        except RecursionError:
            raise SchemaError("json_schema nests too deep") from None
        return compile_schema(schema)
    if req.choices:
        return choices_node(list(req.choices))
    return None


def prompt_token_ids(tokenizer, req: llm_pb2.GenerateRequest) -> list[int]:
    """The request's prompt as token ids: its chat messages through the model's chat template
    (with the assistant's turn opened), else its plain prompt. One rendering for every local
    backend, so they see the same tokens."""
    if req.messages:
        msgs = [{"role": m.role or "user", "content": m.content} for m in req.messages]
        ids = tokenizer.apply_chat_template(msgs, add_generation_prompt=True, tokenize=True)
        if hasattr(ids, "input_ids") or isinstance(ids, dict):
            ids = ids["input_ids"]
        return list(ids)
    return list(tokenizer(req.prompt)["input_ids"])


def checked_output(node, text: str, source: str, cut_off: bool = False) -> str:
    """A remote backend's answer held to the constraint: compacted JSON if that is what the
    endpoint sent with spaces or escapes; one cut off by its token budget finished as the
    transformers backend finishes it; else a BackendError."""
    text = text.strip()
    if cut_off and node is not None:
        text = constrained.finish(node, text) or text
    if node is None or constrained.accepts(node, text):
        return text
    try:
        text = json.dumps(json.loads(text), separators=(",", ":"), ensure_ascii=False)  # "\u0101" -> "ā"
    except json.JSONDecodeError:
        pass
    if not constrained.accepts(node, text):
        raise BackendError(f"{source} ignored the output constraint: {text[:120]!r}")
    return text


def make_backend(
    name: str,
    model: str = "",
    base_url: str = "",
    api_key_env: str = "OPENAI_API_KEY",
    cache_dir: Path | None = None,
    vllm_compile: str = "auto",
) -> GenerateBackend:
    if name == "transformers":
        from .local import TransformersBackend

        return TransformersBackend(model, cache_dir)
    if name == "vllm":
        from .vllm import VllmBackend

        return VllmBackend(model, cache_dir, compile=vllm_compile)
    if name == "openai":
        from .openai import OpenAIBackend

        return OpenAIBackend(base_url, model, api_key_env)
    raise BackendError(f"unknown llm backend {name!r}; backends are transformers, vllm, openai")
