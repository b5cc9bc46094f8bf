"""Acting within an episode's budgets: every primitive action goes through `Actor.act`, which
feeds the map, records the action and the path, teaches navigation what a bump or a stand
taught, and stops the episode when ALFRED's step or failure budget is spent."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from ..common.contracts import Agent, MapView
from ..common.goal import FormalGoal
from .policy.navigation import Navigator

WIDE_BERTH_M = 0.3
# last, a narrow berth: a fitted furniture box 0.14 m from floor the agent may stand on closes a
# gap at the agent's own radius, and the 0.25 m moves cannot follow the field's way around it
NARROW_BERTH_M = 0.05


def _never() -> bool:
    return False


@dataclass
class EpisodeLimits:
    max_steps: int = 1000
    max_failures: int = 10
    explore_steps: int = 300
    replans: int = 3
    search_receptacles: int = 4
    explore: str = "frontier"
    stop_once_mapped: bool = True  # exploration ends once what the parsed goal needs is mapped
    # asked before every action: a caller that went away (an RPC cancelled or past its
    # deadline) stops its episode at the next step instead of holding the controller
    cancelled: Callable[[], bool] = field(default=_never, repr=False, compare=False)


@dataclass
class ActionRecord:
    action: str
    target: str
    success: bool
    reason: str = ""


@dataclass
class EpisodeOutcome:
    goal: FormalGoal | None = None
    plan: list[tuple[str, tuple[str, ...]]] = field(default_factory=list)
    actions: list[ActionRecord] = field(default_factory=list)
    stage: str = "language"  # the stage the episode ended in
    reason: str = ""
    plan_outcome: str = ""
    plan_completed: bool = False
    mapped_classes: set[str] = field(default_factory=set)
    path: list[tuple[float, float]] = field(default_factory=list)
    plan_objects: dict[str, tuple[float, float]] = field(default_factory=dict)  # the plan's objects, mapped (x, z)
    seconds: dict[str, float] = field(default_factory=dict)
    replans: int = 0
    fault: str = ""  # the service whose failure ended the episode ("" when none did)
    # the first parse's fields, when it needed what the searched map lacks and the parse
    # grounded in what is mapped replaced it (empty when the first parse stood)
    reparsed_from: dict[str, object] = field(default_factory=dict)
    # how the goal was grounded in the map: "agreed" (the parse with the map's classes is the
    # one without), "grounded" (it differs; the one without was doubtful or had what it needs),
    # "searched, found" / "searched, not found" (a confident parse without the map named what it
    # lacked, and the search for it found it or did not); "" before language ran
    grounding: str = ""
    # (given up, taken instead): plan targets that kept failing, swapped for another mapped
    # instance of their class
    retargeted: list[tuple[str, str]] = field(default_factory=list)


class BudgetExceeded(Exception):
    pass


class EpisodeCancelled(BudgetExceeded):
    """The caller is gone: the episode ends at its next action, with what it did so far."""

    def __init__(self) -> None:
        super().__init__("cancelled: the caller went away")


class StepFailed(Exception):
    """A step that could not be done: StepFailed(reason) or StepFailed(reason, index of the step
    in the plan). Its text is the reason alone (a report says "could not reach Fridge_21 (2.88 m
    away)", not the arguments' tuple)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "a step failed"


class Actor:
    """The agent, this episode's map and navigation, under the episode's budgets."""

    def __init__(self, agent: Agent, mapview: MapView, limits: EpisodeLimits, out: EpisodeOutcome) -> None:
        self.agent, self.mapview, self.limits, self.out = agent, mapview, limits, out
        self.nav = Navigator(mapview.frame)
        # wide berth first: the floor near furniture is where moves are refused (a bump is a failure)
        self.wide_nav = Navigator(
            mapview.frame, collisions=self.nav.collisions, visited=self.nav.visited, radius_m=WIDE_BERTH_M
        )
        self.narrow_nav = Navigator(
            mapview.frame, collisions=self.nav.collisions, visited=self.nav.visited, radius_m=NARROW_BERTH_M
        )

    def act(self, action: str, target: str = "", pixel=None):
        if self.limits.cancelled():
            raise EpisodeCancelled()
        if self.agent.steps >= self.limits.max_steps:
            raise BudgetExceeded(f"step budget of {self.limits.max_steps} spent")
        before = self.agent.last.pose
        obs = self.agent.act(action, pixel=pixel)
        self.mapview.update(obs)
        self.out.actions.append(ActionRecord(action, target, obs.success, obs.reason))
        self.out.path.append((obs.pose.x, obs.pose.z))
        self.nav.record(before, action, obs)
        if self.agent.failures >= self.limits.max_failures:
            raise BudgetExceeded(f"failure budget of {self.limits.max_failures} spent")
        return obs


class ExplorationStopped(Exception):
    """Exploration spent its share of the failure budget: the task goes on with the map so far."""


def exploration_failures(limits: EpisodeLimits) -> int:
    """Failed actions exploration may spend: half the episode's, the rest kept for the task.
    Bumping into unmapped furniture is exploration's own failure; spending the whole budget on it
    ended episodes that had mapped what their goal needed. At least one: with a budget of one,
    exploration must not stop before it has failed at all."""
    return max(1, limits.max_failures // 2)


class ExploringView:
    """The map view exploration writes to, with the episode's budgets and records applied."""

    def __init__(self, actor: Actor) -> None:
        self.actor = actor
        self.frame = actor.mapview.frame
        self.before = None

    def update(self, obs) -> None:
        a = self.actor
        a.mapview.update(obs)
        if obs.action:
            a.out.actions.append(ActionRecord(obs.action, "explore", obs.success, obs.reason))
            a.out.path.append((obs.pose.x, obs.pose.z))
        a.nav.record(self.before, obs.action, obs)  # the task's navigation learns from exploring too
        self.before = obs.pose
        if a.agent.steps >= a.limits.max_steps:
            raise BudgetExceeded(f"step budget of {a.limits.max_steps} spent exploring")
        if a.agent.failures >= a.limits.max_failures:
            raise BudgetExceeded(f"failure budget of {a.limits.max_failures} spent exploring")
        if a.agent.failures >= exploration_failures(a.limits):
            raise ExplorationStopped(f"{a.agent.failures} failed actions while exploring")
        if a.limits.cancelled():
            raise EpisodeCancelled()

    def layers(self):
        return self.actor.mapview.layers()
