"""The planner: from a formal goal and a scene to a plan, under a hard deadline, with a
bounded number of concurrent searches."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from prometheus_client import Counter, Gauge, Histogram

from ..common.alfred import Ontology, load_ontology
from ..common.alfred.hddl import EXECUTION
from ..common.config import Config, ConfigError
from ..common.contracts import ERROR, PLAN, TIMEOUT, UNSOLVABLE, UNSUPPORTED, PlannerBusy, PlanOutcome, Scene, TreeNode
from ..common.domain_store import DomainStoreError
from ..common.goal import FormalGoal
from .backends import Backend, SearchResult
from .backends.aries import AriesBackend
from .backends.inprocess import InProcessBackend
from .backends.panda import PandaBackend, find_panda
from .backends.portfolio import PortfolioBackend
from .domains import DomainError, DomainRegistry
from .problem import ProblemError, build_problem

SEARCH_SECONDS = Histogram(
    "htnlift_planner_search_seconds",
    "HTN search time, by backend, domain and outcome",
    ["backend", "domain", "outcome"],
    buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.2, 0.5, 1, 2, 5, 10, 30, 60, 120),
)
TIMEOUTS = Counter("htnlift_planner_timeouts_total", "searches killed at their deadline", ["backend", "domain"])
ERRORS = Counter("htnlift_planner_errors_total", "searches that ended in an error", ["backend", "domain"])
OVERRUNS = Counter(
    "htnlift_planner_overruns_total", "searches that outlived their deadline by more than 1 s", ["backend"]
)
INFLIGHT = Gauge("htnlift_planner_inflight", "search slots in use now (a portfolio search holds two)")
PANDA_BACKENDS = ("panda", "portfolio")  # the backends PANDA's binaries make
MAX_BINDINGS = 3  # alternative role bindings tried after an unsolvable one


@dataclass
class HddlOutcome:
    """The answer to a user's HDDL problem: the plan in the IPC 2020 HTN format when PLAN."""

    outcome: str  # PLAN | UNSOLVABLE | TIMEOUT | ERROR | UNSUPPORTED
    reason: str
    backend: str
    plan: str = ""
    actions: list[tuple[str, tuple[str, ...]]] = field(default_factory=list)
    search_seconds: float = 0.0


def to_steps(actions, names: dict[str, str]) -> list[tuple[str, tuple[str, ...]]]:
    """Primitive actions as the controller executes them: ALFRED's action on scene ids."""
    steps = []
    for name, args in actions:
        ex = EXECUTION[name]
        ids = [names.get(args[ex.target], args[ex.target])]
        if ex.receptacle is not None:
            ids.append(names.get(args[ex.receptacle], args[ex.receptacle]))
        steps.append((ex.action, tuple(ids)))
    return steps


