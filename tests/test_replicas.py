"""Planner replicas behind one client target: requests go round-robin over every replica that
is up (gRPC's round_robin policy, set on every channel), and a request a replica leaves when it
dies is retried on another. Three real planner processes on 127.0.0.1 and a real router."""

from __future__ import annotations

import re
import threading
import time
import urllib.request

from htnlift.common.alfred import load_ontology
from htnlift.common.goal import FormalGoal
from htnlift.planner.client import RemotePlanner
from htnlift.sim.oracle import Oracle

from .alfred import ALFRED_ROOT, first_of, needs_alfred, world_of
from .helpers import clean_env, free_port, spawn, stop, wait_serving, write_stack_config
from .planner_domains import write_store_version

pytestmark = needs_alfred
REPLICAS = 3


def _searches(metrics_port: int) -> float:
    text = urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5).read().decode()
    return sum(float(n) for n in re.findall(r"^htnlift_planner_search_seconds_count\{[^}]*\} (\S+)$", text, re.M))


def test_requests_spread_over_every_replica_and_outlive_one_killed(tmp_path, measured):
    store = tmp_path / "domains"
    write_store_version(store, load_ontology(ALFRED_ROOT))
    path, cfg = write_stack_config(tmp_path, planner={"domains": str(store), "backend": "inprocess"})
    router = spawn(["router"], path, log=tmp_path / "router.log")
    replicas = []
    for i in range(REPLICAS):
        grpc_port, metrics_port = free_port(), free_port()
        env = clean_env(
            HTNLIFT_PLANNER__GRPC_PORT=str(grpc_port),
            HTNLIFT_PLANNER__METRICS_PORT=str(metrics_port),
            HTNLIFT_PLANNER__HEALTH_PORT=str(free_port()),
        )
        proc = spawn(["serve", "planner"], path, env=env, log=tmp_path / f"planner{i}.log")
        replicas.append((proc, grpc_port, metrics_port))
    planner = None
    try:
        for proc, grpc_port, _ in replicas:
            wait_serving(f"127.0.0.1:{grpc_port}", proc, timeout_s=60)
        traj = first_of("pick_and_place_simple", lambda t: not t.pddl_params.object_sliced)
        goal = FormalGoal.from_trajectory(traj)
        scene = Oracle(world_of(traj), goal).scene_description()
        planner = RemotePlanner("ipv4:" + ",".join(f"127.0.0.1:{port}" for _, port, _ in replicas), retry_s=15)
        for _ in range(3 * REPLICAS):
            assert planner.plan(goal, scene).outcome == "PLAN"
        served = [_searches(metrics_port) for *_, metrics_port in replicas]
        assert all(n >= 1 for n in served), f"searches per replica {served}: a replica got no traffic"

        # one replica killed while requests go on: every request is answered by the others
        outcomes: list[str] = []

        def requests() -> None:
            for _ in range(4 * REPLICAS):
                outcomes.append(planner.plan(goal, scene).outcome)

        worker = threading.Thread(target=requests)
        worker.start()
        time.sleep(0.3)
        replicas[0][0].kill()
        worker.join(timeout=120)
        assert outcomes == ["PLAN"] * 4 * REPLICAS, outcomes
        after = [_searches(metrics_port) for *_, metrics_port in replicas[1:]]
        measured(
            f"{3 * REPLICAS} plans over {REPLICAS} planner replicas, then {4 * REPLICAS} with one killed",
            f"searches per replica {served}; all {4 * REPLICAS} answered, the others' searches then {after}",
        )
    finally:
        if planner is not None:
            planner.close()
        for proc, *_ in replicas:
            stop(proc)
        stop(router)
