"""Keeps the router and the services running as separate OS processes.

A child that exits is started again after a backoff that doubles from
`supervisor.backoff_initial_s` up to `backoff_max_s` and resets once the child has stayed up
`stable_after_s`; one that restarts more than `max_restarts` times in `restart_window_s` is
left stopped, in the crash-loop state `htnlift status` shows; one that exits 2 (EXIT_CONFIG: its
configuration cannot be used) is left stopped at once, saying so. A service alive but not SERVING
for `unhealthy_after_s` is killed and restarted like one that died. Health is asked on each
service's health port (a server with threads of its own), so a service whose gRPC port is full
of clients' calls still answers: that one is "flooded" (its health port SERVING, its gRPC port
not answering), shown and logged, and killed only when flooded longer than `flooded_max_s` (a
gRPC port that answers nothing that long is wedged or as good as down); one whose health port
does not answer (hung) is killed after `unhealthy_after_s`. Children die with the supervisor
(PR_SET_PDEATHSIG), their output and the supervisor's own go to logs rotated by size, and the
supervisor holds a lock on the run dir, so two never supervise one stack. Pid files record each
process's start time and command line: a pid reused by another process is never mistaken for ours. The
state (pids, start times, restarts) is written atomically to `<run_dir>/state.json` after
every change, for `htnlift status`.
"""

from __future__ import annotations

import atexit
import fcntl
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from ..common.config import EXIT_CONFIG, SERVICE_NAMES, Config
from ..common.logs import setup_logging
from ..common.output import write_json
from ..common.rpc import health_status
from .parent import PARENT_ENV

log = logging.getLogger("htnlift.supervisor")
STATE_FILE = "state.json"
PID_FILE = "supervisor.pid"
LOCK_FILE = "supervisor.lock"
EXIT_LOCKED = 3  # another supervisor holds the run dir


# -- processes we can recognise -------------------------------------------------------------


def process_start(pid: int) -> int | None:
    """A live process's start time (clock ticks since boot, /proc/<pid>/stat field 22)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return int(stat.rsplit(")", 1)[1].split()[19])
    except (OSError, ValueError, IndexError):
        return None


def process_cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""


def same_process(pid: int | None, start: int | None, marker: str = "") -> bool:
    """True when pid is still the process recorded (same start time; marker in its command line)."""
    if not pid or start is None:
        return False
    if process_start(pid) != start:
        return False
    return not marker or marker in process_cmdline(pid)


def write_pid_file(path: Path) -> None:
    pid = os.getpid()
    write_json(path, {"pid": pid, "start": process_start(pid), "cmdline": process_cmdline(pid)})


def read_pid_file(path: Path, marker: str) -> int | None:
    """The recorded pid when that very process still runs; None for a stale or foreign record."""
    try:
        rec = json.loads(path.read_text())
        pid, start = int(rec["pid"]), int(rec["start"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return pid if same_process(pid, start, marker) else None


# -- logs -------------------------------------------------------------------------------------


class RotatingLog:
    """Bytes appended to path; past max_bytes the file becomes path.1 (path.1 -> path.2, ...).
    A write never raises: a full disk, a failed rename or a closed file drops what could not be
    written (counted in `dropped`, noted in the log once it can be written again), and the next
    write opens the file again. Its readers (the pumps) must never stop: a process whose log
    pipe nobody drains blocks on its next line."""

    def __init__(self, path: Path, max_bytes: int, backups: int) -> None:
        self.path, self.max_bytes, self.backups = path, max_bytes, backups
        self._lock = threading.Lock()
        self._fh = path.open("ab")
        self.dropped = 0
        self._unreported = 0
        self._error = ""

    def write(self, data: bytes) -> None:
        with self._lock:
            cut = self._rotation_cut(data)
            if cut is None:
                self._append(data)
                return
            # rotated at a line end, so no line is split across two files
            if not self._append(data[:cut]):
                return
            try:
                self._rotate()
            except (OSError, ValueError):  # kept as it is (it grows past max_bytes); tried again next write
                self._close_quietly()
            if cut < len(data):
                self._append(data[cut:])

    def _rotation_cut(self, data: bytes) -> int | None:
        """Where in data the file is due to rotate: after its last newline once the file would
        reach max_bytes; None when it is not due or the line is still open (a line that never
        ends is cut once the file reaches twice max_bytes, so the file stays bounded)."""
        if not self.max_bytes:
            return None
        try:
            size = self._fh.tell() if self._fh is not None else self.path.stat().st_size
        except (OSError, ValueError):
            size = 0
        if size + len(data) < self.max_bytes:
            return None
        cut = data.rfind(b"\n") + 1
        if cut:
            return cut
        return len(data) if size + len(data) >= 2 * self.max_bytes else None

    def _append(self, data: bytes) -> bool:
        """data at the file's end; False (and counted as dropped) when it could not be written."""
        try:
            if self._fh is None:
                self._fh = self.path.open("ab")
            if self._unreported:
                note = f"[htnlift: {self._unreported} bytes of log dropped: {self._error}]\n"
                self._fh.write(note.encode())
                self._unreported = 0
            self._fh.write(data)
            self._fh.flush()
        except (OSError, ValueError) as exc:
            self.dropped += len(data)
            self._unreported += len(data)
            self._error = f"{type(exc).__name__}: {exc}"[:200]
            self._close_quietly()
            return False
        return True

    def _close_quietly(self) -> None:
        try:
            if self._fh is not None:
                self._fh.close()
        except (OSError, ValueError):
            pass
        self._fh = None

    def _rotate(self) -> None:
        self._fh.close()
        self._fh = None
        for i in range(self.backups - 1, 0, -1):
            older = self.path.with_name(f"{self.path.name}.{i}")
            if older.exists():
                os.replace(older, self.path.with_name(f"{self.path.name}.{i + 1}"))
        if self.backups > 0:
            os.replace(self.path, self.path.with_name(f"{self.path.name}.1"))
        else:
            self.path.unlink(missing_ok=True)
        self._fh = self.path.open("ab")

    def close(self) -> None:
        with self._lock:
            self._close_quietly()


