"""Each service starts as its own process: health, reflection, /metrics, UNIMPLEMENTED RPCs,
and a clean stop on SIGTERM."""
from __future__ import annotations

import importlib
import urllib.request

import grpc
import pytest
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from services.common.config import SERVICE_NAMES
from services.common.rpc import health_status

from .helpers import spawn, stop, wait_serving

API = {"llm": "Llm", "vision": "Vision", "planner": "Planner", "controller": "Controller", "learner": "Learner"}
# RPCs whose domain logic has landed answer for real; the rest must say UNIMPLEMENTED.
IMPLEMENTED: dict[str, set[str]] = {"planner": {"Plan", "ListDomains"}, "learner": {"Status", "GetDomains"},
                                   "llm": {"Generate", "Embed", "ParseInstruction", "ClassifyTask"},
                                   "controller": {"RunEpisode"},
                                   "vision": {"GetMap", "GetInventory", "Reset"}}
NOT_CALLED = {("learner", "Learn")}  # would learn from all of train; tests/test_learner_pipeline.py runs it


def _reflected_services(target: str) -> set[str]:
    with grpc.insecure_channel(target) as ch:
        stub = reflection_pb2_grpc.ServerReflectionStub(ch)
        responses = stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=5)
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

        pb2 = importlib.import_module(f"services.common.pb.{name}_pb2")
        methods = pb2.DESCRIPTOR.services_by_name[API[name]].methods
        with grpc.insecure_channel(svc.target) as ch:
            for m in methods:
                if (name, m.name) in NOT_CALLED:
                    continue
                call = ch.unary_unary(f"/{full}/{m.name}", request_serializer=lambda x: x.SerializeToString(),
                                      response_deserializer=lambda b: b)
                request = getattr(pb2, m.input_type.name)()
                if m.name in IMPLEMENTED.get(name, set()):  # an empty request: answered, or refused as invalid
                    try:
                        call(request, timeout=10)
                    except grpc.RpcError as err:
                        assert err.code() != grpc.StatusCode.UNIMPLEMENTED, m.name
                    continue
                with pytest.raises(grpc.RpcError) as err:
                    call(request, timeout=5)
                assert err.value.code() == grpc.StatusCode.UNIMPLEMENTED, m.name

        metrics = urllib.request.urlopen(f"http://127.0.0.1:{svc.metrics_port}/metrics", timeout=5).read().decode()
        assert 'htnlift_service_up{instance=' in metrics and f'service="{name}"' in metrics
        assert "htnlift_rpc_requests_total{code=" in metrics
        if set(m.name for m in methods) - IMPLEMENTED.get(name, set()) - {m for n, m in NOT_CALLED if n == name}:
            assert 'htnlift_rpc_requests_total{code="UNIMPLEMENTED"' in metrics
    finally:
        assert stop(proc) == 0, (tmp_path / f"{name}.log").read_text()[-2000:]
    assert "stopped" in (tmp_path / f"{name}.log").read_text()
