"""Limits of the planner service. Deadlines no request can disable: NaN and negative timeouts
are refused (INVALID_ARGUMENT), inf and huge ones are clamped to planner.max_timeout_s on every
backend, and no search outlives its deadline by more than 0.5 s. A scene larger than
planner.max_objects is refused."""

from __future__ import annotations

import math
import time

import grpc
import pytest

from htnlift.common.alfred import load_ontology
from htnlift.common.goal import FormalGoal
from htnlift.common.pb import planner_pb2, planner_pb2_grpc
from htnlift.planner.backends.panda import find_panda
from htnlift.sim.oracle import Oracle

from ..alfred import ALFRED_ROOT, first_of, needs_alfred, world_of
from ..helpers import spawn, stop, wait_serving, write_stack_config
from ..planner_domains import write_domains

pytestmark = needs_alfred
MAX_TIMEOUT_S = 1.5
BACKENDS = ["inprocess", "aries"] + (["panda"] if find_panda() else [])


@pytest.fixture(scope="module")
def planner(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("deadlines")
    write_domains(tmp / "domains" / "v1", load_ontology(ALFRED_ROOT), hard=True)
    path, cfg = write_stack_config(
        tmp, planner={"domains": str(tmp / "domains" / "v1"), "max_timeout_s": MAX_TIMEOUT_S, "max_concurrent": 2}
    )
    router = spawn(["router"], path, log=tmp / "router.log")
    proc = spawn(["serve", "planner"], path, log=tmp / "planner.log")
    try:
        wait_serving(cfg.planner.target, proc, timeout_s=60)
        with grpc.insecure_channel(cfg.planner.target) as ch:
            yield planner_pb2_grpc.PlannerStub(ch)
    finally:
        stop(proc)
        stop(router)


def _hard(timeout_s: float, backend: str) -> planner_pb2.PlanRequest:
    traj = first_of("pick_cool_then_place_in_recep", lambda t: not t.pddl_params.object_sliced)
    goal = FormalGoal.from_trajectory(traj)
    scene = Oracle(world_of(traj), goal).scene_description()
    return planner_pb2.PlanRequest(goal=goal.to_proto(), scene=scene.to_proto(), timeout_s=timeout_s, backend=backend)


@pytest.mark.parametrize("timeout_s", [math.nan, -1.0, -math.inf])
def test_nan_and_negative_timeouts_are_refused(planner, timeout_s, measured):
    with pytest.raises(grpc.RpcError) as err:
        planner.Plan(_hard(timeout_s, "inprocess"), timeout=10)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "timeout_s" in err.value.details()
    measured(f"Plan with timeout_s={timeout_s}", "INVALID_ARGUMENT")


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("timeout_s", [math.inf, 1e12])
def test_unbounded_timeouts_are_clamped_to_the_maximum(planner, backend, timeout_s, measured):
    start = time.perf_counter()
    out = planner.Plan(_hard(timeout_s, backend), timeout=60)  # no gRPC deadline to lean on
    took = time.perf_counter() - start
    assert out.backend == backend
    assert took < MAX_TIMEOUT_S + 0.5, (out.outcome, out.reason, took)
    measured(
        f"{backend}: a hard search with timeout_s={timeout_s:g} (max_timeout_s {MAX_TIMEOUT_S})",
        f"{planner_pb2.PlanOutcome.Name(out.outcome)} after {took:.2f} s",
    )
    if out.outcome == planner_pb2.TIMEOUT:
        assert f"{MAX_TIMEOUT_S:.3g} s" in out.reason


def test_a_50k_object_scene_is_refused_and_the_planner_keeps_serving(planner, measured):
    req = _hard(1.0, "inprocess")
    for i in range(50_000):
        req.scene.objects.add(id=f"Apple|{i}", object_class="Apple", x=0.0, y=0.0, z=0.0)
    start = time.perf_counter()
    with pytest.raises(grpc.RpcError) as err:
        planner.Plan(req, timeout=30)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "too_many_objects" in err.value.details()
    took = time.perf_counter() - start
    assert took < 2.0
    measured(
        "a Plan request with a 50,000-object scene",
        f"INVALID_ARGUMENT too_many_objects in {took:.2f} s; the next request served",
    )
    ok = planner.Plan(_hard(0.2, "inprocess"), timeout=10)
    assert ok.outcome in (planner_pb2.TIMEOUT, planner_pb2.PLAN, planner_pb2.UNSOLVABLE)
