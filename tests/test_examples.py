"""The scripts of examples/ against real processes: a router, the llm, vision, planner and
controller services, and Prometheus scraping the planner. Each script runs as a user runs it
(`python examples/NAME.py ...`) and its output says what the services did."""

from __future__ import annotations

import shutil
import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest

from .alfred import ALFRED_ROOT, first_of, needs_alfred
from .helpers import (
    PROJECT_ROOT,
    clean_env,
    ensure_trained_parser,
    spawn,
    start_prometheus,
    stop,
    wait_serving,
    wait_until,
    write_stack_config,
)

pytestmark = [needs_alfred, pytest.mark.timeout(900)]
EXAMPLES = PROJECT_ROOT / "examples"
IPC = PROJECT_ROOT.parent / "shared" / "ipc2020" / "total-order"
PROMETHEUS = shutil.which("prometheus")


def example(name: str, *args: str, timeout_s: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        env=clean_env(),
        cwd=PROJECT_ROOT,
    )


def _ready(port: int) -> bool:
    try:
        return urllib.request.urlopen(f"http://127.0.0.1:{port}/-/ready", timeout=1).status == 200
    except OSError:
        return False


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    from .helpers import learned_domains

    ensure_trained_parser()
    tmp = tmp_path_factory.mktemp("examples")
    path, cfg = write_stack_config(tmp, planner={"domains": str(learned_domains())}, alfred_root=str(ALFRED_ROOT))
    procs = {"router": spawn(["router"], path, log=tmp / "router.log")}
    for name in ("llm", "vision", "planner", "controller"):
        procs[name] = spawn(["serve", name], path, log=tmp / f"{name}.log")
    prom_port = 0
    if PROMETHEUS:
        scrape = {
            "job_name": "htnlift-planner",
            "static_configs": [{"targets": [f"127.0.0.1:{cfg.planner.metrics_port}"]}],
        }
        procs["prometheus"], prom_port = start_prometheus(
            tmp, {"global": {"scrape_interval": "1s"}, "scrape_configs": [scrape]}
        )
    try:
        for name in ("llm", "vision", "planner", "controller"):
            wait_serving(cfg.service(name).target, procs[name], timeout_s=180)
        if prom_port:
            wait_until(lambda: _ready(prom_port), 30, "prometheus ready")
        yield cfg, prom_port
    finally:
        for p in procs.values():
            stop(p)


def test_plan_hddl_plans_a_users_own_domain(stack):
    cfg, _ = stack
    domain = IPC / "Childsnack" / "domain.hddl"
    problem = sorted((IPC / "Childsnack").glob("p*.hddl"))[0]
    out = example("plan_hddl.py", str(domain), str(problem), "--planner", cfg.planner.target, "--backend", "inprocess")
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.startswith("PLAN by inprocess") and "\nroot " in out.stdout, out.stdout[:500]


def test_parse_instruction_gives_the_formal_goal(stack):
    cfg, _ = stack
    out = example("parse_instruction.py", "Put a washed apple in the fridge.", "--llm", cfg.llm.target)
    assert out.returncode == 0, out.stderr
    fields = {k: v.strip() for k, _, v in (line.partition(" ") for line in out.stdout.splitlines())}
    assert (fields["task_type"], fields["object"], fields["parent"]) == (
        "pick_clean_then_place_in_recep",
        "Apple",
        "Fridge",
    )


def test_an_episode_on_the_remote_stack_followed_on_the_bus_and_its_searches_in_prometheus(stack):
    cfg, prom_port = stack
    router = cfg.bus.connect[0]
    follower = subprocess.Popen(
        [sys.executable, str(EXAMPLES / "episode_events.py"), "--connect", router, "--robot", cfg.robot]
        + ["--timeout", "300"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=clean_env(),
    )
    try:
        wait_until(lambda: follower.stdout.readline().startswith("following"), 30, "the follower subscribed")
        traj = first_of("pick_and_place_simple")
        scene = str(Path(traj.path).parent)
        run = example("run_episode.py", scene, "--annotation", "1", "--controller", cfg.controller.target)
        assert run.returncode == 0, run.stdout + run.stderr
        assert "success after" in run.stdout and "plan: GotoLocation" in run.stdout, run.stdout
        events, err = follower.communicate(timeout=60)
    finally:
        follower.kill() if follower.poll() is None else None
    assert follower.returncode == 0, err
    stages = [line.split(":")[0].split()[-1] for line in events.splitlines()]
    assert stages[0] == "start" and "plan" in stages and stages[-1] == "end", events

    if not prom_port:
        pytest.skip("prometheus missing: apt-get install prometheus (make monitoring)")
    prom = f"http://127.0.0.1:{prom_port}"

    def episode_search_seen() -> bool:  # the scrape after the episode's searches
        times = example("planner_search_times.py", "--prometheus", prom, timeout_s=60)
        rows = [line.split() for line in times.stdout.splitlines()[1:]] if times.returncode == 0 else []
        return any(r[0] == "inprocess" and r[1].endswith("pick_and_place_simple") and float(r[2]) >= 1 for r in rows)

    wait_until(episode_search_seen, 60, "the episode's searches in Prometheus", period_s=1.0)
