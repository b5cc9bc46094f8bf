"""The controller service process: its gRPC API is protos/controller.proto."""
from __future__ import annotations

from ..common.pb import controller_pb2, controller_pb2_grpc
from ..common.rpc import registration
from ..common.service import ServiceSpec

SPEC = ServiceSpec("controller", lambda ctx: [registration(controller_pb2, controller_pb2_grpc, "Controller")], dependencies=("llm", "vision", "planner"))
