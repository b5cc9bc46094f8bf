"""Each service starts as its own process: health, reflection, /metrics, every RPC of its proto
answered (an empty request is answered or refused as invalid, never UNIMPLEMENTED), and a clean
stop on SIGTERM."""

from __future__ import annotations

import importlib
import urllib.request

import grpc
import pytest
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from htnlift.common.config import SERVICE_NAMES
from htnlift.common.rpc import health_status

from .helpers import spawn, stop, wait_serving

API = {"llm": "Llm", "vision": "Vision", "planner": "Planner", "controller": "Controller", "learner": "Learner"}
NOT_CALLED = {("learner", "Learn")}  # would learn from all of train; tests/test_learner_pipeline.py runs it


def _reflected_services(target: str) -> set[str]:
    with grpc.insecure_channel(target) as ch:
        stub = reflection_pb2_grpc.ServerReflectionStub(ch)
        responses = stub.ServerReflectionInfo(
            iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=5
        )
        return {s.name for r in responses for s in r.list_services_response.service}


@pytest.mark.parametrize("name", SERVICE_NAMES)
def test_service_process(name, stack_config, router, tmp_path):
    path, cfg = stack_config
    svc = cfg.service(name)
    proc = spawn(["serve", name], path, log=tmp_path / f"{name}.log")
    try:
        wait_serving(svc.target, proc)
        full = f"htnlift.v1.{API[name]}"
        assert health_status(svc.target, service=full) == "SERVING"
        assert {full, "grpc.health.v1.Health"} <= _reflected_services(svc.target)

        pb2 = importlib.import_module(f"htnlift.common.pb.{name}_pb2")
        methods = pb2.DESCRIPTOR.services_by_name[API[name]].methods
        with grpc.insecure_channel(svc.target) as ch:
            for m in methods:
                if (name, m.name) in NOT_CALLED:
                    continue
                call = ch.unary_unary(
                    f"/{full}/{m.name}",
                    request_serializer=lambda x: x.SerializeToString(),
                    response_deserializer=lambda b: b,
                )
                request = getattr(pb2, m.input_type.name)()
                try:
                    call(request, timeout=10)
                except grpc.RpcError as err:
                    assert err.code() != grpc.StatusCode.UNIMPLEMENTED, m.name

        metrics = urllib.request.urlopen(f"http://127.0.0.1:{svc.metrics_port}/metrics", timeout=5).read().decode()
        assert "htnlift_service_up{instance=" in metrics and f'service="{name}"' in metrics
        assert "htnlift_rpc_requests_total{code=" in metrics
        assert 'code="UNIMPLEMENTED"' not in metrics
    finally:
        assert stop(proc) == 0, (tmp_path / f"{name}.log").read_text()[-2000:]
    assert "stopped" in (tmp_path / f"{name}.log").read_text()
