"""The learner service process: its gRPC API is protos/learner.proto."""
from __future__ import annotations

from ..common.pb import learner_pb2, learner_pb2_grpc
from ..common.rpc import registration
from ..common.service import ServiceSpec

SPEC = ServiceSpec("learner", lambda ctx: [registration(learner_pb2, learner_pb2_grpc, "Learner")], dependencies=())
