"""A fleet on one stack: four robots (four controller processes, each its own robot's scenes),
two planner replicas searching with PANDA behind one round-robin address, two vision shards
(two robots each), one llm and a router, all on 127.0.0.1, watched by a real Prometheus.

Each robot runs two episodes; one planner is killed while they run. Every episode ends as the
same episode does in-process, both planners and both vision shards served requests, and
Prometheus holds each replica's searches with backend="panda"."""

from __future__ import annotations

import json
import subprocess
import threading
from pathlib import Path

import grpc
import pytest

from htnlift.common.config import load_config
from htnlift.common.pb import controller_pb2, controller_pb2_grpc
from htnlift.controller.runtime import LocalStack
from htnlift.controller.scoring import run_scored_episode
from htnlift.evaluation.episodes import episodes_of
from htnlift.planner.backends.panda import find_panda
from htnlift.sim.knowledge import load_split

from . import helpers as h
from .alfred import ALFRED_ROOT, VALID_SEEN, needs_alfred
from .test_prometheus import _query, _ready, needs_prometheus
from .test_vision_shards import SHARDS, four_robots

needs_panda = pytest.mark.skipif(find_panda() is None, reason="PANDA's binaries are missing: run `make panda`")
pytestmark = [needs_alfred, needs_panda, needs_prometheus, pytest.mark.timeout(1500)]
PLANNERS = 2
EPISODES_PER_ROBOT = 2  # a robot's channel alternates between the replicas: both see its plans
PLAN_DEADLINE_S = 60
COMPARED = ("success", "goal_condition", "failure_stage", "goal", "plan", "steps", "failures", "actions")


def _ports() -> dict[str, int]:
    return {"grpc": h.free_port(), "metrics": h.free_port(), "health": h.free_port()}


def _env(service: str, ports: dict[str, int], **extra: str) -> dict[str, str]:
    s = service.upper()
    return h.clean_env(
        **{f"HTNLIFT_{s}__{k.upper()}_PORT": str(v) for k, v in ports.items()},
        **extra,
    )


def _prometheus(tmp: Path, targets: dict[str, list[int]]) -> tuple[subprocess.Popen, int]:
    """Prometheus scraping each service's replicas (their metrics ports) every second."""
    jobs = [
        {
            "job_name": f"htnlift-{name}",
            "static_configs": [{"targets": [f"127.0.0.1:{p}" for p in ports], "labels": {"service": name}}],
        }
        for name, ports in targets.items()
    ]
    return h.start_prometheus(
        tmp, {"global": {"scrape_interval": "1s", "evaluation_interval": "1s"}, "scrape_configs": jobs}
    )


def _by_instance(port: int, expr: str) -> dict[str, float]:
    return {r["metric"]["instance"]: float(r["value"][1]) for r in _query(port, expr)}


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    h.ensure_trained_parser()
    tmp = tmp_path_factory.mktemp("fleet")
    robots = four_robots()
    planners = [_ports() for _ in range(PLANNERS)]
    visions = [_ports() for _ in range(SHARDS)]
    controllers = {r: _ports() for r in robots}
    path, cfg = h.write_stack_config(
        tmp,
        alfred_root=str(ALFRED_ROOT),
        fleet={"robots": robots},
        planner={
            "domains": str(h.learned_domains()),
            "backend": "panda",
            # long enough that load never turns a plan into a timeout: outcomes must not hinge on it
            "timeout_s": PLAN_DEADLINE_S,
            # the controllers' one address for both replicas (gRPC's round_robin over the list)
            "address": "ipv4:" + ",".join(f"127.0.0.1:{p['grpc']}" for p in planners),
        },
        vision={"shards": [f"127.0.0.1:{v['grpc']}" for v in visions]},
    )
    procs: dict[str, subprocess.Popen] = {"router": h.spawn(["router"], path, log=tmp / "router.log")}
    procs["llm"] = h.spawn(["serve", "llm"], path, log=tmp / "llm.log")
    for i, ports in enumerate(planners):
        procs[f"planner{i}"] = h.spawn(
            ["serve", "planner"], path, env=_env("planner", ports), log=tmp / f"planner{i}.log"
        )
    for i, ports in enumerate(visions):
        env = _env("vision", ports, HTNLIFT_VISION__SHARD=f"{i}/{SHARDS}")
        procs[f"vision{i}"] = h.spawn(["serve", "vision"], path, env=env, log=tmp / f"vision{i}.log")
    for robot, ports in controllers.items():
        env = _env("controller", ports, HTNLIFT_ROBOT=robot)
        procs[robot] = h.spawn(["serve", "controller"], path, env=env, log=tmp / f"{robot}.log")
    server, prom_port = _prometheus(
        tmp, {"planner": [p["metrics"] for p in planners], "vision": [v["metrics"] for v in visions]}
    )
    try:
        h.wait_serving(cfg.llm.target, procs["llm"], timeout_s=240)
        for i, ports in enumerate(planners):
            h.wait_serving(f"127.0.0.1:{ports['grpc']}", procs[f"planner{i}"], timeout_s=240)
        for i, ports in enumerate(visions):
            h.wait_serving(f"127.0.0.1:{ports['grpc']}", procs[f"vision{i}"], timeout_s=240)
        for robot, ports in controllers.items():
            h.wait_serving(f"127.0.0.1:{ports['grpc']}", procs[robot], timeout_s=240)
        h.wait_until(lambda: _ready(prom_port), 30, "prometheus ready")
        yield {
            "config": cfg,
            "procs": procs,
            "planners": planners,
            "visions": visions,
            "controllers": controllers,
            "prometheus": prom_port,
        }
    finally:
        server.terminate()
        server.wait(10)
        for p in procs.values():
            h.stop(p)


