"""The vision service process: its gRPC API is protos/vision.proto."""
from __future__ import annotations

from ..common.pb import vision_pb2, vision_pb2_grpc
from ..common.rpc import registration
from ..common.service import ServiceSpec

SPEC = ServiceSpec("vision", lambda ctx: [registration(vision_pb2, vision_pb2_grpc, "Vision")], dependencies=())
