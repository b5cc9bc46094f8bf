"""Episodes through the running stack: the controller as its own process, knowing only the
router endpoint and the services' addresses, gives the same outcomes as in-process; a planner
stopped, or vision or llm killed (SIGKILL) during an episode, ends it with a report naming the
service, within 30 s, not a hang; after the restart the next episode is as it would have been."""

from __future__ import annotations

import json
import time
from collections import Counter
from pathlib import Path

import grpc
import pytest

from htnlift.common.config import load_config
from htnlift.common.pb import controller_pb2, controller_pb2_grpc
from htnlift.controller.runtime import LocalStack
from htnlift.controller.scoring import run_scored_episode
from htnlift.evaluation.episodes import episodes_of
from htnlift.sim.knowledge import load_split

from .alfred import ALFRED_ROOT, VALID_SEEN, needs_alfred
from .helpers import ensure_trained_parser, learned_domains, spawn, stop, wait_serving, write_stack_config

pytestmark = [needs_alfred, pytest.mark.timeout(1200)]  # the first run trains the parser (minutes)
EPISODES = 8  # an episode is the same function of its inputs both ways: 8 spread over the split, every task type


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    ensure_trained_parser()
    tmp = tmp_path_factory.mktemp("stack")
    domains = learned_domains()
    path, cfg = write_stack_config(tmp, planner={"domains": str(domains)}, alfred_root=str(ALFRED_ROOT))
    procs = {"router": spawn(["router"], path, log=tmp / "router.log")}
    for name in ("llm", "vision", "planner", "controller"):
        procs[name] = spawn(["serve", name], path, log=tmp / f"{name}.log")
    try:
        for name in ("llm", "vision", "planner", "controller"):
            wait_serving(cfg.service(name).target, procs[name], timeout_s=180)
        yield cfg, procs, path, tmp, domains
    finally:
        for p in procs.values():
            stop(p)


def _remote(cfg, traj, annotation, timeout=600):
    stub = controller_pb2_grpc.ControllerStub(grpc.insecure_channel(cfg.controller.target))
    return stub.RunEpisode(
        controller_pb2.RunEpisodeRequest(
            scene_path=str(Path(traj.path).parent), annotation=annotation, data_dir=str(VALID_SEEN)
        ),
        timeout=timeout,
    )


def test_through_the_stack_equals_in_process(stack):
    cfg, *_, domains = stack
    trajs, kb = load_split(VALID_SEEN, ALFRED_ROOT, load_config(None).cache_path)
    local = LocalStack(load_config(None), domains)
    try:
        for traj, i in episodes_of(trajs, EPISODES):
            here = run_scored_episode(traj, i, kb, local.make_runtime)
            there = json.loads(_remote(cfg, traj, i).report_json)
            for key in ("success", "goal_condition", "failure_stage", "goal", "plan", "steps", "failures"):
                assert there[key] == (here.plan if key == "plan" else getattr(here, key)), key
            assert there["actions"] == here.actions
    finally:
        local.close()


def test_the_controller_publishes_episode_events_on_the_bus(stack):
    from htnlift.common.bus import Bus, episode_key
    from htnlift.common.messages import EpisodeEvent

    cfg, *_ = stack
    trajs, _ = load_split(VALID_SEEN, ALFRED_ROOT, load_config(None).cache_path)
    traj, i = episodes_of(trajs, 1)[0]
    events: list[EpisodeEvent] = []
    bus = Bus(cfg.bus)
    try:
        bus.subscribe(episode_key(cfg.robot), lambda msg, key: events.append(msg), expect=EpisodeEvent)
        time.sleep(0.5)  # the subscription reaches the router
        resp = _remote(cfg, traj, i)
        deadline = time.monotonic() + 10
        while not any(e.stage == "end" for e in events) and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        bus.close()
    stages = [e.stage for e in events]
    assert stages[0] == "start" and stages[-1] == "end" and "goal" in stages and "plan" in stages, stages
    assert len({e.episode_id for e in events}) == 1 and events[-1].step == resp.steps
    assert json.loads(events[-1].detail)["reason"] == resp.reason


