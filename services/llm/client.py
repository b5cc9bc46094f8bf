"""The llm service as other services and tools reach it: `local_language` (the in-process engine,
the default of every tool) or `RemoteLanguage` (the running service's RPCs); both satisfy
`common.contracts.Language`. The learner's encoders and method namer come from here too."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence

import grpc
import numpy as np

from ..common.contracts import Instruction, InstructionError, ParseResult, ServiceError
from ..common.goal import FormalGoal
from ..common.pb import llm_pb2, llm_pb2_grpc
from ..common.rpc import call, channel, link_of
from .embed import EMBED_INSTRUCTION, instruct, minilm_encoder
from .engine import LanguageEngine as local_language
from .method_encoder import trained_encoder as trained_method_encoder
from .nl2fl import MethodName, name_method
from .parsers import TEMPLATE_EXAMPLE, TEMPLATE_EXAMPLE_ANSWER, TEMPLATE_SYSTEM, llm_method_name

# what the LLM namer's answers depend on besides the model: a cache of its names is keyed by it
TEMPLATE_PROMPT = "|".join((TEMPLATE_SYSTEM, TEMPLATE_EXAMPLE, TEMPLATE_EXAMPLE_ANSWER))

__all__ = [
    "EMBED_INSTRUCTION",
    "ServiceError",
    "MethodName",
    "TEMPLATE_PROMPT",
    "llm_method_name",
    "RemoteLanguage",
    "instruct",
    "local_language",
    "minilm_encoder",
    "name_method",
    "remote_embedder",
    "trained_method_encoder",
]


def _instruction_error(exc: grpc.RpcError) -> Exception | None:
    if exc.code() != grpc.StatusCode.INVALID_ARGUMENT:
        return None
    code, _, message = (exc.details() or "").partition(": ")
    return InstructionError(code, message)


class RemoteLanguage:
    """generate / embed / parse / classify through the llm service's RPCs. A refused input is an
    InstructionError; every other failure a ServiceError naming the llm service, a transient one
    retried for retry_s first."""

    def __init__(self, target: str, timeout_s: float = 300.0, retry_s: float = 15.0) -> None:
        self.target, self.timeout_s, self.retry_s = target, timeout_s, retry_s
        self.stub = llm_pb2_grpc.LlmStub(channel(target))
        self.link = link_of(target)

    def _rpc(self, method: str, request):
        rpc = getattr(self.stub, method)
        return call(
            "llm", rpc, request, self.timeout_s, retry_s=self.retry_s, passthrough=_instruction_error, link=self.link
        )

    def generate(self, req: llm_pb2.GenerateRequest) -> llm_pb2.GenerateResponse:
        return self._rpc("Generate", req)

    def embed(self, texts: Sequence[str], instruction: str = "", batch: int = 256) -> np.ndarray:
        out = []
        for i in range(0, len(texts), batch):
            resp = self._rpc("Embed", llm_pb2.EmbedRequest(texts=list(texts[i : i + batch]), instruction=instruction))
            out += [list(v.values) for v in resp.vectors]
        return np.asarray(out, dtype=np.float32)

    def parse(self, ins: Instruction, parser: str = "") -> ParseResult:
        resp = self._rpc(
            "ParseInstruction",
            llm_pb2.ParseInstructionRequest(
                goal=ins.goal, steps=list(ins.steps), scene_classes=list(ins.scene_classes), parser=parser
            ),
        )
        return ParseResult(FormalGoal.from_proto(resp.goal), json.loads(resp.template_json or "{}"))

    def classify(self, goal: str, steps: Sequence[str] = ()) -> tuple[str, float]:
        resp = self._rpc("ClassifyTask", llm_pb2.ClassifyTaskRequest(goal=goal, steps=list(steps)))
        return resp.task_type, resp.confidence


def remote_embedder(target: str, instruction: str = "", batch: int = 256) -> Callable[[Sequence[str]], np.ndarray]:
    """Sentences -> vectors through the llm service's Embed RPC (the learner's `embed` encoder)."""
    remote = RemoteLanguage(target)
    return lambda texts: remote.embed(texts, instruction, batch)
