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
            # the restart is what this proves, not its speed: on two cores shared with other tests a
            # service's imports alone take several seconds
            wait_until(
                lambda victim=victim: (lambda s: s["healthy"] and s["pid"] not in (None, before[victim]))(
                    next(x for x in _status(path)["services"] if x["name"] == victim)
                ),
                60,
                f"{victim} healthy again",
            )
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


def _supervisors(path) -> list[int]:
    """Supervisor processes of this config (there must never be two)."""
    found = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                cmd = open(f"/proc/{d}/cmdline", "rb").read().split(b"\0")
            except OSError:
                continue
            if b"supervise" in cmd and str(path).encode() in cmd:
                found.append(int(d))
    return found


def _planner(path):
    return next(x for x in _status(path)["services"] if x["name"] == "planner")


def test_supervisor_restarts_a_hung_service_rotates_logs_is_single_and_takes_its_children_along(tmp_path, measured):

    from .helpers import write_stack_config

    sup = {
        "services": ["planner"],
        "health_period_s": 0.5,
        "health_grace_s": 30.0,
        "unhealthy_after_s": 2.0,
        "log_max_bytes": 512,
        "log_backups": 2,
    }
    path, cfg = write_stack_config(tmp_path, supervisor=sup)
    ups = [
        subprocess.Popen(
            [sys.executable, "-m", "htnlift.cli", "--config", str(path), "up"],
            cwd=PROJECT_ROOT,
            env=clean_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        for _ in range(2)
    ]  # two `up` at once
    try:
        for u in ups:
            assert u.wait(120) == 0, u.stderr.read().decode()[-2000:]
        assert len(_supervisors(path)) == 1, _supervisors(path)
        status = _status(path)
        assert [s["name"] for s in status["services"]] == ["planner"]
        first = _planner(path)
        assert first["healthy"] and first["state"] == "running"
        os.kill(first["pid"], signal.SIGSTOP)  # alive, answers nothing: hung
        wait_until(
            lambda: (lambda p: p["healthy"] and p["pid"] not in (None, first["pid"]))(_planner(path)),
            30,
            "the hung planner replaced",
        )
        state = json.loads((cfg.run_path / "state.json").read_text())["children"]["planner"]
        assert state["restarts"] == 1 and state["last_exit"].startswith("restarted: "), state
        logs = cfg.run_path / "logs"
        assert (logs / "planner.log.1").is_file() and not (logs / "planner.log.3").exists()
        assert all(p.stat().st_size < 512 + 65536 for p in logs.glob("planner.log*"))
        supervisor = _supervisors(path)[0]
        children = [_planner(path)["pid"], _status(path)["router"]["pid"]]
        os.kill(supervisor, signal.SIGKILL)  # no chance to stop them itself
        wait_until(lambda: not any(_alive(p) for p in children), 10, "children gone with their supervisor")
        measured("two `htnlift up` at once", "one supervisor (run dir lock)")
        measured("a service hung (SIGSTOP)", f"restarted on failed health: {state['last_exit']}")
        measured("child logs past log_max_bytes 512", "rotated, 2 backups kept")
        measured("SIGKILL of the supervisor", "its children gone within 10 s (PR_SET_PDEATHSIG)")
    finally:
        _cli(path, "down")
        for p in _supervisors(path):
            os.kill(p, signal.SIGKILL)


def test_stale_pid_files_are_not_trusted_and_a_crash_loop_is_capped(tmp_path, measured):
    import socket

    from htnlift.stack.supervisor import PID_FILE, process_cmdline, process_start

    from .helpers import write_stack_config

    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))  # the planner's port, held: it can never start
    taken.listen()
    sup = {"services": ["planner"], "max_restarts": 2, "restart_window_s": 300, "backoff_max_s": 0.5}
    path, cfg = write_stack_config(tmp_path, supervisor=sup, planner={"grpc_port": taken.getsockname()[1]})
    foreign = subprocess.Popen(["sleep", "300"], start_new_session=True)
    try:
        cfg.run_path.mkdir(parents=True, exist_ok=True)
        pid_file = cfg.run_path / PID_FILE
        for record in (
            str(foreign.pid),  # an old-style bare pid: no proof it is ours
            json.dumps(
                {"pid": foreign.pid, "start": process_start(foreign.pid), "cmdline": process_cmdline(foreign.pid)}
            ),
            json.dumps({"pid": foreign.pid, "start": 1, "cmdline": "htnlift supervise"}),  # a reused pid
        ):
            pid_file.write_text(record)
            down = _cli(path, "down")
            assert down.returncode == 0 and "not running" in down.stderr
            assert foreign.poll() is None  # never signalled
        up = _cli(path, "up", timeout=60)  # not refused by the stale file; the planner never comes up
        assert up.returncode == 1
        wait_until(lambda: _planner(path)["state"] == "crash-loop", 30, "the planner left in its crash loop")
        p = _planner(path)
        assert p["restarts"] == 2 and not p["healthy"] and p["pid"] is None
        assert "crash-loop" in _cli(path, "status").stdout
        measured(
            "a pid file naming another process (bare pid, foreign cmdline, reused pid)",
            "down does not signal it; up is not refused",
        )
        measured(
            "a service that can never start (its port taken), max_restarts 2",
            "left stopped after 2 restarts; crash-loop in htnlift status",
        )
    finally:
        _cli(path, "down")
        foreign.kill()
        taken.close()


def test_the_supervisors_own_output_is_rotated_like_its_childrens(tmp_path, measured):
    """Issue 37, finding 13: supervisor.log was never rotated. `supervise --log` (what `up`
    passes) sends the process's own stdout and stderr through a RotatingLog."""
    log = tmp_path / "logs" / "supervisor.log"
    code = (
        "import sys, time\n"
        "from pathlib import Path\n"
        "from htnlift.stack.supervisor import log_own_output_to\n"
        f"log_own_output_to(Path({str(log)!r}), 2048, 2)\n"
        "for i in range(200):\n"
        "    print('line', i, 'x' * 60, flush=True)\n"
        "    print('err', i, file=sys.stderr, flush=True)\n"
        "    time.sleep(0.005)\n"  # written over a second, as a supervisor logs
        "time.sleep(0.5)\n"  # the pump thread drains the pipe
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=PROJECT_ROOT, env=clean_env(), timeout=30)
    assert proc.returncode == 0
    files = sorted(p.name for p in log.parent.iterdir())
    assert files == ["supervisor.log", "supervisor.log.1", "supervisor.log.2"], files
    assert all((log.parent / f).stat().st_size < 2048 + 65536 for f in files)
    assert "line 199" in log.read_text() and "err 199" in log.read_text()
    measured(
        "the supervisor's own stdout and stderr, 400 lines through supervise --log with 2,048-byte logs",
        f"rotated: {', '.join(files)}, each under {2048 + 65536} bytes, the last line kept",
    )