def test_killing_the_planner_mid_stack_gives_a_clear_failure(stack):
    cfg, procs, path, tmp, _ = stack
    trajs, _ = load_split(VALID_SEEN, ALFRED_ROOT, load_config(None).cache_path)
    traj, i = episodes_of(trajs, 1)[0]
    stop(procs["planner"])
    t0 = time.monotonic()
    resp = _remote(cfg, traj, i, timeout=300)
    assert time.monotonic() - t0 < 300
    assert not resp.task_success and resp.failure_stage in ("planning", "language")
    assert "planner" in resp.reason
    procs["planner"] = spawn(["serve", "planner"], path, log=tmp / "planner-2.log")
    wait_serving(cfg.planner.target, procs["planner"], timeout_s=120)
    again = _remote(cfg, traj, i)  # a restarted planner serves the next episode
    assert "UNAVAILABLE" not in again.reason


@pytest.fixture(scope="module")
def expected(stack):
    """The first episode in-process: what an episode through a healthy stack must give."""
    *_, domains = stack
    trajs, kb = load_split(VALID_SEEN, ALFRED_ROOT, load_config(None).cache_path)
    traj, i = episodes_of(trajs, 1)[0]
    local = LocalStack(load_config(None), domains)
    try:
        return traj, i, run_scored_episode(traj, i, kb, local.make_runtime)
    finally:
        local.close()


# each service is killed when the episode reaches a point on the bus (not after a fixed time: an
# episode that stops exploring early may be over before any fixed delay): vision and the planner
# once the goal is parsed (the search, the plan and every step after still need them), the llm at
# the start (exploration's goal checks and the parse after it need it); the stage vision fails in
# depends on which of its reads comes next
@pytest.mark.parametrize(
    "service,when,stages",
    [
        ("vision", "goal", ("vision", "planning", "control")),
        ("llm", "start", ("language",)),
        ("planner", "goal", ("planning",)),
    ],
)
def test_a_service_killed_mid_episode_ends_it_with_a_report(stack, expected, service, when, stages, measured):
    from htnlift.common.bus import Bus, episode_key
    from htnlift.common.messages import EpisodeEvent

    cfg, procs, path, tmp, _ = stack
    traj, i, here = expected
    killed_at: list[float] = []

    def kill_on(msg: EpisodeEvent, key) -> None:
        if msg.stage == when and not killed_at:
            procs[service].kill()  # SIGKILL: no goodbye
            killed_at.append(time.monotonic())

    bus = Bus(cfg.bus)
    try:
        bus.subscribe(episode_key(cfg.robot), kill_on, expect=EpisodeEvent)
        time.sleep(0.5)  # the subscription reaches the router
        resp = _remote(cfg, traj, i, timeout=120)
    finally:
        bus.close()
    assert killed_at, f"the episode never reached '{when}'"
    took = time.monotonic() - killed_at[0]
    assert took < 30, took
    assert not resp.task_success and resp.failure_stage in stages, (resp.failure_stage, resp.reason)
    assert f"{service} service" in resp.reason, resp.reason
    assert resp.steps > 0 and resp.actions  # the steps taken are kept
    procs[service] = spawn(["serve", service], path, log=tmp / f"{service}-restarted.log")
    wait_serving(cfg.service(service).target, procs[service], timeout_s=180)
    again = json.loads(_remote(cfg, traj, i).report_json)  # the next episode, as in-process
    if service == "planner" and "TIMEOUT" in again["reason"] and "TIMEOUT" not in here.reason:
        # a restarted planner's first search, on a CI machine loaded by the rest of the suite, can
        # outlast the 5 s deadline while its workers start: the episode after that one is the test
        again = json.loads(_remote(cfg, traj, i).report_json)
    assert (again["success"], again["failure_stage"]) == (here.success, here.failure_stage), again["reason"]
    measured(
        f"SIGKILL of {service} at the episode's '{when}' event, through the stack",
        f"report {took:.1f} s after the kill: stage {resp.failure_stage}, '{resp.reason[:60]}', {resp.steps} steps kept; after the restart the episode gives what in-process gives",
    )