def _run(target: str, traj, annotation: int) -> dict:
    with grpc.insecure_channel(target) as ch:
        resp = controller_pb2_grpc.ControllerStub(ch).RunEpisode(
            controller_pb2.RunEpisodeRequest(
                scene_path=str(Path(traj.path).parent), annotation=annotation, data_dir=str(VALID_SEEN)
            ),
            timeout=900,
        )
    return json.loads(resp.report_json)


def test_four_robots_on_two_planners_and_two_vision_shards_end_as_in_process(fleet, measured):
    robots = list(fleet["controllers"])
    trajs, kb = load_split(VALID_SEEN, ALFRED_ROOT, load_config(None).cache_path)
    episodes = episodes_of(trajs, len(robots) * EPISODES_PER_ROBOT)
    mine = {r: episodes[k :: len(robots)] for k, r in enumerate(robots)}  # each robot its own scenes
    prom = fleet["prometheus"]
    searches = 'max_over_time(sum by (instance) (htnlift_planner_search_seconds_count{backend="panda"})[30m:1s])'
    reports: dict[tuple[str, str, int], dict] = {}
    errors: list[str] = []

    def robot_runs(robot: str) -> None:
        target = f"127.0.0.1:{fleet['controllers'][robot]['grpc']}"
        for traj, i in mine[robot]:
            try:
                reports[(robot, traj.path, i)] = {"traj": traj, "i": i, "report": _run(target, traj, i)}
            except grpc.RpcError as exc:
                errors.append(f"{robot}: {exc.code()} {exc.details()}")

    threads = [threading.Thread(target=robot_runs, args=(r,)) for r in robots]
    for t in threads:
        t.start()
    # one planner killed once each replica has searched, while episodes still run
    victim = fleet["procs"]["planner0"]
    metrics = [f"127.0.0.1:{p['metrics']}" for p in fleet["planners"]]

    def both_searched() -> bool:
        seen = _by_instance(prom, searches)
        return all(seen.get(m, 0) >= 1 for m in metrics) or not any(t.is_alive() for t in threads)

    h.wait_until(both_searched, 900, "a search on each planner replica")
    running = sum(t.is_alive() for t in threads)
    victim.kill()
    for t in threads:
        t.join(timeout=900)
    assert running, "every episode had ended before both replicas searched: no planner was killed mid-run"
    assert not errors, errors
    assert len(reports) == len(episodes)

    env = {"HTNLIFT_PLANNER__BACKEND": "panda", "HTNLIFT_PLANNER__TIMEOUT_S": str(PLAN_DEADLINE_S)}
    local = LocalStack(load_config(None, env=env), h.learned_domains())
    try:
        for run in reports.values():
            here = run_scored_episode(run["traj"], run["i"], kb, local.make_runtime)
            there = run["report"]
            for key in COMPARED:
                assert there[key] == (here.plan if key == "plan" else getattr(here, key)), (key, there["goal"])
    finally:
        local.close()

    # both replicas searched (the killed one's count as Prometheus last scraped it), all with PANDA
    seen = _by_instance(prom, searches)
    assert all(seen.get(m, 0) >= 1 for m in metrics), seen
    # both vision shards answered their robots' maps
    vision = [f"127.0.0.1:{v['metrics']}" for v in fleet["visions"]]
    calls = _by_instance(
        prom, 'max_over_time(sum by (instance) (htnlift_rpc_requests_total{service="vision"})[30m:1s])'
    )
    assert all(calls.get(v, 0) >= 1 for v in vision), calls
    won = sum(bool(r["report"]["success"]) for r in reports.values())
    measured(
        f"{len(reports)} episodes on {len(robots)} robots, {PLANNERS} PANDA planners (one killed with "
        f"{running} robots' episodes running), {SHARDS} vision shards",
        f"all identical to in-process ({won} succeeded); PANDA searches per replica "
        f"{sorted(seen.values())}; vision requests per shard {sorted(calls.values())}",
    )
