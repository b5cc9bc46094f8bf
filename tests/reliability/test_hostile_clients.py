"""What one hostile client can still send (issue 37), refused at once with the process still
serving; each test runs in seconds, on real servers in this process (gRPC, HTTP):

- Generate's lists (choices, stop strings, messages) and Embed's and ParseInstruction's, capped
  in config.py (llm.max_*): a choice list is checked against every vocabulary token at each
  decoding step under the generation lock, so 10,000 choices once held it past every deadline.
- The OpenAI face: malformed bodies are a 400 (they dropped the connection with a traceback),
  a bearer key when one is configured, no binding beyond loopback without one, and a bound on
  connections (each had a thread of its own)."""

from __future__ import annotations

import http.client
import json
import socket
import time

import pytest

from htnlift.common.config import Config, ConfigError
from htnlift.common.contracts import Instruction, InstructionError
from htnlift.common.pb import llm_pb2
from htnlift.llm.engine import LanguageEngine
from htnlift.llm.openai_api import serve_openai

from ..helpers import free_port


@pytest.fixture
def engine():
    return LanguageEngine(Config())  # no model is loaded: every case here is refused before one is


@pytest.mark.parametrize(
    "request_, what",
    [
        (llm_pb2.GenerateRequest(prompt="x", choices=["a"] * 10_000), "10000 choices"),
        (llm_pb2.GenerateRequest(prompt="x", choices=["a" * 5000]), "choices is longer"),
        (llm_pb2.GenerateRequest(prompt="x", stop=["."] * 1000), "1000 stop strings"),
        (llm_pb2.GenerateRequest(prompt="x", stop=["." * 1000]), "stop strings is longer"),
        (llm_pb2.GenerateRequest(messages=[llm_pb2.ChatMessage(content="x")] * 1000), "1000 messages"),
    ],
)
def test_generate_lists_beyond_their_caps_are_refused_before_any_model_runs(engine, request_, what, measured):
    t = time.perf_counter()
    with pytest.raises(InstructionError, match=what) as err:
        engine.generate(request_)
    took = time.perf_counter() - t
    assert err.value.code == "too_long" and took < 1.0
    assert engine._backend is None  # refused before the backend was even built
    measured(
        f"Generate with {what.replace(' is longer', ' (one too long)')} (llm.max_* caps)",
        f"too_long in {took * 1000:.1f} ms, before any backend was built: {err.value}",
    )


def test_embed_and_parse_lists_beyond_their_caps_are_refused(engine, measured):
    cfg = engine.cfg
    with pytest.raises(InstructionError, match="texts"):
        engine.embed(["x"] * (cfg.max_embed_texts + 1))
    with pytest.raises(InstructionError, match="steps"):
        engine.parse(Instruction("put an apple away", ("go",) * (cfg.max_steps + 1)))
    with pytest.raises(InstructionError, match="scene classes"):
        engine.parse(Instruction("put an apple away", (), ("Apple",) * (cfg.max_scene_classes + 1)))
    measured(
        f"Embed of {cfg.max_embed_texts + 1} texts; ParseInstruction with {cfg.max_steps + 1} steps or "
        f"{cfg.max_scene_classes + 1} scene classes",
        "too_long, each before any model loads",
    )


def _post(port: int, path: str, body, headers=None) -> tuple[int, dict]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    raw = body if isinstance(body, bytes) else json.dumps(body).encode()
    conn.request("POST", path, raw, {"Content-Type": "application/json", **(headers or {})})
    resp = conn.getresponse()
    out = resp.status, json.loads(resp.read() or b"{}")
    conn.close()
    return out


def _get_models(port: int, headers=None) -> int:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.request("GET", "/v1/models", headers=headers or {})
    status = conn.getresponse().status
    conn.close()
    return status


@pytest.fixture
def openai(engine):
    port = free_port()
    server = serve_openai(engine, "127.0.0.1", port, max_connections=4)
    yield port
    server.shutdown()
    server.server_close()


@pytest.mark.parametrize(
    "body",
    [
        {"messages": ["x"]},
        {"messages": "x"},
        {"messages": [{"role": "user", "content": {"a": 1}}]},
        b'{"prompt": "x", "max_tokens": 1e400}',
        {"prompt": "x", "max_tokens": -1},
        {"prompt": "x", "temperature": "hot"},
        {"prompt": ["x"]},
        {"prompt": "x", "stop": [1, 2]},
        {"prompt": "x", "guided_choice": "ab"},
        {"prompt": "x", "guided_choice": ["a"] * 10_000},
        {"prompt": "x", "response_format": "json"},
    ],
)
def test_malformed_openai_bodies_are_a_400_and_the_face_keeps_serving(openai, body, measured):
    status, answer = _post(openai, "/v1/completions", body)
    assert status == 400 and answer["error"]["type"] == "invalid_request_error", answer
    assert _get_models(openai) == 200
    shown = body.decode() if isinstance(body, bytes) else json.dumps(body)
    measured(
        f"OpenAI face: POST /v1/completions {shown[:60]}{'...' if len(shown) > 60 else ''}",
        f"400 invalid_request_error ({answer['error'].get('message', '')[:80]}); the face still serving",
    )


