"""Killable search processes for the in-process planner.

A search in a thread cannot be stopped from outside, so each in-process search runs in a
long-lived worker process. The worker stops itself at its deadline (the search checks it every
few hundred steps); should it not answer by the deadline plus a short grace, or the caller
cancel, its process group is killed and the next search gets a fresh worker, as Aries's
servers are. Workers keep the compiled domains they were sent, keyed by the domain text's
sha256, so a search sends only its problem."""

from __future__ import annotations

import multiprocessing
import os
import queue
import signal
import threading
import time
from collections import OrderedDict

from . import ERROR, TIMEOUT, SearchResult
from .search import search_tasks

GRACE_S = 0.2  # past its deadline, a worker gets this long to report before it is killed
# a worker that cannot answer a ping in this long is hung (one that died answers at once: its
# pipe closes). The first includes the fork server's imports: beside two busy eval workers on
# two cores that took over 30 s, and the episode then failed at planning for the machine's load
START_TIMEOUT_S = 120.0
DOMAINS_PER_WORKER = 32  # compiled domains a worker keeps (least recently used dropped)
PARENT_POLL_S = 0.2  # how often a worker checks that its planner is still alive

_CONTEXT = None
_CONTEXT_LOCK = threading.Lock()


def context():
    """A fork server, started once: its children carry none of the parent's gRPC threads, and
    fork from a process that has the planner's modules imported already."""
    global _CONTEXT
    with _CONTEXT_LOCK:
        if _CONTEXT is None:
            ctx = multiprocessing.get_context("forkserver")
            # unified-planning's protocol writer takes about 3 s to import: a user's HDDL for
            # Aries is read and converted in a child (hddl.solve_up_text), which must not pay it
            ctx.set_forkserver_preload(
                [
                    "htnlift.planner.hddl",
                    "htnlift.planner.backends.search",
                    "htnlift.planner.backends.aries",
                    "unified_planning.io",
                    "unified_planning.engines",
                    "unified_planning.grpc.proto_writer",
                    "unified_planning.grpc.proto_reader",
                ]
            )
            _CONTEXT = ctx
        return _CONTEXT


def start_by(proc, child_end, until: float) -> bool:
    """Start `proc`, a child of the fork server, waiting until `until` (time.perf_counter) at
    most, then close the parent's copy of the child's pipe end. The fork server's first start
    imports the planner's modules (1.5 to 3 s), and a search with a 1 s deadline must not wait
    that long for it: False when it has not started by then, and it is killed once it has."""
    done = threading.Event()

    def start() -> None:
        try:
            proc.start()
        finally:
            child_end.close()
            done.set()

    threading.Thread(target=start, name="search-start", daemon=True).start()
    if done.wait(max(0.0, until - time.perf_counter())):
        return True
    threading.Thread(target=_kill_once_started, args=(proc, done), name="search-late", daemon=True).start()
    return False


def _kill_once_started(proc, started: threading.Event) -> None:
    if started.wait(START_TIMEOUT_S):
        kill(proc, join_s=5)


def kill(proc, join_s: float = 1.0) -> None:
    """A search child killed with its process group, then reaped. The child makes its group
    (setpgid) first thing, but one killed before that has none: it is killed by pid as well,
    or it would run on (a portfolio's loser, cancelled 40 ms after it started, ran for a second)."""
    if proc.pid is None:  # its start failed: nothing runs
        return
    if proc.is_alive():  # once reaped, its pid (and group id) may be another process's
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        try:
            proc.kill()
        except (ProcessLookupError, ValueError):  # reaped already, or closed
            pass
    proc.join(timeout=join_s)


def _watch_parent(pid: int) -> None:
    """Exit as soon as the planner that uses this worker is gone, even in the middle of a search
    (which never reads the pipe that would tell): a killed planner leaves no search running."""
    while True:
        time.sleep(PARENT_POLL_S)
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            os._exit(1)
        except PermissionError:
            pass


