"""An OpenAI-compatible HTTP face of the llm service (`llm.openai_port`, off when 0), so
clients written for OpenAI's API (and another htnlift stack's `openai` backend) can use the
stack's model: /v1/chat/completions, /v1/completions (with `response_format` JSON schemas and
vLLM's `guided_choice`), /v1/embeddings, /v1/models.

Hardened (issue 37, finding 12): with a key (llm.openai_key_env names the variable holding it)
every request must carry `Authorization: Bearer <key>`, and without one the face binds only a
loopback address; at most llm.openai_max_connections connections are served at once (more are
answered 503 and closed, before a thread is started for them); a body that is not what the API
takes is answered 400, never a dropped connection with a traceback."""

from __future__ import annotations

import hmac
import ipaddress
import json
import math
import os
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from ..common.config import ConfigError
from ..common.contracts import InstructionError
from ..common.logs import clip
from ..common.pb import llm_pb2
from ..common.rpc import after
from .backends import BackendError
from .constrained import SchemaError


def _number(body: dict, key: str, default: float, lo: float, hi: float, integer: bool = False) -> float:
    """body[key] as a finite number in [lo, hi] (ValueError otherwise: 1e400 is inf in JSON)."""
    value = body.get(key)
    if value is None:
        return default
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{key} must be a finite number")
    if not lo <= value <= hi or (integer and value != int(value)):
        raise ValueError(f"{key} must be {'an integer' if integer else 'a number'} from {lo:g} to {hi:g}")
    return int(value) if integer else float(value)


def _strings(value, key: str, one_ok: bool = True) -> list[str]:
    items = [value] if isinstance(value, str) and one_ok else value
    if not isinstance(items, list) or not all(isinstance(s, str) for s in items):
        raise ValueError(f"{key} must be {'a string or ' if one_ok else ''}a list of strings")
    return items


def request_of(body: dict) -> llm_pb2.GenerateRequest:
    """The GenerateRequest of an OpenAI request body; ValueError naming the field it cannot take."""
    req = llm_pb2.GenerateRequest(
        max_tokens=_number(body, "max_tokens", 128, 1, 2**31 - 1, integer=True),
        temperature=_number(body, "temperature", 0.0, 0.0, 2.0),
        top_p=_number(body, "top_p", 1.0, 0.0, 1.0),
        seed=_number(body, "seed", 0, 0, 2**63 - 1, integer=True),
    )
    req.stop.extend(_strings(body.get("stop") or [], "stop"))
    if "messages" in body:
        messages = body["messages"]
        if not isinstance(messages, list) or not all(isinstance(m, dict) for m in messages):
            raise ValueError("messages must be a list of objects with a role and a content")
        for m in messages:
            role, content = m.get("role", "user"), m.get("content", "")
            if not isinstance(role, str) or not isinstance(content, str):
                raise ValueError("a message's role and content must be strings")
            req.messages.append(llm_pb2.ChatMessage(role=role, content=content))
    else:
        prompt = body.get("prompt", "")
        if not isinstance(prompt, str):
            raise ValueError("prompt must be a string")
        req.prompt = prompt
    fmt = body.get("response_format") or {}
    if not isinstance(fmt, dict) or not isinstance(fmt.get("json_schema") or {}, dict):
        raise ValueError("response_format must be an object")
    if fmt.get("type") == "json_schema":
        req.json_schema = json.dumps((fmt.get("json_schema") or {}).get("schema", {}))
    if body.get("guided_choice"):
        req.choices.extend(_strings(body["guided_choice"], "guided_choice", one_ok=False))
    return req


MAX_BODY_BYTES = 1024 * 1024  # a request body; an instruction is at most llm.max_input_chars


_BUSY_BODY = b'{"error": {"message": "too many connections", "type": "busy"}}'
_BUSY = (
    b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\nConnection: close\r\n"
    + f"Content-Length: {len(_BUSY_BODY)}\r\n\r\n".encode()
    + _BUSY_BODY
)


def _loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class _BoundedServer(ThreadingHTTPServer):
    """A thread per connection, at most max_connections at once: one more is answered 503 and
    closed on the accepting thread, so a flood of connections starts no threads."""

    daemon_threads = True
    max_connections = 16

    def server_activate(self) -> None:
        super().server_activate()
        self._slots = threading.BoundedSemaphore(self.max_connections)

    def process_request(self, request, client_address) -> None:
        if not self._slots.acquire(blocking=False):
            try:
                request.sendall(_BUSY)
            except OSError:
                pass
            self.shutdown_request(request)
            return
        super().process_request(request, client_address)

    def process_request_thread(self, request, client_address) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._slots.release()


