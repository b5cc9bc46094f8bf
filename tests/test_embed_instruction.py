"""The learner's `embed` encoder sends the dissertation's equation 2.4 instruction with every
method sentence: in the llm service's Embed request, and on to an OpenAI-compatible embedding
endpoint (an SFR or e5-mistral server). The endpoint here is a recording HTTP server on
127.0.0.1 standing for one (no such model runs on this machine); the llm service is real."""

from __future__ import annotations

import hashlib
import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import grpc
import numpy as np
import pytest

from htnlift.common.pb import llm_pb2, llm_pb2_grpc
from htnlift.learner.pipeline import LearnOptions, encode
from htnlift.llm.client import EMBED_INSTRUCTION, RemoteLanguage, instruct

from .helpers import spawn, stop, wait_serving, write_stack_config

SENTENCES = ["pick up the apple then put it in the fridge", "heat a mug in the microwave", "slice bread with a knife"]


class Endpoint(BaseHTTPRequestHandler):
    """POST /v1/embeddings: records each input and answers a vector made from its hash."""

    inputs: list[str] = []

    def do_POST(self):  # noqa: N802 (http.server's name)
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        Endpoint.inputs += body["input"]
        data = [
            {"index": i, "embedding": list(np.frombuffer(hashlib.sha256(t.encode()).digest(), np.uint8) / 255.0)}
            for i, t in enumerate(body["input"])
        ]
        out = json.dumps({"data": data, "model": body.get("model", "")}).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(out)))
        self.end_headers()
        self.wfile.write(out)

    def log_message(self, *args):
        pass


@pytest.fixture
def llm_with_endpoint(tmp_path):
    server = ThreadingHTTPServer(("127.0.0.1", 0), Endpoint)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    base_url = f"http://127.0.0.1:{server.server_address[1]}/v1"
    path, cfg = write_stack_config(tmp_path, llm={"embedder": "openai", "base_url": base_url, "embed_model": "sfr"})
    router = spawn(["router"], path, log=tmp_path / "router.log")
    llm = spawn(["serve", "llm"], path, log=tmp_path / "llm.log")
    Endpoint.inputs = []
    try:
        wait_serving(cfg.llm.target, llm, timeout_s=180)
        yield cfg
    finally:
        stop(llm)
        stop(router)
        server.shutdown()


@pytest.mark.timeout(300)
def test_the_embed_encoder_sends_equation_2_4_to_the_service_and_the_endpoint(llm_with_endpoint):
    cfg = llm_with_endpoint
    seen: list[str] = []
    remote = RemoteLanguage(cfg.llm.target)

    def embed_fn(texts, instruction=""):  # what `learn --encoder embed` gives the pipeline, observed
        seen.append(instruction)
        return remote.embed(texts, instruction)

    X = encode(list(SENTENCES), LearnOptions(encoder="embed", embed_fn=embed_fn))
    assert X.shape == (len(SENTENCES), 32)
    assert seen and all(i == EMBED_INSTRUCTION for i in seen)  # the Embed request's instruction
    # the endpoint got every sentence under the template: "Instruct: <task>\nQuery: <sentence>"
    assert sorted(Endpoint.inputs) == sorted(instruct(s, EMBED_INSTRUCTION) for s in SENTENCES)
    # a request without one reaches the endpoint as the bare text
    Endpoint.inputs = []
    with grpc.insecure_channel(cfg.llm.target) as ch:
        llm_pb2_grpc.LlmStub(ch).Embed(llm_pb2.EmbedRequest(texts=["x"]), timeout=30)
    assert Endpoint.inputs == ["x"]
