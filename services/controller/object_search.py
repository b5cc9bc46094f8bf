"""Searching for what the plan needs and the map lacks (the goal's classes, two of the object
for Pick Two, the appliance of a state change, a knife for a slice) where the train split's
experts found such things, opening what opens; bounded."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Iterable

from ..common.alfred.hddl import BASINS, COOLERS, FAUCETS, HEATERS, KNIVES
from ..common.goal import FormalGoal
from .acting import Actor, StepFailed
from .approach import Approach
from .belief import Belief
from .policy.interaction import pitch_actions
from .policy.search import SearchPrior

FIXTURE_HOSTS = ("CounterTop", "SinkBasin", "DiningTable", "Desk")  # where appliances and taps stand
SEARCH_PITCHES = (0.0, 30.0, 60.0)  # looked through at each receptacle visited, level first
INSTANCES_PER_CLASS = 3  # of each receptacle class searched: a kitchen's cabinets are many
# an instance this near one searched of its class is that one again (the map's instance ids are
# renumbered as it grows, so what was searched is remembered by where it was)
SAME_RECEPTACLE_M = 0.3
MAX_SEARCH_VISITS = 10  # receptacles visited for one needed class, at most


class ObjectSearch:
    def __init__(
        self, actor: Actor, belief: Belief, approach: Approach, prior: SearchPrior, refresh: Callable[[], object]
    ) -> None:
        self.actor, self.belief, self.approach, self.prior = actor, belief, approach, prior
        self.refresh = refresh  # take a fresh inventory of the map into the belief

    def search_missing(self, goal: FormalGoal) -> None:
        objects = lambda: self.belief.objects.values()  # noqa: E731
        searched: list[tuple[str, float, float]] = []  # (class, x, z) of each receptacle visited
        for alternatives, count in needed_classes(goal):

            def have(alternatives=alternatives, count=count) -> bool:
                return sum(o.object_class in alternatives for o in objects()) >= count

            if not have():
                self._search_for(alternatives, have, searched)

    def _search_for(self, alternatives: frozenset[str], have: Callable[[], bool], searched: list) -> None:
        """Visit likely receptacles one at a time, re-ranked after each visit: a visit maps what
        stands around it (the upper cabinets above a counter, never in the exploring views, which
        look down), and a receptacle class mapped on the way is searched in its turn. Up to
        `search_receptacles` classes by the prior, INSTANCES_PER_CLASS each, nearest first; then, the
        experts' prior being silent on the rest, the closed receptacles mapped and not searched
        (a cup in a drawer)."""
        a, openable = self.actor, self.belief.openable
        limit = a.limits.search_receptacles
        visits: Counter[str] = Counter()
        for _ in range(MAX_SEARCH_VISITS):
            present = {o.object_class for o in self.belief.objects.values()}
            ranked = sorted((r for cls in alternatives for r in self.prior.where(cls, present)), key=lambda r: -r[1])
            # what lay in the open would have been mapped: closed receptacles first
            ranked = [r for r in ranked if r[0] in openable] + [r for r in ranked if r[0] not in openable]
            fixture = not ranked  # nobody picks up a microwave or a faucet: look along the counters, up and around
            if fixture:
                classes = [c for c in FIXTURE_HOSTS if c in present][:limit]
            else:
                classes = list(dict.fromkeys(c for c, _ in ranked))[:limit]
                classes += sorted(c for c in present & openable if c not in classes)
            rec = self._next_receptacle(classes, visits, searched)
            if rec is None:
                return
            searched.append((rec.object_class, rec.x, rec.z))
            visits[rec.object_class] += 1
            self._visit(rec, fixture, have)
            self.refresh()
            if have():
                return

    def _next_receptacle(self, classes: list[str], visits: Counter, searched: list):
        p = self.actor.agent.last.pose
        for cls in classes:
            if visits[cls] >= INSTANCES_PER_CLASS:
                continue
            done = [(x, z) for c, x, z in searched if c == cls]
            left = [
                o
                for o in self.belief.objects.values()
                if o.object_class == cls and all(math.hypot(o.x - x, o.z - z) > SAME_RECEPTACLE_M for x, z in done)
            ]
            if left:
                return min(left, key=lambda o: math.hypot(o.x - p.x, o.z - p.z))
        return None

    def _visit(self, rec, fixture: bool, have: Callable[[], bool]) -> None:
        a = self.actor
        try:
            self.approach.goto(rec.id)
            self.approach.face(rec)
            if rec.object_class in self.belief.openable and rec.id not in self.belief.opened:
                if self.approach.interact("OpenObject", rec.id):
                    self.belief.opened.add(rec.id)
            for pitch in SEARCH_PITCHES:
                for act in pitch_actions(a.agent.last.pose.horizon, pitch):
                    a.act(act)
            if fixture and not have():
                self.refresh()
                for act in pitch_actions(a.agent.last.pose.horizon, 0.0):
                    a.act(act)
                for _ in range(4):
                    if have():
                        break
                    a.act("RotateRight")
                    self.refresh()
        except StepFailed:
            return


def needs_met(goal: FormalGoal, classes: Iterable[str]) -> bool:
    """Whether objects of these classes (one entry per object) are all that a plan for the goal
    needs on the map."""
    have = Counter(classes)
    return all(sum(have[c] for c in alternatives) >= count for alternatives, count in needed_classes(goal))


def needed_classes(goal: FormalGoal) -> list[tuple[frozenset[str], int]]:
    """What a plan for the goal needs on the map: (any of these classes, how many)."""
    needs = [(frozenset({c}), 1) for c in (goal.parent, goal.mrecep, goal.toggle) if c]
    if goal.object:
        needs.insert(0, (frozenset({goal.object}), 2 if goal.task_type == "pick_two_obj_and_place" else 1))
    appliance = {
        "pick_heat_then_place_in_recep": [HEATERS],
        "pick_cool_then_place_in_recep": [COOLERS],
        "pick_clean_then_place_in_recep": [BASINS, FAUCETS],
    }.get(goal.task_type, [])
    needs += [(frozenset(a), 1) for a in appliance]
    if goal.sliced:
        needs.append((frozenset(KNIVES), 1))
    return needs
