"""The llm service process: its gRPC API is protos/llm.proto."""
from __future__ import annotations

from ..common.pb import llm_pb2, llm_pb2_grpc
from ..common.rpc import registration
from ..common.service import ServiceSpec

SPEC = ServiceSpec("llm", lambda ctx: [registration(llm_pb2, llm_pb2_grpc, "Llm")], dependencies=())
