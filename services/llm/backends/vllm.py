"""vLLM's in-process engine, for GPU hosts (`pip install htnlift[gpu]`). Constrained output
uses vLLM's structured outputs (a JSON schema or a choice list), and is checked like every
other backend's. Not importable on this CPU-only machine: the error says so."""

from __future__ import annotations

import json

from ...common.pb import llm_pb2
from . import BackendError, checked_output, constraint_of


class VllmBackend:
    name = "vllm"

    def __init__(self, model: str = "") -> None:
        try:
            from vllm import LLM, SamplingParams
        except ImportError:
            raise BackendError("vllm is not installed (a GPU host: pip install 'htnlift[gpu]')") from None
        if not model:
            raise BackendError("the vllm backend needs llm.model (a local model directory or HF id)")
        self._sampling = SamplingParams
        self.llm = LLM(model=model)

    def generate(self, req: llm_pb2.GenerateRequest) -> llm_pb2.GenerateResponse:
        node = constraint_of(req)
        kw = dict(
            max_tokens=int(req.max_tokens or 128),
            temperature=float(req.temperature),
            top_p=float(req.top_p or 1.0),
            stop=list(req.stop) or None,
            seed=int(req.seed) or None,
        )
        if node is not None:
            from vllm.sampling_params import StructuredOutputsParams

            kw["structured_outputs"] = (
                StructuredOutputsParams(json=json.loads(req.json_schema))
                if req.json_schema
                else StructuredOutputsParams(choice=list(req.choices))
            )
        params = self._sampling(**kw)
        if req.messages:
            out = self.llm.chat([{"role": m.role or "user", "content": m.content} for m in req.messages], params)[0]
        else:
            out = self.llm.generate([req.prompt], params)[0]
        comp = out.outputs[0]
        text = comp.text
        if node is not None:
            text = checked_output(node, text, "vllm")
        return llm_pb2.GenerateResponse(
            text=text,
            prompt_tokens=len(out.prompt_token_ids),
            completion_tokens=len(comp.token_ids),
            backend=self.name,
            finish_reason=comp.finish_reason or "stop",
        )
