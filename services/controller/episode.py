"""One episode on the robot side (dissertation 4.8): language -> exploration and mapping ->
inventory -> plan -> execution by FILM's deterministic policy, with re-planning.

The runner keeps the stages and the budgets; the jobs are its parts: acting under budgets
(acting.py), the belief about the scene (belief.py), searching for what the map lacks
(object_search.py), approach and targeting (approach.py), execution and recovery
(execution.py). It acts only through the agent interface and reaches language, the map and
the planner through the contracts of `common.contracts`, so the same code runs with the
in-process engines or the running services (runtime.py)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from ..common.contracts import Agent, Instruction, InstructionError, Language, MapView, Planner, ServiceError
from ..common.goal import FormalGoal
from .acting import (
    ActionRecord,
    Actor,
    BudgetExceeded,
    EpisodeLimits,
    EpisodeOutcome,
    ExplorationStopped,
    ExploringView,
    StepFailed,
)
from .approach import Approach
from .belief import Belief, grounding_classes
from .execution import Execution
from .object_search import ObjectSearch, needed_classes, needs_met
from .policy.exploration import explore
from .policy.search import SearchPrior

PARSES_KEPT = 32  # an episode's parses remembered, by instruction and scene
MAPPED_CHECK_STEPS = 20  # how often exploration asks whether the goal's classes are all mapped
# an ungrounded parse at least this confident, naming what the map lacks, is searched for before
# the parse grounded in the map may replace it (chosen on the floor-plan holdout)
SEARCH_FIRST_CONFIDENCE = 0.5

__all__ = [
    "ActionRecord",
    "BudgetExceeded",
    "EpisodeLimits",
    "EpisodeOutcome",
    "EpisodeRunner",
    "Runtime",
    "StepFailed",
    "grounding_classes",
    "needed_classes",
]


@dataclass
class Runtime:
    """What an episode uses: language, this episode's map, the planner (in-process or clients of
    the services), the search prior, the ontology's class sets and the planner's deadline."""

    language: Language
    mapview: MapView
    planner: Planner
    prior: SearchPrior
    openable: frozenset[str]
    pickupable: frozenset[str]
    plan_timeout_s: float
    parser: str = ""


class EpisodeRunner:
    def __init__(
        self,
        agent: Agent,
        runtime: Runtime,
        limits: EpisodeLimits | None = None,
        on_event: Callable[[str, dict], None] | None = None,
    ) -> None:
        self.agent, self.rt = agent, runtime
        self.limits = limits or EpisodeLimits()
        self.out = EpisodeOutcome()
        self.on_event = on_event or (lambda kind, data: None)
        self.actor = Actor(agent, runtime.mapview, self.limits, self.out)
        self.belief = Belief(runtime.openable)
        self.approach = Approach(self.actor, self.belief, runtime.pickupable)
        self.execution = Execution(self.actor, self.belief, self.approach)
        self.search = ObjectSearch(self.actor, self.belief, self.approach, runtime.prior, self.inventory)
        self._parses: dict[Instruction, FormalGoal] = {}

    def _parse(self, instruction: str, steps: tuple[str, ...], scene: tuple[str, ...]) -> FormalGoal:
        """The goal parsed from the instruction in a scene; the parser is a function of these,
        and exploration asks again every few steps while the map's classes stay the same."""
        key = Instruction(instruction, tuple(steps), tuple(scene))
        if key not in self._parses:
            if len(self._parses) >= PARSES_KEPT:
                self._parses.pop(next(iter(self._parses)))
            self._parses[key] = self.rt.language.parse(key, self.rt.parser).goal
        return self._parses[key]

    def run(self, instruction: str, steps: tuple[str, ...] = ()) -> EpisodeOutcome:
        out = self.out
        try:
            t = time.perf_counter()
            out.stage = "vision"
            try:
                explore(
                    self.limits.explore,
                    self.agent,
                    ExploringView(self.actor),
                    self.limits.explore_steps,
                    on_step=self._stop_once_mapped(instruction, steps) if self.limits.stop_once_mapped else None,
                )
            except ExplorationStopped as stopped:
                self.on_event("explored", {"stopped": str(stopped)})
            out.seconds["explore"] = round(time.perf_counter() - t, 2)
            t = time.perf_counter()
            inventory = self.inventory()
            out.stage = "language"
            out.goal = self._ground(instruction, steps, inventory)
            out.seconds["language"] = round(time.perf_counter() - t, 2)
            self.on_event(
                "goal", {"task_type": out.goal.task_type, "object": out.goal.object, "parent": out.goal.parent}
            )
            out.stage = "vision"
            self.search.search_missing(out.goal)
            out.goal = self._reparse_if_unmapped(instruction, steps, out.goal)
            out.stage = "planning"
            for attempt in range(self.limits.replans + 1):
                out.replans = attempt
                t = time.perf_counter()
                plan = self.plan(out.goal)
                out.seconds["planning"] = out.seconds.get("planning", 0) + round(time.perf_counter() - t, 2)
                if plan is None:
                    return out
                out.stage = "control"
                if self.execution.run_with_recovery(plan):
                    out.plan_completed = True
                    out.reason = "plan executed"
                    return out
                self.on_event("replan", {"reason": out.reason})
                out.stage = "planning"
            out.stage = "control"
            return out
        except BudgetExceeded as exc:
            out.reason = str(exc)
            return out
        except ServiceError as exc:  # a dependency failed past its retries: the episode ends, reported
            out.reason, out.fault = str(exc), exc.service
            self.on_event("error", {"service": exc.service, "code": exc.code, "stage": out.stage})
            return out
        except InstructionError as exc:  # the instruction itself was refused
            out.reason = f"language: {exc.code}: {exc}"
            return out

    def _stop_once_mapped(self, instruction: str, steps: tuple[str, ...]) -> Callable:
        """Exploration's early stop: every MAPPED_CHECK_STEPS steps, the goal parsed with the
        map's classes; once it is the goal parsed without them (the map has not bent the parse)
        and the map holds every class it needs, more exploring would only cost steps (FILM
        explores until its goal is found, not for a fixed budget)."""
        checked = [0]

        def check(trace) -> None:
            if trace.steps - checked[0] < MAPPED_CHECK_STEPS:
                return
            checked[0] = trace.steps
            inv = self.rt.mapview.inventory()
            scene = grounding_classes(inv, self.rt.pickupable)
            self.out.stage = "language"  # these parses are language's: an llm failure here is a language one
            try:
                free = self._parse(instruction, steps, ())  # remembered after the first check
                goal = self._parse(instruction, steps, scene)
            except InstructionError:
                self.out.stage = "vision"
                return  # the parse after exploring says why
            self.out.stage = "vision"  # back to exploring (an llm failure above left it at language)
            if goal.fields() == free.fields() and needs_met(goal, (o.object_class for o in inv)):
                raise ExplorationStopped(f"what the goal needs is mapped after {trace.steps} steps")

        return check

    def _ground(self, instruction: str, steps: tuple[str, ...], inventory: list) -> FormalGoal:
        """The goal grounded in the mapped scene, unless the sentence plainly names what the map
        has not got yet: when the parse without the scene is confident, differs from the grounded
        one and needs classes the map lacks, those are searched for first (where the prior says
        they stand) and the parse grounded again in what the search mapped. A microwave not mapped
        yet must send the robot to find it, not turn "put it in the microwave" into the garbage can."""
        grounded = self._parse(instruction, steps, grounding_classes(inventory, self.rt.pickupable))
        free = self._parse(instruction, steps, ())
        if grounded.fields() == free.fields():
            self.out.grounding = "agreed"
            return grounded
        if free.confidence < SEARCH_FIRST_CONFIDENCE or self._mapped_for(free):
            self.out.grounding = "grounded"
            return grounded
        self.out.stage = "vision"
        self.search.search_missing(free)
        inventory = self.inventory()
        self.out.stage = "language"
        self.out.grounding = "searched, found" if self._mapped_for(free) else "searched, not found"
        return self._parse(instruction, steps, grounding_classes(inventory, self.rt.pickupable))

    def _reparse_if_unmapped(self, instruction: str, steps: tuple[str, ...], goal: FormalGoal) -> FormalGoal:
        """Language that recovers: when the map, searched, still lacks what the parse needs, the
        most likely parse among those the mapped scene allows (the joint decoder grounded in the
        mapped classes only, with no allowance for unseen small things), if that one's needs are
        mapped. A parse whose classes are missing has no plan, so this never costs a goal that
        had one; it turns "pan" said of a pot, or a lamp of the other kind, into the goal meant."""
        if self._mapped_for(goal):
            return goal
        mapped = tuple(o.object_class for o in self.inventory())
        if not mapped:
            return goal
        self.out.stage = "language"
        alternative = self._parse(instruction, steps, mapped)
        if alternative.fields() == goal.fields() or not self._mapped_for(alternative):
            return goal
        self.out.reparsed_from = goal.fields()
        changed = {k: v for k, v in alternative.fields().items() if goal.fields()[k] != v}
        self.on_event("reparsed", {"because": "the first parse needs what is not mapped", "changed": changed})
        return alternative

    def _mapped_for(self, goal: FormalGoal) -> bool:
        return needs_met(goal, (o.object_class for o in self.belief.objects.values()))

    def inventory(self) -> list:
        inv = self.rt.mapview.inventory()
        self.out.mapped_classes |= {o.object_class for o in inv}
        self.belief.refresh(inv)
        return inv

    def plan(self, goal: FormalGoal) -> list | None:
        self.inventory()
        out = self.rt.planner.plan(goal, self.belief.scene(self.agent.last.pose), timeout_s=self.rt.plan_timeout_s)
        self.out.plan_outcome = out.outcome
        if out.outcome != "PLAN":
            self.out.reason = f"planner: {out.outcome} {out.reason}".strip()
            return None
        self.out.plan = list(out.steps)
        for _action, args in out.steps:  # where the map put them, for the picture of the episode
            for a in args:
                o = self.belief.objects.get(a)
                if o is not None:
                    self.out.plan_objects.setdefault(a, (round(o.x, 2), round(o.z, 2)))
        self.on_event("plan", {"steps": len(out.steps)})
        return list(out.steps)