def _pump(stream, sink: RotatingLog) -> None:
    """A child's output into its log until the child closes it."""
    _pump_fd(stream.fileno(), sink)
    stream.close()


def _pump_fd(fd: int, sink: RotatingLog, close: bool = False) -> None:
    """Read fd to its end, whatever the sink does with it (it never stops reading); then close
    it when asked (a child's stream is closed by _pump)."""
    while True:
        try:
            chunk = os.read(fd, 65536)
        except InterruptedError:
            continue
        except OSError:
            break
        if not chunk:
            break
        try:
            sink.write(chunk)
        except Exception:  # RotatingLog.write does not raise; a reader that stopped would block the writer
            pass
    if close:
        try:
            os.close(fd)
        except OSError:
            pass


class OwnOutput:
    """The process's stdout and stderr going through a pipe to a RotatingLog; close() (at exit)
    sends every line still in the pipe to the log: the last ones, a final traceback included."""

    def __init__(self, sink: RotatingLog, pump: threading.Thread, saved: tuple[int, int]) -> None:
        self.sink, self.pump, self._saved = sink, pump, saved
        self._closed = False

    def close(self, timeout_s: float = 5.0) -> None:
        if self._closed:
            return
        self._closed = True
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        # fds 1 and 2 were the pipe's only write ends: pointing them elsewhere ends the pipe,
        # so the pump reads what is left and stops
        for fd, saved in zip((1, 2), self._saved):
            os.dup2(saved, fd)
            os.close(saved)
        self.pump.join(timeout_s)
        self.sink.close()


def log_own_output_to(path: Path, max_bytes: int, backups: int) -> OwnOutput:
    """This process's stdout and stderr (its log lines, and anything a library prints) into a
    log rotated by size like its children's: the supervisor's own, which `htnlift up` points at
    supervisor.log. Closed at exit (atexit), so nothing written before it is lost."""
    path.parent.mkdir(parents=True, exist_ok=True)
    sink = RotatingLog(path, max_bytes, backups)
    read_end, write_end = os.pipe()
    saved = (os.dup(1), os.dup(2))  # where output goes once the log is closed (at exit)
    for fd in (1, 2):
        os.dup2(write_end, fd)
    os.close(write_end)
    pump = threading.Thread(target=_pump_fd, args=(read_end, sink, True), daemon=True, name="log-supervisor")
    pump.start()
    own = OwnOutput(sink, pump, saved)
    atexit.register(own.close)
    return own


@dataclass
class Child:
    name: str
    argv: list[str]
    proc: subprocess.Popen | None = None
    started_at: float = 0.0
    start_ticks: int | None = None
    restarts: int = 0
    backoff_s: float = 0.0
    next_start: float = 0.0
    last_exit: str = ""
    log_path: Path = field(default_factory=Path)
    state: str = "starting"  # running | backoff | crash-loop | stopped
    recent_exits: deque = field(default_factory=deque)
    unhealthy_since: float = 0.0
    served: bool = False  # has answered SERVING since its start
    kill_reason: str = ""
    flooded: bool = False  # its health port SERVING while its gRPC port does not answer
    flooded_since: float = 0.0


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


