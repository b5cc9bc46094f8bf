"""The in-process backend: the total-order HTN search of search.py, run in killable worker
processes (workers.py). Imports run one way: this module uses the pool, the pool's workers use
the search, and the search uses neither."""

from __future__ import annotations

import threading
import time
from collections import OrderedDict

from . import ERROR, TIMEOUT, UNSOLVABLE, SearchResult

# re-exported: planner/hddl.py reads the search from here
from .search import Compiled as Compiled
from .search import compile_domain as compile_domain
from .search import search_tasks as search_tasks
from .search import total_order as total_order
from .workers import WorkerPool


class InProcessBackend:
    """The search (search.py), run in killable worker processes (workers.py). Domains are compiled
    here once, keyed by their text's sha256 (an id() would be reused by Python), and sent to a
    worker the first time it searches one."""

    name = "inprocess"
    MAX_COMPILED = 64

    def __init__(self):
        self._compiled: OrderedDict[str, Compiled] = OrderedDict()
        self._lock = threading.Lock()
        self.pool = WorkerPool()

    def _compile(self, domain) -> Compiled:
        key = domain.sha256
        with self._lock:
            comp = self._compiled.get(key)
            if comp is not None:
                self._compiled.move_to_end(key)
                return comp
        comp = compile_domain(domain.base)
        with self._lock:
            self._compiled[key] = comp
            while len(self._compiled) > self.MAX_COMPILED:
                self._compiled.popitem(last=False)
        return comp

    def warm(self, n: int) -> None:
        self.pool.warm(n)

    def solve(self, domain, problem, timeout_s: float, cancelled=None) -> SearchResult:
        start = time.perf_counter()
        try:
            comp = self._compile(domain)
        except (ValueError, KeyError) as exc:
            return SearchResult(
                ERROR, f"in-process planner: {type(exc).__name__}: {exc}", seconds=time.perf_counter() - start
            )
        init = [(p, *a) for p, a in problem.init]
        goals = [(p, *a) for p, a in problem.goals]
        try:
            worker = self.pool.take()
        except (RuntimeError, OSError) as exc:
            return SearchResult(ERROR, f"in-process planner: {exc}", seconds=time.perf_counter() - start)
        reusable = False
        try:
            res, reusable = worker.search(
                domain.sha256, comp, list(problem.objects), init, goals, [problem.task], timeout_s, cancelled, start
            )
        finally:
            self.pool.give_back(worker, reusable)
        if res.outcome == UNSOLVABLE:
            res.reason = "in-process planner: no decomposition reaches the goal"
        elif res.outcome == TIMEOUT and res.reason.startswith("no plan by the deadline"):
            res.reason = f"no plan within {timeout_s:.3g} s; search stopped"
        return res

    def close(self) -> None:
        self.pool.close()
        with self._lock:
            self._compiled.clear()