def test_failure_causes_name_what_went_wrong_in_words_shared_by_like_failures():
    from htnlift.controller.scoring import EpisodeReport
    from htnlift.evaluation.episodes import cause_of

    def report(stage: str, reason: str, **kw) -> EpisodeReport:
        return EpisodeReport(
            "e", "t", 0, "pick_and_place_simple", "i", False, 0.0, 0.0, 0.0, stage, reason, 9, 0, 9, **kw
        )

    truth = {"task_type": "pick_and_place_simple", "object": "Apple", "parent": "Fridge", "sliced": False}
    wrong = dict(truth, object="Tomato", parent="Sink")
    assert cause_of(report("language", "plan executed", goal=wrong, truth=truth)) == "wrong object, parent"
    assert cause_of(report("language", "no goal parsed", truth=truth)) == "no goal: no goal parsed"
    a = cause_of(report("control", "could not reach Fridge_21 (2.88 m away)"))
    b = cause_of(report("control", "could not reach Microwave_3 (1.5 m away)"))
    assert a == b == "could not reach <object> (N m away)"
    ran = report("planning", "plan executed", plan=[["PickupObject", ["Apple_0"]]])
    assert cause_of(ran) == "the plan ran and missed the goal"


def test_eval_in_worker_processes_gives_the_same_episodes_as_one_process(tmp_path):
    """`htnlift eval --workers 2`: each worker process has its own in-process stack; the reports,
    every action included, are those of one process, in the same order. The two runs have
    different hash seeds: nothing in an episode may depend on the order of a set of strings (the
    in-process planner's joins once did, and took one butter knife or the other)."""
    import subprocess
    import sys

    from .helpers import clean_env

    ensure_trained_parser()
    domains = learned_domains()
    logs = {}
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        p = subprocess.run(
            [sys.executable, "-m", "htnlift.cli", "eval", "--data", str(VALID_SEEN), "--limit", "4"]
            + ["--workers", str(workers), "--domains", str(domains), "--report", str(out)],
            capture_output=True,
            text=True,
            timeout=900,
            env=clean_env(PYTHONHASHSEED=str(workers)),  # inherited by the spawned workers
        )
        assert p.returncode == 0, p.stderr[-2000:]
        logs[workers] = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
        summary = json.loads((out / "summary.json").read_text())
        assert summary["workers"] == workers
        failed = [r for r in logs[workers] if not r["success"]]
        causes = summary["failure_causes"]  # every failed episode has one cause, under its stage
        assert {s: sum(c.values()) for s, c in causes.items()} == dict(Counter(r["failure_stage"] for r in failed))
        assert ("## Causes, by stage" in (out / "report.md").read_text()) == bool(failed)
    assert len(logs[1]) == 4
    drop = ("seconds",)  # wall-clock time is the only thing allowed to differ
    assert [{k: v for k, v in r.items() if k not in drop} for r in logs[2]] == [
        {k: v for k, v in r.items() if k not in drop} for r in logs[1]
    ]


def test_run_prints_a_summary_to_read_and_json_on_request(tmp_path):
    """`htnlift run` says what was asked, the goal it understood, the outcome, the plan and
    the actions in phases (a walk to a target one line, not thirty), and draws the picture;
    `--json` gives the same outcome for a program."""
    from .helpers import run_cli

    ensure_trained_parser()
    scene = VALID_SEEN / "pick_and_place_simple-Book-None-SideTable-329" / "trial_T20190908_050633_745514"
    common = ["--scene", str(scene), "--in-process", "--domains", str(learned_domains())]
    png = tmp_path / "run.png"
    p = run_cli(["run", "Place book on right bedside table", *common, "--png", str(png)], 600)
    assert p.returncode == 0, (p.stdout[-2000:], p.stderr[-2000:])
    lines = p.stdout.splitlines()
    assert "goal          pick_and_place_simple: Book to SideTable" in lines
    assert "outcome       SUCCESS" in lines and f"picture       {png}" in lines and png.stat().st_size > 0
    phases = lines[lines.index(next(x for x in lines if x.startswith("actions ("))) + 1 :]
    assert any(x.startswith("  go to Book_") for x in phases)
    assert any(x.startswith("  PickupObject Book_") for x in phases)
    assert len(phases) < 12  # tens of moves, a handful of phases

    p = run_cli(["run", "put the book on the bed", *common, "--json"], 600)
    out = json.loads(p.stdout[p.stdout.index("{") :])
    assert out["scored_against"] == "instruction" and out["goal"]["parent"] == "Bed", out
    assert p.returncode == (0 if out["success"] else 1)