def supervised_names(config: Config) -> tuple[str, ...]:
    names = tuple(config.supervisor.services) or SERVICE_NAMES
    unknown = [n for n in names if n not in SERVICE_NAMES]
    if unknown:
        raise ValueError(f"supervisor.services names unknown services {unknown}; services are {list(SERVICE_NAMES)}")
    return names


class Supervisor:
    def __init__(self, config: Config, config_path: str | None = None, names: tuple[str, ...] | None = None):
        self.config = config
        self.run_dir = config.run_path
        self.logs = self.run_dir / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        names = names if names is not None else supervised_names(config)
        self.children = [
            Child(n, child_argv(n, config_path), log_path=self.logs / f"{n}.log") for n in ("router", *names)
        ]
        self.stopping = threading.Event()
        self._changed = threading.Event()
        self.started_at = time.time()
        self._sinks: dict[str, RotatingLog] = {}

    # -- state ---------------------------------------------------------------------------
    def state(self) -> dict:
        return {
            "supervisor_pid": os.getpid(),
            "supervisor_start": process_start(os.getpid()),
            "started_at": self.started_at,
            "children": {
                c.name: {
                    "pid": c.proc.pid if c.proc and c.proc.poll() is None else None,
                    "start": c.start_ticks if c.proc and c.proc.poll() is None else None,
                    "started_at": c.started_at,
                    "restarts": c.restarts,
                    "last_exit": c.last_exit,
                    "state": c.state,
                    "flooded": c.flooded,
                }
                for c in self.children
            },
        }

    def _save(self) -> None:
        write_json(self.run_dir / STATE_FILE, self.state())

    # -- children ------------------------------------------------------------------------
    def _start(self, child: Child) -> None:
        sink = self._sinks.get(child.name)
        if sink is None:
            sup = self.config.supervisor
            sink = self._sinks[child.name] = RotatingLog(child.log_path, sup.log_max_bytes, sup.log_backups)
        child.proc = subprocess.Popen(
            child.argv,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env={**os.environ, PARENT_ENV: str(os.getpid())},
        )
        threading.Thread(target=_pump, args=(child.proc.stdout, sink), daemon=True, name=f"log-{child.name}").start()
        child.started_at = time.time()
        child.start_ticks = process_start(child.proc.pid)
        child.state, child.unhealthy_since, child.kill_reason, child.served = "running", 0.0, "", False
        child.flooded = False
        log.info("started", extra={"child": child.name, "pid": child.proc.pid, "restarts": child.restarts})

    def _reap(self, child: Child, now: float) -> None:
        rc = child.proc.poll() if child.proc else None
        if rc is None:
            if child.proc and now - child.started_at > self.config.supervisor.stable_after_s:
                child.backoff_s = 0.0
            return
        cause = child.kill_reason or exit_cause(rc)
        child.last_exit = cause
        child.proc = None
        sup = self.config.supervisor
        child.recent_exits.append(now)
        while child.recent_exits and now - child.recent_exits[0] > sup.restart_window_s:
            child.recent_exits.popleft()
        if rc == EXIT_CONFIG:  # restarting would fail the same way (the router too: htnlift exits 2 on bad config)
            child.state, child.next_start = "stopped", float("inf")
            child.last_exit = f"{cause}: a configuration error, not restarted (fix it, then htnlift down && htnlift up)"
            log.error(
                "child's configuration cannot be used; left stopped",
                extra={"child": child.name, "cause": cause, "log_tail": tail(child.log_path)},
            )
            return
        if len(child.recent_exits) > sup.max_restarts:
            child.state, child.next_start = "crash-loop", float("inf")
            log.error(
                "child keeps dying; left stopped (htnlift down && htnlift up to try again)",
                extra={"child": child.name, "cause": cause, "exits": len(child.recent_exits)},
            )
            return
        child.backoff_s = sup.backoff_initial_s if child.backoff_s == 0 else min(child.backoff_s * 2, sup.backoff_max_s)
        child.next_start = now + child.backoff_s
        child.restarts += 1
        child.state = "backoff"
        log.warning(
            "child died; restarting",
            extra={"child": child.name, "cause": cause, "backoff_s": child.backoff_s, "log_tail": tail(child.log_path)},
        )

    def check_health(self, now: float) -> None:
        """Kill a service that is alive but has not been SERVING for unhealthy_after_s: hung. Its
        health port tells: it answers on threads of its own, so a service whose gRPC port is
        saturated by clients (flooded) still answers SERVING there, and is left running."""
        sup = self.config.supervisor
        live = [(c, c.proc) for c in self.children[1:] if c.proc is not None and c.proc.poll() is None]
        if not live:
            return

        def probe(child: Child) -> tuple[str, str]:
            """Its health port's answer, and its gRPC port's when the health port says SERVING."""
            svc = self.config.service(child.name)
            status = health_status(svc.health_target, timeout_s=1.0)
            if status != "SERVING" or svc.health_target == svc.target:
                return status, ""
            return status, health_status(svc.target, timeout_s=1.0)

        with ThreadPoolExecutor(max_workers=len(live), thread_name_prefix="health") as pool:  # at once, not 2 s each
            answers = list(pool.map(probe, [c for c, _ in live]))
        for (child, proc), (status, grpc_port) in zip(live, answers):
            if status == "SERVING":
                child.unhealthy_since, child.served = 0.0, True
                if grpc_port:
                    self._note_flood(child, grpc_port != "SERVING", now)
                if child.flooded and now - child.flooded_since >= sup.flooded_max_s and child.proc is proc:
                    # a port that answers nothing this long is wedged, or as good as down: restart it
                    child.kill_reason = f"restarted: flooded for {now - child.flooded_since:.0f} s"
                    log.warning(
                        "child flooded too long; killing it",
                        extra={"child": child.name, "flooded_max_s": sup.flooded_max_s},
                    )
                    proc.kill()
                continue
            if not child.served and now - child.started_at < sup.health_grace_s:
                continue  # still starting: not a fault yet
            child.unhealthy_since = child.unhealthy_since or now
            if now - child.unhealthy_since >= sup.unhealthy_after_s and child.proc is proc:
                child.kill_reason = f"restarted: {status} for {now - child.unhealthy_since:.0f} s"
                log.warning("child unhealthy; killing it", extra={"child": child.name, "health": status})
                proc.kill()

    def _note_flood(self, child: Child, flooded: bool, now: float) -> None:
        if flooded != child.flooded:
            child.flooded = flooded
            child.flooded_since = now if flooded else 0.0
            if flooded:
                log.warning(
                    "child flooded: its health port answers SERVING but its gRPC port does not (clients "
                    "hold every call it takes); not restarted",
                    extra={"child": child.name},
                )
            else:
                log.info("child no longer flooded", extra={"child": child.name})
            self._changed.set()  # the main loop writes the state (one writer of state.json)

    def _health_loop(self) -> None:
        period = self.config.supervisor.health_period_s
        while not self.stopping.wait(period):
            try:
                self.check_health(time.time())
            except Exception:  # a probe that fails is no reason to stop probing
                log.exception("health check failed")

    def step(self) -> bool:
        """One supervision pass; True when anything changed."""
        now = time.time()
        changed = False
        for child in self.children:
            if child.proc is not None:
                before = (child.restarts, child.state)
                self._reap(child, now)
                changed |= (child.restarts, child.state) != before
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
            c.state = "stopped"
        for sink in self._sinks.values():
            sink.close()

    def run(self) -> int:
        lock = os.open(self.run_dir / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log.error("another supervisor holds this run dir", extra={"run_dir": str(self.run_dir)})
            os.close(lock)
            return EXIT_LOCKED
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: self.stopping.set())
        write_pid_file(self.run_dir / PID_FILE)
        log.info("supervising", extra={"children": [c.name for c in self.children], "run_dir": str(self.run_dir)})
        threading.Thread(target=self._health_loop, daemon=True, name="health").start()
        try:
            while not self.stopping.is_set():
                if self.step() or self._changed.is_set():
                    self._changed.clear()
                    self._save()
                self.stopping.wait(0.1)
        finally:
            self.stop_children()
            self._save()
            (self.run_dir / PID_FILE).unlink(missing_ok=True)
            log.info("stopped")
            os.close(lock)  # the lock goes last: nothing of this stack is left running
        return 0


def run_supervisor(config: Config, config_path: str | None, log_file: str = "") -> int:
    own = None
    if log_file:  # `htnlift up`: its own output rotated like its children's
        sup = config.supervisor
        own = log_own_output_to(Path(log_file), sup.log_max_bytes, sup.log_backups)
    setup_logging("supervisor", config.log_level, config.log_format)
    try:
        return Supervisor(config, config_path).run()
    except Exception:
        log.exception("supervisor failed")  # into the log, before it is closed
        raise
    finally:
        if own is not None:
            own.close()
