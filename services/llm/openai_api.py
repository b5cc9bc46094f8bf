"""An OpenAI-compatible HTTP face of the llm service (`llm.openai_port`, off when 0), so
clients written for OpenAI's API (and another htnlift stack's `openai` backend) can use the
stack's model: /v1/chat/completions, /v1/completions (with `response_format` JSON schemas and
vLLM's `guided_choice`), /v1/embeddings, /v1/models."""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from ..common.contracts import InstructionError
from ..common.pb import llm_pb2
from .backends import BackendError
from .constrained import SchemaError


def request_of(body: dict) -> llm_pb2.GenerateRequest:
    req = llm_pb2.GenerateRequest(
        max_tokens=int(body.get("max_tokens") or 128),
        temperature=float(body.get("temperature") or 0.0),
        top_p=float(body.get("top_p") or 1.0),
        seed=int(body.get("seed") or 0),
    )
    stop = body.get("stop") or []
    req.stop.extend([stop] if isinstance(stop, str) else list(stop))
    if "messages" in body:
        req.messages.extend(
            llm_pb2.ChatMessage(role=str(m.get("role", "user")), content=str(m.get("content", "")))
            for m in body["messages"]
        )
    else:
        req.prompt = str(body.get("prompt", ""))
    fmt = body.get("response_format") or {}
    if fmt.get("type") == "json_schema":
        req.json_schema = json.dumps((fmt.get("json_schema") or {}).get("schema", {}))
    if body.get("guided_choice"):
        req.choices.extend(map(str, body["guided_choice"]))
    return req


MAX_BODY_BYTES = 1024 * 1024  # a request body; an instruction is at most llm.max_input_chars


def serve_openai(engine, host: str, port: int) -> ThreadingHTTPServer:
    class Handler(BaseHTTPRequestHandler):
        timeout = 30  # a client that sends nothing for this long loses its connection (and thread)

        def log_message(self, *args) -> None:  # requests are counted by the engine's metrics instead
            pass

        def _send(self, code: int, data: dict) -> None:
            raw = json.dumps(data).encode()
            self.send_response(code)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(raw)))
            self.end_headers()
            self.wfile.write(raw)

        def _error(self, code: int, message: str, kind: str) -> None:
            self._send(code, {"error": {"message": message, "type": kind}})

        def do_GET(self) -> None:
            if self.path.rstrip("/") == "/v1/models":
                self._send(200, {"object": "list", "data": [{"id": engine.backend_name, "object": "model"}]})
            else:
                self._send(404, {"error": {"message": f"no route {self.path}"}})

        def do_POST(self) -> None:
            try:
                length = int(self.headers.get("Content-Length", "0"))
            except ValueError:
                self._error(400, "Content-Length is not a number", "invalid_request_error")
                return
            if length < 0 or length > MAX_BODY_BYTES:
                self.close_connection = True  # the body is not read: the connection cannot be reused
                self._error(413, f"a body of at most {MAX_BODY_BYTES} bytes", "too_large")
                return
            try:
                body = json.loads(self.rfile.read(length) or b"{}")
                if not isinstance(body, dict):
                    raise ValueError("the body must be a JSON object")
                route = self.path.rstrip("/")
                if route == "/v1/embeddings":
                    texts = body.get("input", [])
                    texts = [texts] if isinstance(texts, str) else list(texts)
                    vecs = engine.embed(texts)
                    self._send(
                        200,
                        {
                            "object": "list",
                            "model": engine.embedder().name,
                            "data": [
                                {"object": "embedding", "index": i, "embedding": v.tolist()} for i, v in enumerate(vecs)
                            ],
                        },
                    )
                    return
                if route not in ("/v1/chat/completions", "/v1/completions"):
                    self._send(404, {"error": {"message": f"no route {self.path}"}})
                    return
                resp = engine.generate(request_of(body), rpc="openai")
                chat = route.endswith("chat/completions")
                choice = (
                    {"index": 0, "message": {"role": "assistant", "content": resp.text}}
                    if chat
                    else {"index": 0, "text": resp.text}
                )
                choice["finish_reason"] = resp.finish_reason
                self._send(
                    200,
                    {
                        "id": f"htnlift-{time.time_ns()}",
                        "object": "chat.completion" if chat else "text_completion",
                        "model": resp.backend,
                        "choices": [choice],
                        "usage": {
                            "prompt_tokens": resp.prompt_tokens,
                            "completion_tokens": resp.completion_tokens,
                            "total_tokens": resp.prompt_tokens + resp.completion_tokens,
                        },
                    },
                )
            except (json.JSONDecodeError, InstructionError, SchemaError, ValueError, TypeError, RecursionError) as exc:
                self._send(400, {"error": {"message": str(exc), "type": "invalid_request_error"}})
            except BackendError as exc:
                self._send(503, {"error": {"message": str(exc), "type": "backend_error"}})

    server = ThreadingHTTPServer((host, port), Handler)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, name="openai-api", daemon=True).start()
    return server
