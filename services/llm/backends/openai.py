"""Any OpenAI-compatible HTTP endpoint (a vLLM server, Ollama, llama.cpp's server) by base URL.
Constrained output goes as the endpoint's structured output (`response_format` with a JSON
schema; vLLM's `guided_choice` for a list), and the answer is checked against the same
automaton the local backend decodes with: an endpoint that ignores the constraint gets a clear
error, never a string outside the schema."""

from __future__ import annotations

import json
import os
import urllib.error
import urllib.request

from ...common.pb import llm_pb2
from . import BackendError, checked_output, constraint_of


def post_json(url: str, body: dict, api_key: str = "", timeout_s: float = 120.0) -> dict:
    headers = {"Content-Type": "application/json"}
    if api_key:
        headers["Authorization"] = f"Bearer {api_key}"
    req = urllib.request.Request(url, data=json.dumps(body).encode(), headers=headers, method="POST")
    try:
        with urllib.request.urlopen(req, timeout=timeout_s) as resp:
            return json.loads(resp.read())
    except urllib.error.HTTPError as exc:
        raise BackendError(f"{url}: HTTP {exc.code} {exc.read()[:200]!r}") from None
    except (urllib.error.URLError, TimeoutError, ConnectionError) as exc:
        raise BackendError(f"{url}: {exc}") from None
    except json.JSONDecodeError:
        raise BackendError(f"{url}: the answer is not JSON") from None


class OpenAIBackend:
    name = "openai"

    def __init__(self, base_url: str, model: str = "", api_key_env: str = "OPENAI_API_KEY") -> None:
        if not base_url:
            raise BackendError("the openai backend needs llm.base_url (e.g. http://127.0.0.1:8000/v1)")
        self.base_url = base_url.rstrip("/")
        self.model = model or "default"
        self.api_key = os.environ.get(api_key_env, "")

    def generate(self, req: llm_pb2.GenerateRequest) -> llm_pb2.GenerateResponse:
        node = constraint_of(req)
        body: dict = {
            "model": self.model,
            "max_tokens": int(req.max_tokens or 128),
            "temperature": float(req.temperature),
            "top_p": float(req.top_p or 1.0),
        }
        if req.seed:
            body["seed"] = int(req.seed)
        if req.stop:
            body["stop"] = list(req.stop)
        if req.json_schema:
            body["response_format"] = {
                "type": "json_schema",
                "json_schema": {"name": "output", "schema": json.loads(req.json_schema), "strict": True},
            }
        elif req.choices:
            body["guided_choice"] = list(req.choices)
        if req.messages:
            body["messages"] = [{"role": m.role or "user", "content": m.content} for m in req.messages]
            data = post_json(f"{self.base_url}/chat/completions", body, self.api_key)
            extract = lambda c: (c.get("message") or {}).get("content") or ""  # noqa: E731
        else:
            body["prompt"] = req.prompt
            data = post_json(f"{self.base_url}/completions", body, self.api_key)
            extract = lambda c: c.get("text") or ""  # noqa: E731
        try:
            choice = data["choices"][0]
            text = extract(choice)
        except (KeyError, IndexError, TypeError):
            raise BackendError(f"{self.base_url}: unexpected answer {str(data)[:200]}") from None
        if node is not None:
            text = checked_output(node, text, self.base_url, cut_off=choice.get("finish_reason") == "length")
        usage = data.get("usage") or {}
        return llm_pb2.GenerateResponse(
            text=text,
            prompt_tokens=int(usage.get("prompt_tokens", 0)),
            completion_tokens=int(usage.get("completion_tokens", 0)),
            backend=self.name,
            finish_reason=str(choice.get("finish_reason") or "stop"),
        )

    def embed(self, texts: list[str], model: str) -> list[list[float]]:
        data = post_json(f"{self.base_url}/embeddings", {"model": model or self.model, "input": texts}, self.api_key)
        try:
            return [d["embedding"] for d in sorted(data["data"], key=lambda d: d["index"])]
        except (KeyError, TypeError):
            raise BackendError(f"{self.base_url}: unexpected embeddings answer {str(data)[:200]}") from None