def _serve(conn, parent_pid: int) -> None:
    """The worker's loop: ("domain", key, compiled) and ("search", key, objects, init, goals,
    tasks, timeout_s) in, a SearchResult out for each search. The parent is trusted (it made
    this process); what it sends was validated before."""
    os.setpgid(0, 0)  # a group of its own: killed as one
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()
    domains: OrderedDict[str, object] = OrderedDict()
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return  # the parent is gone
        kind = msg[0]
        if kind == "ping":
            conn.send("pong")
        elif kind == "domain":
            _k, key, comp = msg
            domains[key] = comp
            domains.move_to_end(key)
            while len(domains) > DOMAINS_PER_WORKER:
                domains.popitem(last=False)
        elif kind == "search":
            _k, key, objects, init, goals, tasks, timeout_s = msg
            comp = domains.get(key)
            if comp is None:
                conn.send(SearchResult(ERROR, "in-process worker: the domain was not sent"))
                continue
            domains.move_to_end(key)
            start = time.perf_counter()
            try:
                res = search_tasks(comp, objects, init, goals, tasks, start + timeout_s)
            except Exception as exc:  # a bug or an input the search cannot take: an answer, not a dead worker
                res = SearchResult(ERROR, f"in-process planner: {type(exc).__name__}: {exc}")
            res.seconds = time.perf_counter() - start
            conn.send(res)


class SearchWorker:
    """One worker process and the domains it holds."""

    def __init__(self):
        ctx = context()
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_serve, args=(child, os.getpid()), daemon=True, name="htnlift-search")
        self.proc.start()
        child.close()
        self.domains: OrderedDict[str, None] = OrderedDict()  # keys the worker holds, in its LRU order
        self.conn.send(("ping",))
        try:
            started = self.conn.poll(START_TIMEOUT_S) and self.conn.recv() == "pong"
        except (EOFError, OSError):  # it died starting
            started = False
        if not started:
            self.kill()
            raise RuntimeError(
                f"an in-process search worker did not start (it exited, or gave no answer in {START_TIMEOUT_S:.0f} s)"
            )

    @property
    def pid(self) -> int | None:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.is_alive()

    def kill(self) -> None:
        kill(self.proc, join_s=2)
        self.conn.close()

    def search(
        self, key, compiled, objects, init, goals, tasks, timeout_s, cancelled, start
    ) -> tuple[SearchResult, bool]:
        """One search, its deadline start + timeout_s (perf_counter). (result, reusable):
        reusable is false when the worker was killed or died."""
        if key in self.domains:
            self.domains.move_to_end(key)
        else:
            self.conn.send(("domain", key, compiled))
            self.domains[key] = None
            while len(self.domains) > DOMAINS_PER_WORKER:  # the same LRU as the worker's
                self.domains.popitem(last=False)
        left = max(timeout_s - (time.perf_counter() - start), 0.001)
        self.conn.send(("search", key, objects, init, goals, tasks, left))
        deadline = start + timeout_s
        while True:
            if self.conn.poll(0.005):
                try:
                    res = self.conn.recv()
                except (EOFError, OSError):
                    return SearchResult(ERROR, "the in-process search died", seconds=time.perf_counter() - start), False
                if not isinstance(res, SearchResult):
                    return SearchResult(ERROR, "the in-process worker answered out of turn"), False
                res.seconds = time.perf_counter() - start
                return res, True
            if cancelled is not None and cancelled():
                self.kill()
                return SearchResult(ERROR, "cancelled by the caller", seconds=time.perf_counter() - start), False
            if not self.alive():
                return SearchResult(ERROR, "the in-process search died", seconds=time.perf_counter() - start), False
            if time.perf_counter() > deadline + GRACE_S:
                self.kill()  # it did not stop itself: stop it
                why = f"no plan within {timeout_s:.3g} s; search killed"
                return SearchResult(TIMEOUT, why, seconds=time.perf_counter() - start), False


class WorkerPool:
    """Idle workers to reuse; a worker is in use by one search at a time. The planner engine's
    slots bound how many searches run, so the pool never holds more workers than slots."""

    def __init__(self):
        self._idle: queue.LifoQueue[SearchWorker] = queue.LifoQueue()
        self._lock = threading.Lock()
        self._all: set[SearchWorker] = set()

    def take(self) -> SearchWorker:
        while True:
            try:
                w = self._idle.get_nowait()
            except queue.Empty:
                break
            if w.alive():
                return w
            self._forget(w)
        w = SearchWorker()
        with self._lock:
            self._all.add(w)
        return w

    def give_back(self, w: SearchWorker, reusable: bool) -> None:
        if reusable and w.alive():
            self._idle.put(w)
        else:
            self._forget(w)

    def _forget(self, w: SearchWorker) -> None:
        with self._lock:
            self._all.discard(w)
        w.kill()

    def warm(self, n: int) -> None:
        """Start n workers ahead of the first search."""
        ws = [self.take() for _ in range(n)]
        for w in ws:
            self.give_back(w, True)

    def pids(self) -> list[int]:
        with self._lock:
            return [w.pid for w in self._all if w.pid is not None]

    def close(self) -> None:
        with self._lock:
            ws = list(self._all)
            self._all.clear()
        for w in ws:
            w.kill()
