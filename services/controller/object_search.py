"""Searching for what the plan needs and the map lacks (the goal's classes, two of the object
for Pick Two, the appliance of a state change, a knife for a slice) where the train split's
experts found such things, opening what opens; bounded."""

from __future__ import annotations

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


class ObjectSearch:
    def __init__(
        self, actor: Actor, belief: Belief, approach: Approach, prior: SearchPrior, refresh: Callable[[], object]
    ) -> None:
        self.actor, self.belief, self.approach, self.prior = actor, belief, approach, prior
        self.refresh = refresh  # take a fresh inventory of the map into the belief

    def search_missing(self, goal: FormalGoal) -> None:
        a, objects, openable = self.actor, lambda: self.belief.objects.values(), self.belief.openable
        searched: set[str] = set()
        for alternatives, count in needed_classes(goal):

            def have(alternatives=alternatives, count=count) -> bool:
                return sum(o.object_class in alternatives for o in objects()) >= count

            if have():
                continue
            present = {o.object_class for o in objects()}
            ranked = sorted((r for cls in alternatives for r in self.prior.where(cls, present)), key=lambda r: -r[1])
            # what lay in the open would have been mapped: closed receptacles first
            ranked = [r for r in ranked if r[0] in openable] + [r for r in ranked if r[0] not in openable]
            fixture = not ranked  # nobody picks up a microwave or a faucet: look along the counters, up and around
            if fixture:
                ranked = [(c, 1.0) for c in FIXTURE_HOSTS if c in present]
            for rec_cls in list(dict.fromkeys(c for c, _p in ranked))[: a.limits.search_receptacles]:
                for rec in [o for o in objects() if o.object_class == rec_cls and o.id not in searched][:2]:
                    searched.add(rec.id)
                    try:
                        self.approach.goto(rec.id)
                        self.approach.face(rec)
                        if rec.object_class in openable and rec.id not in self.belief.opened:
                            if self.approach.interact("OpenObject", rec.id):
                                self.belief.opened.add(rec.id)
                        for pitch in (0.0, 30.0, 60.0):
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
                        continue
                    self.refresh()
                    if have():
                        break
                if have():
                    break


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
