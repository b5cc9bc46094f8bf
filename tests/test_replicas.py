"""Planner replicas behind one client target: requests go round-robin over every replica that
is up (gRPC's round_robin policy, set on every channel), and a request a replica leaves when it
dies is retried on another, so an episode outlives one. Three real planner processes on
127.0.0.1 serving the learned domains, and a real router."""

from __future__ import annotations

import re
import threading
import time
import urllib.request

import pytest

from htnlift.common.config import load_config
from htnlift.common.goal import FormalGoal
from htnlift.controller.runtime import LocalStack
from htnlift.controller.scoring import run_scored_episode
from htnlift.planner.client import RemotePlanner
from htnlift.sim.knowledge import load_split
from htnlift.sim.oracle import Oracle

from .alfred import ALFRED_ROOT, VALID_SEEN, first_of, needs_alfred, world_of
from .helpers import (
    clean_env,
    ensure_trained_parser,
    free_port,
    learned_domains,
    spawn,
    stop,
    wait_serving,
    write_stack_config,
)

pytestmark = [needs_alfred, pytest.mark.xdist_group("replicas")]
REPLICAS = 3


def _searches(metrics_port: int) -> float:
    text = urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5).read().decode()
    return sum(float(n) for n in re.findall(r"^htnlift_planner_search_seconds_count\{[^}]*\} (\S+)$", text, re.M))


def _start_replicas(tmp_path, domains) -> tuple[list, object]:
    path, _ = write_stack_config(tmp_path, planner={"domains": str(domains), "backend": "inprocess"})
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
    return replicas, router


@pytest.fixture(scope="module")
def replicas(tmp_path_factory):
    """[(process, grpc port, metrics port)] of three planners, and the target naming them all.
    Each test kills one of its own: the first the first replica, the second the second."""
    replicas, router = _start_replicas(tmp_path_factory.mktemp("replicas"), learned_domains())
    try:
        for proc, grpc_port, _ in replicas:
            wait_serving(f"127.0.0.1:{grpc_port}", proc, timeout_s=120)
        yield replicas, "ipv4:" + ",".join(f"127.0.0.1:{port}" for _, port, _ in replicas)
    finally:
        for proc, *_ in replicas:
            stop(proc)
        stop(router)


def test_requests_spread_over_every_replica_and_outlive_one_killed(replicas, measured):
    replicas, target = replicas
    traj = first_of("pick_and_place_simple", lambda t: not t.pddl_params.object_sliced)
    goal = FormalGoal.from_trajectory(traj)
    scene = Oracle(world_of(traj), goal).scene_description()
    planner = RemotePlanner(target, retry_s=15)
    try:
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
    finally:
        planner.close()
    measured(
        f"{3 * REPLICAS} plans over {REPLICAS} planner replicas, then {4 * REPLICAS} with one killed",
        f"searches per replica {served}; all {4 * REPLICAS} answered, the others' searches then {after}",
    )


def test_an_episode_planning_on_the_replicas_outlives_one_killed_as_it_plans(replicas):
    """The episode's first plan request is sent just after a replica died (round-robin may pick
    it: the channel has not seen it go); the episode ends as the same episode in-process does."""
    victim = 1  # the first test killed the first
    replicas, target = replicas
    ensure_trained_parser()
    trajs, kb = load_split(VALID_SEEN, ALFRED_ROOT, load_config(None).cache_path)
    traj = next(t for t in trajs if t.task_type == "pick_and_place_simple")
    local = LocalStack(load_config(None), learned_domains())
    try:
        here = run_scored_episode(traj, 0, kb, local.make_runtime)
        remote = RemotePlanner(target, retry_s=15)
        planned = local.planner
        killed = []

        class KillFirst:
            """The replicas, with one of them killed as the episode's first plan goes out."""

            def __getattr__(self, name):
                return getattr(remote, name)

            def plan(self, *args, **kwargs):
                if not killed:
                    replicas[victim][0].kill()
                    replicas[victim][0].wait(timeout=10)
                    killed.append(time.monotonic())
                return remote.plan(*args, **kwargs)

        local.planner = KillFirst()
        try:
            there = run_scored_episode(traj, 0, kb, local.make_runtime)
        finally:
            local.planner = planned
            remote.close()
    finally:
        local.close()
    assert killed, "the episode never planned"
    assert there.success and there.plan == here.plan and there.actions == here.actions, there.reason
