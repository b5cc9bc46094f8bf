"""`htnlift up`, `down` and `status`: start the supervised stack in the background, stop it,
and report each service's health, pid, uptime and restarts."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass

from ..common.bus import Bus
from ..common.config import Config
from ..common.rpc import health_status
from .router import router_reachable
from .supervisor import (
    EXIT_LOCKED,
    PID_FILE,
    STATE_FILE,
    child_argv,
    process_start,
    read_pid_file,
    same_process,
    supervised_names,
    tail,
)


@dataclass
class ServiceStatus:
    name: str
    healthy: bool
    pid: int | None
    uptime_s: float | None
    restarts: int
    health: str
    on_bus: bool
    state: str = ""  # the supervisor's view: running | backoff | crash-loop | stopped
    flooded: bool = False  # healthy, but its gRPC port is full of clients' calls (the supervisor's view)


def supervisor_pid(config: Config) -> int | None:
    """The running supervisor's pid: the pid file's process, if it is still that process."""
    return read_pid_file(config.run_path / PID_FILE, "supervise")


def _live_pid(child: dict) -> int | None:
    pid, start = child.get("pid"), child.get("start")
    return pid if same_process(pid, start) else None


def _read_state(config: Config) -> dict:
    try:
        return json.loads((config.run_path / STATE_FILE).read_text())
    except (OSError, ValueError):
        return {"children": {}}


def stack_status(config: Config, check_bus: bool = True) -> dict:
    state = _read_state(config)
    now = time.time()
    on_bus: set[str] = set()
    router_up = router_reachable(config)
    if check_bus and router_up:
        try:
            with Bus(config.bus) as bus:
                on_bus = {a.name for a in bus.alive(timeout_s=1.0)}
        except Exception:  # the bus is reported as absent rather than failing status
            on_bus = set()
    services = []
    for name in supervised_names(config):
        child = state["children"].get(name, {})
        pid = _live_pid(child)
        health = health_status(config.service(name).health_target, timeout_s=1.0)  # this host's own process
        services.append(
            ServiceStatus(
                name=name,
                healthy=health == "SERVING",
                pid=pid,
                uptime_s=round(now - child["started_at"], 1) if pid and child.get("started_at") else None,
                restarts=int(child.get("restarts", 0)),
                health=health,
                on_bus=name in on_bus,
                state=child.get("state", "") if pid or child.get("state") == "crash-loop" else "stopped",
                flooded=bool(child.get("flooded")) and pid is not None,
            )
        )
    router = state["children"].get("router", {})
    return {
        "services": [asdict(s) for s in services],
        "router": {
            "reachable": router_up,
            "pid": _live_pid(router),
            "restarts": int(router.get("restarts", 0)),
            "listen": config.router.listen,
        },
        "supervisor": {"pid": supervisor_pid(config)},
    }


def format_status(status: dict) -> str:
    rows = [f"{'service':<11} {'health':<12} {'state':<10} {'pid':>7} {'uptime_s':>9} {'restarts':>8}  bus"]
    for s in status["services"]:
        state = ("flooded" if s.get("flooded") else s["state"]) or "-"
        rows.append(
            f"{s['name']:<11} {s['health']:<12} {state:<10} {s['pid'] or '-':>7} "
            f"{s['uptime_s'] if s['uptime_s'] is not None else '-':>9} {s['restarts']:>8}  "
            f"{'yes' if s['on_bus'] else 'no'}"
        )
    healthy = sum(s["healthy"] for s in status["services"])
    r = status["router"]
    rows.append(
        f"router {'reachable' if r['reachable'] else 'DOWN'} on {', '.join(r['listen'])}; "
        f"supervisor pid {status['supervisor']['pid'] or '-'}; {healthy}/{len(status['services'])} healthy"
    )
    return "\n".join(rows)


def up(config: Config, config_path: str | None, out=sys.stderr) -> int:
    proc = None
    if supervisor_pid(config):
        print(f"stack already running (supervisor pid {supervisor_pid(config)})", file=out)
    else:
        run = config.run_path
        (run / "logs").mkdir(parents=True, exist_ok=True)
        argv = child_argv("router", config_path)[:-1] + ["supervise", "--log", str(run / "logs" / "supervisor.log")]
        with (run / "logs" / "supervisor.log").open("ab") as log:  # until it takes its own output over
            proc = subprocess.Popen(
                argv, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
            )
        print(f"started supervisor pid {proc.pid}; logs in {run / 'logs'}", file=out)
    deadline = time.time() + config.supervisor.start_timeout_s
    status = stack_status(config, check_bus=False)
    while time.time() < deadline:
        status = stack_status(config, check_bus=False)
        if all(s["healthy"] for s in status["services"]):
            print(format_status(stack_status(config)), file=out)
            return 0
        if any(s["state"] == "crash-loop" for s in status["services"]):
            break  # it will not come up by waiting: say so now
        if proc is not None and proc.poll() == EXIT_LOCKED:  # another `up` won the race: wait on its stack
            print("another supervisor started this stack meanwhile; waiting for it", file=out)
            proc = None
            time.sleep(0.5)  # it writes its pid file right after taking the lock
            continue
        if (proc.poll() is not None) if proc else not supervisor_pid(config):
            break
        time.sleep(0.5)
    print(format_status(status), file=out)
    print("stack did not become healthy; last supervisor log lines:", file=out)
    for line in tail(config.run_path / "logs" / "supervisor.log", 10):
        print("  " + line, file=out)
    return 1


def down(config: Config, out=sys.stderr) -> int:
    pid = supervisor_pid(config)
    if not pid:
        print("stack is not running", file=out)
        return 0
    start = process_start(pid)
    os.kill(pid, signal.SIGTERM)
    deadline = time.time() + config.supervisor.stop_grace_s * 2 + 5
    while time.time() < deadline and same_process(pid, start):
        time.sleep(0.2)
    if same_process(pid, start):  # still our supervisor (its pid was checked, never a reused one)
        print(f"supervisor {pid} did not stop; killing its process group", file=out)
        os.killpg(os.getpgid(pid), signal.SIGKILL)
    print("stack stopped", file=out)
    return 0