def test_openai_connections_beyond_the_cap_get_503_without_a_thread(openai, measured):
    idle = [socket.create_connection(("127.0.0.1", openai), timeout=5) for _ in range(4)]
    try:
        time.sleep(0.3)  # each has its thread, waiting for a request line
        with socket.create_connection(("127.0.0.1", openai), timeout=5) as extra:
            assert extra.recv(100).startswith(b"HTTP/1.1 503")
    finally:
        for s in idle:
            s.close()
    time.sleep(0.3)
    assert _get_models(openai) == 200  # their slots came back
    measured(
        "OpenAI face: 4 idle connections (openai_max_connections 4), then a fifth",
        "the fifth answered 503 on the accepting thread; the slots came back when the 4 closed",
    )


def test_the_openai_face_takes_a_bearer_key_and_binds_beyond_loopback_only_with_one(engine, monkeypatch, measured):
    with pytest.raises(ConfigError, match="no key"):
        serve_openai(engine, "0.0.0.0", free_port())
    with pytest.raises(ConfigError, match="not set"):
        serve_openai(engine, "127.0.0.1", free_port(), key_env="HTNLIFT_TEST_NO_SUCH_KEY")
    monkeypatch.setenv("HTNLIFT_TEST_OPENAI_KEY", "s3cret")
    port = free_port()
    server = serve_openai(engine, "127.0.0.1", port, key_env="HTNLIFT_TEST_OPENAI_KEY")
    try:
        assert _get_models(port) == 401
        assert _get_models(port, {"Authorization": "Bearer wrong"}) == 401
        assert _get_models(port, {"Authorization": "Bearer s3cret"}) == 200
        status, _ = _post(port, "/v1/completions", {"prompt": "x"})
        assert status == 401
    finally:
        server.shutdown()
        server.server_close()
    measured(
        "OpenAI face bound to 0.0.0.0 with no key; requests without or with a wrong bearer key",
        "ConfigError at start (no binding beyond loopback without a key); 401, 401 (200 with the key)",
    )


def test_the_learner_remembers_a_bounded_number_of_jobs(measured):
    from htnlift.learner.service import forget_old_jobs

    jobs = {f"j{i}": {"state": "done" if i % 3 else "failed"} for i in range(100)}
    jobs["running"] = {"state": "running"}
    forget_old_jobs(jobs, 64)
    assert len(jobs) == 64 and "running" in jobs and "j99" in jobs and "j0" not in jobs  # the oldest went
    busy = {f"q{i}": {"state": "queued"} for i in range(5)}
    forget_old_jobs(busy, 2)
    assert len(busy) == 5  # unfinished jobs are never forgotten
    measured(
        "101 learner jobs kept under a cap of 64 (learner.max_jobs)",
        "64 kept, the oldest finished ones forgotten; unfinished jobs never",
    )


@pytest.mark.parametrize(
    "text, public",
    [
        (
            "/srv/htnlift/.htnlift/domains is neither a version nor a store",
            ".../domains is neither a version nor a store",
        ),
        ("cannot read /tmp/htnlift-panda-x1/plan.txt: gone", "cannot read .../plan.txt: gone"),
        ("scene '/data/alfred/x/traj_data.json': bad", "scene '.../traj_data.json': bad"),
        ("put apple/knife in 1/2 of http://host/x and a ~/y", "put apple/knife in 1/2 of http://host/x and a ~/y"),
        ("busy: 6 requests in flight", "busy: 6 requests in flight"),
    ],
)
def test_refusals_carry_no_absolute_server_path(text, public, measured):
    from htnlift.common.paths import public_text

    assert public_text(text) == public
    measured(f"a refusal's details: {text!r}", f"sent as {public!r}")


def test_a_path_outside_the_roots_is_refused_without_naming_them(tmp_path, measured):
    from htnlift.common.paths import PathRefused, confine

    root = tmp_path / "secret-root-dir"
    root.mkdir()
    with pytest.raises(PathRefused) as err:
        confine("/etc/passwd", [root])
    assert err.value.code == "outside_roots" and "secret-root-dir" not in str(err.value)
    measured("a data path of /etc/passwd, outside the allowed roots", f"{err.value} (no root named)")


def test_a_plans_reason_names_no_temp_or_server_path(measured):
    """A reader's error names the temporary file it read (/tmp/htnlift-hddl-*/domain.hddl):
    PlanResponse and PlanHDDLResponse reasons pass through public_reason."""
    from htnlift.common.contracts import PlanOutcome
    from htnlift.planner.convert import public_reason, to_response

    said = "unified-planning's HDDL reader refuses it: SyntaxError: /tmp/htnlift-hddl-k2j/domain.hddl, line 3"
    resp = to_response(PlanOutcome(outcome="ERROR", reason=said))
    assert resp.reason == "unified-planning's HDDL reader refuses it: SyntaxError: .../domain.hddl, line 3"
    assert len(public_reason("x" * 100_000)) < 2100
    measured(
        "a Plan or PlanHDDL reason naming the reader's temp file; a reason of 100,000 characters",
        f"{resp.reason!r}; clipped to {len(public_reason('x' * 100_000))} characters",
    )
