"""The planner service process: its gRPC API is protos/planner.proto."""
from __future__ import annotations

from ..common.pb import planner_pb2, planner_pb2_grpc
from ..common.rpc import registration
from ..common.service import ServiceSpec

SPEC = ServiceSpec("planner", lambda ctx: [registration(planner_pb2, planner_pb2_grpc, "Planner")], dependencies=())