class PlannerEngine:
    def __init__(
        self,
        ontology: Ontology,
        registry: DomainRegistry,
        backends: dict[str, Backend],
        *,
        max_concurrent: int,
        default_timeout_s: float,
        default_backend: str,
        max_timeout_s: float = 120.0,
        default_hddl_backend: str = "",
    ):
        self.ontology = ontology
        self.registry = registry
        self.backends = backends
        self.default_backend = default_backend
        self.default_hddl_backend = default_hddl_backend or default_backend  # PlanHDDL's
        self.max_concurrent = max_concurrent
        self.default_timeout_s = default_timeout_s
        self.max_timeout_s = max_timeout_s
        self._slots = threading.BoundedSemaphore(max_concurrent)
        self._taking = threading.Lock()

    def deadline_s(self, timeout_s: float) -> float:
        """The search's hard timeout: the default for 0, NaN or a negative value, never more than
        max_timeout_s (inf included): no request can disable or stretch the deadline."""
        if math.isnan(timeout_s) or timeout_s <= 0:
            timeout_s = self.default_timeout_s
        return min(timeout_s, self.max_timeout_s)

    def refusal(self, backend_name: str) -> str:
        """Why a search by backend_name can never run here ("" when it can): an unknown backend,
        or one holding more slots than there are. An answer (ERROR), not PlannerBusy, which
        clients retry; given before any metric, so a request's name never becomes a label."""
        if backend_name not in self.backends:
            missing = backend_name in PANDA_BACKENDS
            why = ": PANDA's binaries are missing (`make panda`, planner.panda_bin_dir)" if missing else ""
            return f"unknown backend {backend_name!r}{why}; have {', '.join(sorted(self.backends))}"
        need = self.slots_of(backend_name)
        if need <= self.max_concurrent:
            return ""
        return f"a {backend_name} search holds {need} search slots; planner.max_concurrent is {self.max_concurrent}"

    def slots_of(self, backend_name: str) -> int:
        """The search slots a search by backend_name holds (a portfolio runs two searches)."""
        return getattr(self.backends.get(backend_name), "search_slots", 1)

    def _take_slots(self, backend_name: str) -> int:
        """backend_name's search slots, taken at once or not at all (under a lock: two portfolio
        searches must not each take one and both be refused): PlannerBusy when they are not free."""
        need = self.slots_of(backend_name)
        with self._taking:
            taken = 0
            while taken < need and self._slots.acquire(blocking=False):
                taken += 1
            if taken < need:
                for _ in range(taken):
                    self._slots.release()
                raise PlannerBusy("every search slot is busy")
        INFLIGHT.inc(taken)
        return taken

    def _give_slots(self, taken: int) -> None:
        INFLIGHT.dec(taken)
        for _ in range(taken):
            self._slots.release()

    def plan(
        self,
        goal: FormalGoal,
        scene: Scene,
        backend: str = "",
        timeout_s: float = 0.0,
        cancelled: Callable[[], bool] | None = None,
    ) -> PlanOutcome:
        name = backend or self.default_backend
        if why := self.refusal(name):
            return PlanOutcome(ERROR, why, backend=name)
        taken = self._take_slots(name)
        try:
            return self._plan(goal, scene, name, self.deadline_s(timeout_s), cancelled)
        finally:
            self._give_slots(taken)

    def _plan(self, goal, scene, backend_name, timeout_s, cancelled) -> PlanOutcome:
        version = self.registry.version.version if self.registry.version else ""
        backend = self.backends[backend_name]  # plan() refused an unknown one
        domains = self.registry.for_task(goal.task_type)
        accepts = self.registry.accepts
        if not domains:
            why = (
                self.registry.errors.get(goal.task_type)
                or f"no domain for task type {goal.task_type!r} in version {version or '(none loaded)'}"
            )
            return self._record(PlanOutcome(ERROR, why, backend=backend_name, version=version), timeout_s, 0.0)
        start = time.perf_counter()
        last = PlanOutcome(UNSOLVABLE, "no domain found a plan", backend=backend_name, version=version)
        for dom in domains:
            for choice in range(MAX_BINDINGS):
                left = timeout_s - (time.perf_counter() - start)
                if left <= 0:
                    return self._record(
                        PlanOutcome(
                            TIMEOUT,
                            f"no plan within {timeout_s:.3g} s",
                            backend=backend_name,
                            domain=dom.info.name,
                            version=version,
                        ),
                        timeout_s,
                        time.perf_counter() - start,
                    )
                try:
                    ir = build_problem(goal, scene, dom.info, self.ontology, choice=choice, accepts=accepts)
                except ProblemError as exc:
                    if choice == 0:  # later choices running out says less than the search did
                        last = PlanOutcome(
                            UNSOLVABLE, str(exc), backend=backend_name, domain=dom.info.name, version=version
                        )
                    break
                res: SearchResult = backend.solve(dom, ir, left, cancelled)
                out = PlanOutcome(
                    res.outcome,
                    res.reason,
                    backend=backend_name,
                    domain=dom.info.name,
                    version=version,
                    names=ir.names,
                    search_seconds=res.seconds,
                )
                if res.outcome == PLAN:
                    out.primitives = res.actions
                    out.steps = to_steps(res.actions, ir.names)
                    out.tree = [
                        TreeNode(n.task, tuple(ir.names.get(a) or a for a in n.args), n.method, n.children)
                        for n in res.tree
                    ]
                    return self._record(out, timeout_s, time.perf_counter() - start)
                last = out
                if res.outcome != UNSOLVABLE:
                    return self._record(out, timeout_s, time.perf_counter() - start)
        return self._record(last, timeout_s, time.perf_counter() - start)

    def plan_hddl(
        self,
        domain_text: str,
        problem_text: str,
        backend: str = "",
        timeout_s: float = 0.0,
        cancelled: Callable[[], bool] | None = None,
    ) -> HddlOutcome:
        """A user's own HDDL domain and problem, with the same slots, deadlines and metrics as
        `plan` (domain label "hddl": user text never becomes a label)."""
        from . import hddl

        name = backend or self.default_hddl_backend
        if why := self.refusal(name):
            return HddlOutcome(ERROR, why, name)
        taken = self._take_slots(name)
        timeout_s = self.deadline_s(timeout_s)
        start = time.perf_counter()
        try:
            res = hddl.solve(self.backends[name], domain_text, problem_text, timeout_s, cancelled)
            out = HddlOutcome(res.outcome, res.reason, name, actions=res.actions)
            if res.outcome == PLAN:
                try:
                    out.plan = res.plan_text or hddl.written_plan(res, domain_text, problem_text)
                except ValueError as exc:
                    out = HddlOutcome(ERROR, f"{name}: {exc}", name)
        finally:
            self._give_slots(taken)
        elapsed = time.perf_counter() - start
        out.search_seconds = elapsed
        SEARCH_SECONDS.labels(name, "hddl", out.outcome).observe(elapsed)
        if out.outcome == TIMEOUT:
            TIMEOUTS.labels(name, "hddl").inc()
        elif out.outcome in (ERROR, UNSUPPORTED):
            ERRORS.labels(name, "hddl").inc()
        if elapsed > timeout_s + 1.0:
            OVERRUNS.labels(name).inc()
        return out

    def _record(self, out: PlanOutcome, timeout_s: float, elapsed: float) -> PlanOutcome:
        out.search_seconds = elapsed
        SEARCH_SECONDS.labels(out.backend, out.domain or "-", out.outcome).observe(elapsed)
        if out.outcome == TIMEOUT:
            TIMEOUTS.labels(out.backend, out.domain or "-").inc()
        elif out.outcome == ERROR:
            ERRORS.labels(out.backend, out.domain or "-").inc()
        if elapsed > timeout_s + 1.0:
            OVERRUNS.labels(out.backend).inc()
        return out

    def close(self) -> None:
        for b in self.backends.values():
            b.close()


