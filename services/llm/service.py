"""The llm service process: protos/llm.proto over the LanguageEngine. Models load in the
background at start, so health answers at once and the first request waits for them."""

from __future__ import annotations

import json
import threading

import grpc

from ..common.contracts import Instruction, InstructionError
from ..common.pb import llm_pb2, llm_pb2_grpc
from ..common.rpc import registration
from ..common.service import ServiceContext, ServiceSpec
from .backends import BackendError
from .constrained import SchemaError
from .engine import LanguageEngine


class LlmServicer(llm_pb2_grpc.LlmServicer):
    def __init__(self, engine: LanguageEngine) -> None:
        self.engine = engine

    def _call(self, context, fn):
        try:
            return fn()
        except InstructionError as exc:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"{exc.code}: {exc}")
        except SchemaError as exc:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"bad_schema: {exc}")
        except BackendError as exc:
            context.abort(grpc.StatusCode.UNAVAILABLE, f"backend: {exc}")
        except FileNotFoundError as exc:
            context.abort(grpc.StatusCode.FAILED_PRECONDITION, str(exc))

    def Generate(self, request, context):
        return self._call(context, lambda: self.engine.generate(request))

    def Embed(self, request, context):
        def run():
            vectors = self.engine.embed(list(request.texts), request.instruction)
            return llm_pb2.EmbedResponse(
                vectors=[llm_pb2.Vector(values=v.tolist()) for v in vectors], model=self.engine.embedder().name
            )

        return self._call(context, run)

    def ParseInstruction(self, request, context):
        def run():
            ins = Instruction(request.goal, tuple(request.steps), tuple(request.scene_classes))
            result = self.engine.parse(ins, request.parser)
            return llm_pb2.ParseInstructionResponse(
                goal=result.goal.to_proto(),
                parser=request.parser or self.engine.cfg.parser,
                template_json=json.dumps(result.template, default=str),
            )

        return self._call(context, run)

    def ClassifyTask(self, request, context):
        def run():
            task_type, confidence = self.engine.classify(request.goal, list(request.steps))
            return llm_pb2.ClassifyTaskResponse(task_type=task_type, confidence=confidence)

        return self._call(context, run)


def build(ctx: ServiceContext):
    engine = LanguageEngine(ctx.config)

    def warm() -> None:  # load the default parser, so the first instruction is fast
        try:
            engine.parser()
            if engine.cfg.backend == "vllm":  # its engine compiles for minutes: at start, not on a first request
                _ = engine.backend
        except Exception as exc:  # noqa: BLE001  logged: the RPCs report it to callers
            ctx.log.error("language models could not be loaded", extra={"error": str(exc)})

    threading.Thread(target=warm, name="llm-warm", daemon=True).start()
    if ctx.config.llm.openai_port:
        from .openai_api import serve_openai

        cfg = ctx.config.llm
        server = serve_openai(
            engine, cfg.host, cfg.openai_port, cfg.openai_key_env, cfg.openai_max_connections, cfg.openai_read_timeout_s
        )
        ctx.on_stop.append(server.server_close)  # run after shutdown (hooks run in reverse): the socket freed
        ctx.on_stop.append(server.shutdown)
        ctx.log.info("OpenAI-compatible API", extra={"port": ctx.config.llm.openai_port})
    return [registration(llm_pb2, llm_pb2_grpc, "Llm", LlmServicer(engine))]


SPEC = ServiceSpec("llm", build, dependencies=())
