"""`htnlift up` / `status` / `down`, and the supervisor bringing a killed service back."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

from .helpers import PROJECT_ROOT, clean_env, wait_until


def _cli(path, *args, timeout=120):
    return subprocess.run(
        [sys.executable, "-m", "htnlift.cli", "--config", str(path), *args],
        cwd=PROJECT_ROOT,
        env=clean_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _status(path):
    return json.loads(_cli(path, "status", "--json").stdout)


def _alive(pid):
    try:
        os.kill(pid, 0)
        return True
    except ProcessLookupError:
        return False


def test_up_kill_restart_down(stack_config):
    path, cfg = stack_config
    up = _cli(path, "up")
    try:
        assert up.returncode == 0, up.stderr
        status = _status(path)
        assert [s["name"] for s in status["services"]] == ["llm", "vision", "planner", "controller", "learner"]
        assert all(s["healthy"] and s["pid"] and s["on_bus"] for s in status["services"]), status
        assert set(status["services"][0]) >= {"name", "healthy", "pid", "uptime_s", "restarts"}
        before = {s["name"]: s["pid"] for s in status["services"]}

        for victim in ("planner", "llm"):
            os.kill(before[victim], signal.SIGKILL)
            took = wait_until(
                lambda victim=victim: (lambda s: s["healthy"] and s["pid"] not in (None, before[victim]))(
                    next(x for x in _status(path)["services"] if x["name"] == victim)
                ),
                10,
                f"{victim} healthy again",
            )
            assert took < 10
        after = {s["name"]: s for s in _status(path)["services"]}
        for name in ("vision", "controller", "learner"):
            assert after[name]["pid"] == before[name] and after[name]["restarts"] == 0
        assert after["planner"]["restarts"] == 1 and after["llm"]["restarts"] == 1
        log = (cfg.run_path / "logs" / "supervisor.log").read_text()
        assert '"cause": "killed by SIGKILL"' in log
        assert _cli(path, "up").returncode == 0  # idempotent: a second `up` finds it running
    finally:
        down = _cli(path, "down")
    assert down.returncode == 0, down.stderr
    pids = [s["pid"] for s in after.values()]
    wait_until(lambda: not any(_alive(p) for p in pids), 15, "all services gone")
    assert _cli(path, "status").returncode == 1
