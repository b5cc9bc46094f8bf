"""The running llm service behind plain functions, for tools pointed at the stack."""
from __future__ import annotations

from typing import Callable, Sequence

import grpc
import numpy as np

from ..common.pb import llm_pb2, llm_pb2_grpc
from ..common.rpc import channel


class LlmServiceError(RuntimeError):
    pass


def remote_embedder(target: str, instruction: str = "", batch: int = 256) -> Callable[[Sequence[str]], np.ndarray]:
    """Sentences -> vectors through the llm service's Embed RPC."""
    stub = llm_pb2_grpc.LlmStub(channel(target))

    def encode(texts: Sequence[str]) -> np.ndarray:
        out = []
        for i in range(0, len(texts), batch):
            try:
                resp = stub.Embed(llm_pb2.EmbedRequest(texts=list(texts[i:i + batch]), instruction=instruction), timeout=300)
            except grpc.RpcError as exc:
                raise LlmServiceError(f"llm service at {target}: {exc.code().name} {exc.details()}") from None
            out += [list(v.values) for v in resp.vectors]
        return np.asarray(out, dtype=np.float32)
    return encode