def embeddings_response(engine, body: dict) -> dict:
    """/v1/embeddings: the body's `input` texts embedded."""
    vecs = engine.embed(_strings(body.get("input", []), "input"))
    data = [{"object": "embedding", "index": i, "embedding": v.tolist()} for i, v in enumerate(vecs)]
    return {"object": "list", "model": engine.embedder().name, "data": data}


def completion_response(engine, body: dict, chat: bool) -> dict:
    """/v1/chat/completions (chat) or /v1/completions: one choice, generated by the engine."""
    resp = engine.generate(request_of(body), rpc="openai")
    if chat:
        choice: dict = {"index": 0, "message": {"role": "assistant", "content": resp.text}}
    else:
        choice = {"index": 0, "text": resp.text}
    choice["finish_reason"] = resp.finish_reason
    return {
        "id": f"htnlift-{time.time_ns()}",
        "object": "chat.completion" if chat else "text_completion",
        "model": resp.backend,
        "choices": [choice],
        "usage": {
            "prompt_tokens": resp.prompt_tokens,
            "completion_tokens": resp.completion_tokens,
            "total_tokens": resp.prompt_tokens + resp.completion_tokens,
        },
    }


def serve_openai(
    engine, host: str, port: int, key_env: str = "", max_connections: int = 16, read_timeout_s: float = 10.0
) -> ThreadingHTTPServer:
    """Serve the API on host:port in a thread. key_env: the environment variable holding the
    bearer key every request must carry; without a key, only a loopback host may be bound.
    A request's line, headers and body must all have arrived within read_timeout_s of its
    start (and an idle connection's next request within it), or the connection is closed: a
    client dripping a byte at a time holds no slot longer."""
    key = os.environ.get(key_env, "") if key_env else ""
    if key_env and not key:
        raise ConfigError(f"llm.openai_key_env names {key_env}, which is not set: the OpenAI API has no key")
    if not key and not _loopback(host):
        raise ConfigError(
            f"the OpenAI API would bind {host} with no key: set llm.openai_key_env (a bearer key) or bind loopback"
        )
    expected = f"Bearer {key}".encode()

    class Handler(BaseHTTPRequestHandler):
        timeout = 30  # a client that sends nothing for this long loses its connection (and thread)

        def log_message(self, *args) -> None:  # requests are counted by the engine's metrics instead
            pass

        def handle_one_request(self) -> None:
            self._read_done = after(read_timeout_s, self._cut)  # the whole request read, not each recv
            try:
                super().handle_one_request()
            finally:
                self._read_done()

        def _cut(self) -> None:
            self.close_connection = True
            try:
                self.connection.shutdown(socket.SHUT_RDWR)  # wakes the read; the connection ends
            except OSError:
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

        def _authorised(self) -> bool:
            if not key or hmac.compare_digest(self.headers.get("Authorization", "").encode(), expected):
                return True
            self.close_connection = True
            self._error(401, "a bearer key is needed (Authorization: Bearer ...)", "invalid_api_key")
            return False

        def do_GET(self) -> None:
            self._read_done()  # the request is read: what it asks may take its time
            if not self._authorised():
                return
            if self.path.rstrip("/") == "/v1/models":
                self._send(200, {"object": "list", "data": [{"id": engine.backend_name, "object": "model"}]})
            else:
                self._send(404, {"error": {"message": f"no route {clip(self.path, 100)}"}})

        def do_POST(self) -> None:
            if not self._authorised():
                return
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
                raw = self.rfile.read(length)
                self._read_done()  # read in time: generating may take longer
                if len(raw) < length:
                    return  # cut at the read deadline: nothing to answer on a closed connection
                body = json.loads(raw or b"{}")
                if not isinstance(body, dict):
                    raise ValueError("the body must be a JSON object")
                route = self.path.rstrip("/")
                if route == "/v1/embeddings":
                    self._send(200, embeddings_response(engine, body))
                elif route in ("/v1/chat/completions", "/v1/completions"):
                    self._send(200, completion_response(engine, body, chat=route.endswith("chat/completions")))
                else:
                    self._send(404, {"error": {"message": f"no route {clip(self.path, 100)}"}})
            except (json.JSONDecodeError, InstructionError, SchemaError, ValueError, TypeError, RecursionError) as exc:
                self._send(400, {"error": {"message": clip(exc), "type": "invalid_request_error"}})
            except BackendError as exc:
                self._send(503, {"error": {"message": clip(exc), "type": "backend_error"}})

    server_class = type("OpenAIServer", (_BoundedServer,), {"max_connections": max(max_connections, 1)})
    server = server_class((host, port), Handler)
    threading.Thread(target=server.serve_forever, name="openai-api", daemon=True).start()
    return server
