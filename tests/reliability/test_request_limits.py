"""Requests that name paths or sizes, and more requests than a service runs at once: a scene
path outside the configured roots, a device, a FIFO, an oversized file, a symlink out, absurd
step budgets are each refused with INVALID_ARGUMENT and a reason code; sixteen concurrent
maximum-size planner requests get RESOURCE_EXHAUSTED beyond what runs, while health answers in
under a second throughout."""

from __future__ import annotations

import os
import time
from pathlib import Path

import grpc

from htnlift.common.alfred import load_ontology
from htnlift.common.goal import FormalGoal
from htnlift.common.pb import controller_pb2, controller_pb2_grpc, planner_pb2, planner_pb2_grpc
from htnlift.common.rpc import health_status
from htnlift.sim.oracle import Oracle

from ..alfred import ALFRED_ROOT, first_of, needs_alfred, world_of
from ..helpers import burst, spawn, stop, tally, wait_serving, write_stack_config
from ..planner_domains import write_domains

pytestmark = needs_alfred


def test_run_episode_paths_and_budgets_are_confined(tmp_path, measured):
    traj = first_of("pick_and_place_simple")
    scene = Path(traj.path).parent
    own = tmp_path / "scenes"
    (own / "big").mkdir(parents=True)
    cap = os.path.getsize(traj.path) + 100  # the honest scene fits; the padded copy does not
    (own / "big" / "traj_data.json").write_text(Path(traj.path).read_text() + " " * 10_000)
    os.mkfifo(own / "fifo")
    (own / "out").symlink_to("/etc")
    (own / "empty").mkdir()  # a data_dir with no trajectories: once UNKNOWN, naming the server's path
    path, cfg = write_stack_config(
        tmp_path,
        request_roots=[str(ALFRED_ROOT), str(own)],
        controller={"max_scene_bytes": cap, "max_steps": 3000},
    )
    router = spawn(["router"], path, log=tmp_path / "router.log")
    proc = spawn(["serve", "controller"], path, log=tmp_path / "controller.log")
    try:
        wait_serving(cfg.controller.target, proc)
        req = controller_pb2.RunEpisodeRequest
        cases = [
            (req(scene_path="/dev/zero"), "outside_roots"),
            (req(scene_path="/etc/passwd"), "outside_roots"),
            (req(scene_path=str(ALFRED_ROOT / ".." / ".." / "etc" / "passwd")), "outside_roots"),
            (req(scene_path=str(own / "out" / "passwd")), "outside_roots"),  # a symlink out of the root
            (req(scene_path=str(own / "fifo")), "not_a_file"),
            (req(scene_path=str(own / "big")), "too_large"),
            (req(scene_path=str(own / "nothing")), "not_found"),
            (req(scene_path=str(scene), max_steps=2**32 - 1), "too_large"),
            (req(scene_path=str(scene), max_failures=2**31), "too_large"),
            (req(scene_path=str(scene), explore_steps=10**9), "too_large"),
            (req(scene_path=str(scene), data_dir="/"), "outside_roots"),
            (req(scene_path=str(scene), data_dir=str(scene / "traj_data.json")), "not_a_directory"),
            (req(scene_path=str(scene), data_dir=str(own / "empty")), "bad_data_dir"),
            (req(scene_path=str(scene), perception="maskrcnn"), "bad_perception"),
            (req(scene_path=str(scene), perception="x" * 10_000), "bad_perception"),
        ]
        with grpc.insecure_channel(cfg.controller.target) as ch:
            stub = controller_pb2_grpc.ControllerStub(ch)
            for request, code in cases:
                start = time.perf_counter()
                try:
                    stub.RunEpisode(request, timeout=10)
                    raise AssertionError(f"{request} was accepted")
                except grpc.RpcError as exc:
                    assert exc.code() == grpc.StatusCode.INVALID_ARGUMENT, (request, exc.details())
                    assert code in exc.details(), (request, exc.details())
                    assert str(tmp_path) not in exc.details(), exc.details()  # no server path (issue 37)
                assert time.perf_counter() - start < 2.0
                field = "scene_path" if request.scene_path != str(scene) else "budget, data_dir or perception"
                measured(
                    f"RunEpisode {field}: {str(request).strip().replace(chr(10), ', ')[:90]}",
                    f"INVALID_ARGUMENT {code}",
                )
        assert health_status(cfg.controller.target, timeout_s=2) == "SERVING"
    finally:
        stop(proc)
        stop(router)


def test_sixteen_maximum_size_requests_at_once_and_health_still_answers(tmp_path, measured):
    ont = load_ontology(ALFRED_ROOT)
    domains = write_domains(tmp_path / "domains" / "v1", ont, hard=True)
    path, cfg = write_stack_config(
        tmp_path, planner={"domains": str(domains), "backend": "inprocess", "max_concurrent": 2, "workers": 6}
    )
    router = spawn(["router"], path, log=tmp_path / "router.log")
    proc = spawn(["serve", "planner"], path, log=tmp_path / "planner.log")
    try:
        wait_serving(cfg.planner.target, proc, timeout_s=60)
        traj = first_of("pick_cool_then_place_in_recep", lambda t: not t.pddl_params.object_sliced)
        goal = FormalGoal.from_trajectory(traj)
        scene = Oracle(world_of(traj), goal).scene_description()
        req = planner_pb2.PlanRequest(goal=goal.to_proto(), scene=scene.to_proto(), timeout_s=3.0, backend="inprocess")
        for i in range(cfg.planner.max_objects - len(scene.objects)):  # the largest scene a request may send
            req.scene.objects.add(id=f"Apple|{i}", object_class="Apple", x=float(i % 40), y=0.0, z=float(i // 40))

        def largest_plan(ch: grpc.Channel) -> str:
            out = planner_pb2_grpc.PlannerStub(ch).Plan(req, timeout=30)
            return planner_pb2.PlanOutcome.Name(out.outcome)

        codes, health_s = burst(cfg.planner.target, largest_plan)
        assert len(codes) == 16 and "RESOURCE_EXHAUSTED" in codes, codes
        assert set(codes) <= {"RESOURCE_EXHAUSTED", "TIMEOUT", "PLAN", "UNSOLVABLE"}, codes
        assert health_s and max(health_s) < 1.0, health_s
        measured(
            "16 concurrent 2,000-object Plan requests",
            f"{tally(codes)}; health answered in at most {max(health_s) * 1000:.0f} ms",
        )
    finally:
        stop(proc)
        stop(router)
