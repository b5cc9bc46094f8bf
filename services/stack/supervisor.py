"""Keeps the router and the five services running as separate OS processes.

A child that exits is started again after a backoff that doubles from
`supervisor.backoff_initial_s` up to `backoff_max_s` and resets once the child has stayed up
`stable_after_s`. Every exit is logged with its cause and the tail of the child's log. The
state (pids, start times, restarts) is written atomically to `<run_dir>/state.json` after
every change, for `htnlift status`.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..common.config import SERVICE_NAMES, Config
from ..common.logs import setup_logging
from ..common.output import write_json

log = logging.getLogger("htnlift.supervisor")
STATE_FILE = "state.json"
PID_FILE = "supervisor.pid"


@dataclass
class Child:
    name: str
    argv: list[str]
    proc: subprocess.Popen | None = None
    started_at: float = 0.0
    restarts: int = 0
    backoff_s: float = 0.0
    next_start: float = 0.0
    last_exit: str = ""
    log_path: Path = field(default_factory=Path)


def exit_cause(returncode: int) -> str:
    if returncode < 0:
        try:
            return f"killed by {signal.Signals(-returncode).name}"
        except ValueError:
            return f"killed by signal {-returncode}"
    return f"exited with code {returncode}"


def tail(path: Path, lines: int = 3) -> list[str]:
    try:
        with path.open("rb") as fh:
            fh.seek(0, os.SEEK_END)
            fh.seek(max(0, fh.tell() - 4096))
            return [ln.decode(errors="replace") for ln in fh.read().splitlines()[-lines:]]
    except OSError:
        return []


def child_argv(kind: str, config_path: str | None) -> list[str]:
    argv = [sys.executable, "-m", "htnlift.cli"]
    if config_path:
        argv += ["--config", config_path]
    return argv + (["router"] if kind == "router" else ["serve", kind])


class Supervisor:
    def __init__(self, config: Config, config_path: str | None = None, names: tuple[str, ...] = SERVICE_NAMES):
        self.config = config
        self.run_dir = config.run_path
        self.logs = self.run_dir / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.children = [
            Child(n, child_argv(n, config_path), log_path=self.logs / f"{n}.log") for n in ("router", *names)
        ]
        self.stopping = threading.Event()
        self.started_at = time.time()

    # -- state ---------------------------------------------------------------------------
    def state(self) -> dict:
        return {
            "supervisor_pid": os.getpid(),
            "started_at": self.started_at,
            "children": {
                c.name: {
                    "pid": c.proc.pid if c.proc and c.proc.poll() is None else None,
                    "started_at": c.started_at,
                    "restarts": c.restarts,
                    "last_exit": c.last_exit,
                }
                for c in self.children
            },
        }

    def _save(self) -> None:
        write_json(self.run_dir / STATE_FILE, self.state())

    # -- children ------------------------------------------------------------------------
    def _start(self, child: Child) -> None:
        with child.log_path.open("ab") as out:
            child.proc = subprocess.Popen(child.argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT)
        child.started_at = time.time()
        log.info("started", extra={"child": child.name, "pid": child.proc.pid, "restarts": child.restarts})

    def _reap(self, child: Child, now: float) -> None:
        rc = child.proc.poll() if child.proc else None
        if rc is None:
            if child.proc and now - child.started_at > self.config.supervisor.stable_after_s:
                child.backoff_s = 0.0
            return
        cause = exit_cause(rc)
        child.last_exit = cause
        child.proc = None
        sup = self.config.supervisor
        child.backoff_s = sup.backoff_initial_s if child.backoff_s == 0 else min(child.backoff_s * 2, sup.backoff_max_s)
        child.next_start = now + child.backoff_s
        child.restarts += 1
        log.warning(
            "child died; restarting",
            extra={"child": child.name, "cause": cause, "backoff_s": child.backoff_s, "log_tail": tail(child.log_path)},
        )

    def step(self) -> bool:
        """One supervision pass; True when anything changed."""
        now = time.time()
        changed = False
        for child in self.children:
            if child.proc is not None:
                before = child.restarts
                self._reap(child, now)
                changed |= child.restarts != before
            if child.proc is None and now >= child.next_start and not self.stopping.is_set():
                self._start(child)
                changed = True
        return changed

    def stop_children(self) -> None:
        grace = self.config.supervisor.stop_grace_s
        # services first, the router last, so services can leave the bus cleanly
        for group in (self.children[1:], self.children[:1]):
            live = [c for c in group if c.proc and c.proc.poll() is None]
            for c in live:
                c.proc.send_signal(signal.SIGTERM)
            deadline = time.time() + grace
            for c in live:
                try:
                    c.proc.wait(timeout=max(0.1, deadline - time.time()))
                except subprocess.TimeoutExpired:
                    log.warning("child ignored SIGTERM; killing", extra={"child": c.name})
                    c.proc.kill()
                    c.proc.wait()
        for c in self.children:
            c.proc = None

    def run(self) -> int:
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: self.stopping.set())
        (self.run_dir / PID_FILE).write_text(str(os.getpid()))
        log.info("supervising", extra={"children": [c.name for c in self.children], "run_dir": str(self.run_dir)})
        try:
            while not self.stopping.is_set():
                if self.step():
                    self._save()
                self.stopping.wait(0.1)
        finally:
            self.stop_children()
            self._save()
            (self.run_dir / PID_FILE).unlink(missing_ok=True)
            log.info("stopped")
        return 0


def run_supervisor(config: Config, config_path: str | None) -> int:
    setup_logging("supervisor", config.log_level, config.log_format)
    return Supervisor(config, config_path).run()
