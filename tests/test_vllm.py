"""The llm service with llm.backend=vllm: vLLM's real engine (its CPU build here) serving
SmolLM2-135M-Instruct. Generate keeps to a JSON schema and to a choice list (checked by the
project's automaton), greedy text equals the transformers backend's on the same tokens,
concurrent requests are answered together, and ParseInstruction --parser llm and the
OpenAI-compatible face work through it. Runs where the extra is installed (`make test-vllm`)."""

from __future__ import annotations

import json
import urllib.request
from concurrent.futures import ThreadPoolExecutor

import pytest

from htnlift.common.pb import llm_pb2
from htnlift.llm.constrained import accepts, compile_schema

from .alfred import needs_alfred
from .helpers import chat, serving_llm

vllm = pytest.importorskip("vllm", reason="vLLM is not installed here: `make test-vllm` installs it and runs these")
pytestmark = [needs_alfred, pytest.mark.timeout(1200)]  # the first start compiles the model (minutes)
SCHEMA = {
    "type": "object",
    "properties": {
        "action": {"enum": ["PickupObject", "PutObject", "HeatObject"]},
        "object": {"type": "string", "maxLength": 24},
        "sliced": {"type": "boolean"},
        "count": {"type": "integer"},
    },
}


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    with serving_llm(tmp_path_factory.mktemp("vllm"), timeout_s=900, backend="vllm", workers=20) as (
        stub,
        cfg,
        _p,
        port,
    ):
        # health answers while the engine still compiles (minutes on a loaded two-core machine), and
        # the first constrained request builds the grammar's token tables: both before the tests,
        # whose deadlines then time answers, not the start
        warm = llm_pb2.GenerateRequest(prompt="Hello", max_tokens=1, choices=["Apple", "Mug"], temperature=0.0)
        stub.Generate(warm, timeout=900)
        yield stub, cfg, port


def test_generate_keeps_to_a_schema_and_to_choices(service):
    stub, *_ = service
    resp = stub.Generate(
        llm_pb2.GenerateRequest(
            messages=chat("Heat an apple in the microwave. Give the action as JSON."),
            max_tokens=64,
            json_schema=json.dumps(SCHEMA),
        ),
        timeout=300,
    )
    assert resp.backend == "vllm", resp
    assert accepts(compile_schema(SCHEMA), resp.text), resp.text
    assert set(json.loads(resp.text)) == set(SCHEMA["properties"])
    short = stub.Generate(  # a budget too small for the document: ended as the transformers backend ends it
        llm_pb2.GenerateRequest(
            messages=chat("Heat an apple in the microwave. Give the action as JSON."),
            max_tokens=6,
            json_schema=json.dumps(SCHEMA),
        ),
        timeout=300,
    )
    assert short.finish_reason == "length" and accepts(compile_schema(SCHEMA), short.text), short.text
    pick = stub.Generate(
        llm_pb2.GenerateRequest(
            messages=chat("Which is a fruit?"), max_tokens=8, choices=["Apple", "Mug", "Book"], temperature=0.8, seed=5
        ),
        timeout=120,
    )
    assert pick.text in ("Apple", "Mug", "Book")


def test_greedy_text_equals_the_transformers_backend(service):
    from htnlift.llm.backends.local import TransformersBackend

    stub, cfg, _ = service
    req = llm_pb2.GenerateRequest(prompt="The capital of France is", max_tokens=12, temperature=0.0)
    served = stub.Generate(req, timeout=120)
    local = TransformersBackend("", cfg.cache_path).generate(req)
    assert served.text.strip() == local.text.strip(), (served.text, local.text)


def _batch_histogram(metrics_port: int) -> dict[str, float]:
    """htnlift_llm_batch_requests's cumulative buckets ('le' to count) and its count, from /metrics."""
    text = urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5).read().decode()
    out = {}
    for line in text.splitlines():
        if line.startswith('htnlift_llm_batch_requests_bucket{le="'):
            out[line.split('"')[1]] = float(line.rsplit(" ", 1)[1])
        elif line.startswith("htnlift_llm_batch_requests_count"):
            out["count"] = float(line.rsplit(" ", 1)[1])
    return out


def test_concurrent_requests_share_the_engine(service):
    """Sixteen requests at once are advanced together in the engine's steps, not one after another
    (judged by the batch sizes the engine reports, not by wall clock, which a loaded machine skews)."""
    stub, cfg, _ = service
    req = llm_pb2.GenerateRequest(prompt="A robot in a kitchen", max_tokens=32, temperature=0.0)
    one = stub.Generate(req, timeout=120)
    before = _batch_histogram(cfg.llm.metrics_port)
    with ThreadPoolExecutor(16) as pool:
        outs = list(pool.map(lambda _i: stub.Generate(req, timeout=300), range(16)))
    after = _batch_histogram(cfg.llm.metrics_port)
    # (greedy text may differ in a batch: a batch's reductions round differently in bfloat16)
    assert all(o.completion_tokens >= 1 and o.backend == "vllm" for o in [one, *outs])
    steps = after["count"] - before["count"]
    steps_of_more_than_4 = steps - (after["4.0"] - before["4.0"])
    # one after another would be 16 x 32 steps of one request each; together, most steps carry many
    assert steps < 16 * 32 / 2 and steps_of_more_than_4 >= 16, (before, after)


def test_parse_instruction_with_the_llm_parser(service):
    stub, *_ = service
    out = stub.ParseInstruction(
        llm_pb2.ParseInstructionRequest(goal="Put a chilled apple on the counter.", parser="llm"), timeout=600
    )
    assert out.parser == "llm" and out.goal.task_type, out


def test_openai_compatible_face(service):
    _, _, port = service
    body = json.dumps(
        {"messages": [{"role": "user", "content": "Name a fruit."}], "max_tokens": 8, "temperature": 0}
    ).encode()
    req = urllib.request.Request(
        f"http://127.0.0.1:{port}/v1/chat/completions", data=body, headers={"Content-Type": "application/json"}
    )
    with urllib.request.urlopen(req, timeout=120) as resp:
        answer = json.loads(resp.read())
    assert answer["choices"][0]["message"]["content"].strip()
