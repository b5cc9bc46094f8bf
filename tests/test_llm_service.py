"""The llm service as its own process: SmolLM2 through the transformers backend with
constrained output, the openai backend against a running OpenAI-compatible endpoint (the first
service's HTTP face), embeddings, parsing, classification, bad input, metrics."""

from __future__ import annotations

import json
import urllib.request

import grpc
import numpy as np
import pytest

from htnlift.common.pb import llm_pb2
from htnlift.llm.client import RemoteLanguage
from htnlift.llm.constrained import accepts, compile_schema
from htnlift.llm.parsers import Instruction, InstructionError

from .alfred import needs_alfred
from .helpers import chat, serving_llm, spawn, stop, wait_serving, write_stack_config

pytestmark = [needs_alfred, pytest.mark.timeout(1200)]  # the first run trains the parser (minutes)
SCHEMA = {
    "type": "object",
    "properties": {
        "task_type": {"enum": ["pick_and_place_simple", "pick_heat_then_place_in_recep", "look_at_obj_in_light"]},
        "object": {"enum": ["Apple", "Mug", "Book"]},
        "sliced": {"type": "boolean"},
        "count": {"type": "integer"},
    },
}


@pytest.fixture(scope="module")
def llm(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("llm")
    with serving_llm(tmp) as (stub, cfg, path, openai_port):
        yield stub, cfg, tmp, path, openai_port


def test_transformers_backend_generates_and_keeps_to_the_schema(llm):
    stub, *_ = llm
    resp = stub.Generate(
        llm_pb2.GenerateRequest(
            messages=chat("Heat an apple in the microwave. Give the goal as JSON."),
            max_tokens=48,
            json_schema=json.dumps(SCHEMA),
        ),
        timeout=300,
    )
    assert resp.backend == "transformers" and accepts(compile_schema(SCHEMA), resp.text)
    assert set(json.loads(resp.text)) == set(SCHEMA["properties"])
    pick = stub.Generate(
        llm_pb2.GenerateRequest(
            messages=chat("Which is a fruit?"), max_tokens=8, choices=["Apple", "Mug", "Book"], temperature=0.8, seed=5
        ),
        timeout=120,
    )
    assert pick.text in ("Apple", "Mug", "Book")
    free = stub.Generate(llm_pb2.GenerateRequest(prompt="The kitchen has a", max_tokens=6), timeout=120)
    assert free.completion_tokens >= 1 and free.finish_reason in ("stop", "length")


def test_openai_backend_answers_through_a_running_endpoint(llm, tmp_path):
    """A second service with backend=openai, pointed at the first one's OpenAI-compatible API."""
    _, first, _, _, openai_port = llm
    path, cfg = write_stack_config(
        tmp_path,
        bus={"connect": list(first.bus.connect)},
        llm={"backend": "openai", "base_url": f"http://127.0.0.1:{openai_port}/v1"},
    )
    proc = spawn(["serve", "llm"], path, log=tmp_path / "llm-openai.log")
    try:
        wait_serving(cfg.llm.target, proc, timeout_s=60)
        remote = RemoteLanguage(cfg.llm.target)
        resp = remote.generate(
            llm_pb2.GenerateRequest(
                messages=chat("Give the goal as JSON: put a mug on the desk"),
                max_tokens=48,
                json_schema=json.dumps(SCHEMA),
            )
        )
        assert resp.backend == "openai" and accepts(compile_schema(SCHEMA), resp.text)
        pick = remote.generate(llm_pb2.GenerateRequest(prompt="Pick one:", max_tokens=8, choices=["Mug", "Book"]))
        assert pick.text in ("Mug", "Book")
    finally:
        stop(proc)


def test_embed_parse_and_classify(llm):
    _, cfg, *_ = llm
    remote = RemoteLanguage(cfg.llm.target)
    v = remote.embed(["put the apple in the fridge", "chill an apple", "turn on the lamp"])
    assert v.shape == (3, 384)
    assert np.allclose(np.linalg.norm(v, axis=1), 1, atol=1e-3)
    assert v[0] @ v[1] > v[0] @ v[2]
    result = remote.parse(
        Instruction(
            "Put a chilled apple on the counter.",
            ("Pick up the apple.", "Cool the apple in the fridge.", "Put the apple on the counter."),
        )
    )
    g = result.goal
    assert (g.task_type, g.object, g.parent) == ("pick_cool_then_place_in_recep", "Apple", "CounterTop")
    assert g.m_args[0] == "Apple" and 0 < g.confidence <= 1
    task_type, conf = remote.classify("Examine the book under the desk lamp.")
    assert task_type == "look_at_obj_in_light" and conf > 0.5


def test_bad_input_gets_a_clear_error_not_a_crash(llm):
    stub, cfg, *_ = llm
    remote = RemoteLanguage(cfg.llm.target)
    for ins, code in ((Instruction(""), "empty"), (Instruction("put " * 2000), "too_long")):
        with pytest.raises(InstructionError) as e:
            remote.parse(ins)
        assert e.value.code == code
    with pytest.raises(grpc.RpcError) as e:
        stub.Generate(llm_pb2.GenerateRequest(prompt="x", json_schema='{"type": "string", "pattern": "a"}'), timeout=30)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "bad_schema" in e.value.details()
    with pytest.raises(grpc.RpcError) as e:
        stub.ParseInstruction(llm_pb2.ParseInstructionRequest(goal="put it away", parser="nonsense"), timeout=30)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    odd = remote.parse(Instruction("Ponga la manzana lavada en el refrigerador, por favor."))
    assert odd.goal.confidence < 0.3
    # the service is still up
    assert remote.classify("Put the mug in the sink.")[0]


def test_metrics_count_requests_latency_and_tokens(llm):
    stub, cfg, *_ = llm
    stub.Generate(llm_pb2.GenerateRequest(prompt="Hello", max_tokens=3), timeout=120)
    text = urllib.request.urlopen(f"http://127.0.0.1:{cfg.llm.metrics_port}/metrics", timeout=5).read().decode()
    assert 'htnlift_llm_requests_total{backend="transformers",outcome="ok",rpc="Generate"}' in text
    assert "htnlift_llm_request_seconds_bucket" in text and "htnlift_llm_tokens_per_second_bucket" in text
    assert 'rpc="ParseInstruction"' in text


def test_hostile_generate_and_http_requests_are_refused_and_the_service_keeps_serving(llm, measured):
    """A schema nested 2,000 deep (once a RecursionError: UNKNOWN), one with a non-integer
    bound, a Content-Length of a terabyte or of letters: each a clear refusal, at once."""
    import http.client
    import time

    from htnlift.common.rpc import health_status

    stub, cfg, _, _, openai_port = llm

    def nested(depth: int) -> str:
        return '{"type":"array","items":' * depth + '{"type":"null"}' + "}" * depth

    for schema, words in [
        (nested(2_000), "nests too deep"),  # past the JSON reader's recursion
        (nested(20), "nests deeper"),  # past the compiler's own bound
        (nested(4_000), "longer than"),
        ('{"type":"array","items":{"type":"null"},"maxItems":"9"}', "maxItems"),
        ('{"type":"array","items":{"type":"null"},"maxItems":100000000}', "bounds"),
        (json.dumps({"enum": list(range(5000))}), "parts"),
    ]:
        with pytest.raises(grpc.RpcError) as err:
            stub.Generate(llm_pb2.GenerateRequest(prompt="x", max_tokens=4, json_schema=schema), timeout=30)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and words in err.value.details()
    for length, status in [("1000000000000", 413), ("-5", 413), ("abc", 400)]:
        conn = http.client.HTTPConnection("127.0.0.1", openai_port, timeout=10)
        start = time.perf_counter()
        conn.putrequest("POST", "/v1/chat/completions")
        conn.putheader("Content-Type", "application/json")
        conn.putheader("Content-Length", length)
        conn.endheaders()
        resp = conn.getresponse()
        assert resp.status == status and time.perf_counter() - start < 2.0
        conn.close()
    conn = http.client.HTTPConnection("127.0.0.1", openai_port, timeout=10)
    conn.request("POST", "/v1/chat/completions", body=b"[1, 2]", headers={"Content-Type": "application/json"})
    assert conn.getresponse().status == 400
    conn.close()
    assert health_status(cfg.llm.target, timeout_s=2) == "SERVING"
    measured(
        "Generate with json_schema nested 2,000 / 20 deep, too long, bad bounds, 5,000 enum values",
        "INVALID_ARGUMENT each (once UNKNOWN: RecursionError)",
    )
    measured(
        "OpenAI API: Content-Length 10^12, -5, letters; a JSON array body", "413, 413, 400, 400 within 2 s; SERVING"
    )


def test_a_generation_stops_at_its_callers_deadline_and_the_next_call_gets_the_model(llm, measured):
    """Issue 37, finding 3 at its cause: decoding ran deaf to the caller's deadline, under the one
    generation lock, so a call sent behind one its caller had given up on waited out the whole
    generation. Now the deadline is checked before each step and during a long vocabulary scan,
    and a call waits for the model no longer than its own deadline."""
    import threading
    import time

    stub, cfg, *_ = llm
    counting = llm_pb2.GenerateRequest(prompt="1, 2, 3, 4, 5, 6, 7, 8, 9, 10,", max_tokens=512)
    first: list[grpc.StatusCode] = []

    def long_call() -> None:
        try:
            stub.Generate(counting, timeout=1.0)
            first.append(grpc.StatusCode.OK)
        except grpc.RpcError as exc:
            first.append(exc.code())

    runner = threading.Thread(target=long_call)
    runner.start()
    time.sleep(0.3)  # the long call holds the model now
    start = time.perf_counter()
    short = stub.Generate(llm_pb2.GenerateRequest(prompt="The kitchen has a", max_tokens=1), timeout=30)
    waited = time.perf_counter() - start
    runner.join(30)
    assert first == [grpc.StatusCode.DEADLINE_EXCEEDED] and short.completion_tokens == 1
    # the long call's deadline was 0.7 s away: then one decoding step, and the short call's own step
    assert waited < 3.0, f"the 1-token call waited {waited:.1f} s behind a call whose caller gave up"
    with urllib.request.urlopen(f"http://127.0.0.1:{cfg.llm.metrics_port}/metrics", timeout=5) as resp:
        metrics = resp.read().decode()
    assert 'outcome="deadline"' in metrics
    measured(
        "a 512-token Generate with a 1 s deadline, a 1-token Generate sent 0.3 s after it",
        f"the first stopped at its deadline (DEADLINE_EXCEEDED); the second answered in {waited:.1f} s "
        "(78a2562: it waited out the whole generation)",
    )