def make_engine(config: Config, log=None, strict: bool = False) -> PlannerEngine:
    """The planner with the configured domains; strict: a store that cannot be read raises."""
    ontology = load_ontology(config.alfred_path)
    registry = DomainRegistry(ontology)
    pc = config.planner
    path = config.resolve(pc.domains)
    try:
        registry.load(path)
    except (DomainStoreError, DomainError) as exc:
        if strict:
            raise
        if log:
            log.warning("no domains loaded yet", extra={"path": str(path), "error": str(exc)})
    backends = {"aries": AriesBackend(), "inprocess": InProcessBackend()}
    panda = find_panda(pc.panda_bin_dir)
    if panda:
        backends["panda"] = PandaBackend(panda, memory_mib=pc.child_memory_mib, file_mib=pc.child_file_mib)
        backends["portfolio"] = PortfolioBackend([backends["inprocess"], backends["panda"]], backends["panda"])
    engine = PlannerEngine(
        ontology,
        registry,
        backends,
        max_concurrent=pc.max_concurrent,
        default_timeout_s=pc.timeout_s,
        default_backend=pc.backend,
        max_timeout_s=pc.max_timeout_s,
        default_hddl_backend=pc.hddl_backend,
    )
    for key, name in (("planner.backend", pc.backend), ("planner.hddl_backend", pc.hddl_backend)):
        # refused at start, not at every search
        if name and (why := engine.refusal(name)):
            engine.close()
            raise ConfigError(f"{key}: {why}")
    return engine
