"""Executing a plan, with recovery: each step's navigation goes where the next interaction can
be done; a failed step gets a sidestep and a retry from the failed step; a target that keeps
failing is given up for another mapped instance of its class."""

from __future__ import annotations

import math

from .acting import Actor, StepFailed
from .approach import Approach
from .belief import Belief

# targets given up for another instance of their class, per run of a plan: a noisy map's
# phantom (another thing's pixels taken for a lamp) is where nothing of the class is found, and
# the class has a real instance elsewhere on the map
RETARGETS = 2


def acted_on(action: str, args) -> str:
    """The plan argument an interaction acts on (a put's is its receptacle)."""
    return args[1] if action == "PutObject" else args[0]


def goto_target(plan, k: int) -> str:
    """Where the GotoLocation at k goes: to the next interaction's target (a place named by the
    plan, a long counter or the floor, can be metres from the thing on it), else the place
    itself; "" when it names none."""
    nxt = plan[k + 1] if k + 1 < len(plan) else None
    if nxt is not None and nxt[0] != "GotoLocation" and nxt[1]:
        return acted_on(*nxt)
    args = plan[k][1]
    return args[0] if args and args[0] else ""


class Execution:
    def __init__(self, actor: Actor, belief: Belief, approach: Approach) -> None:
        self.actor, self.belief, self.approach = actor, belief, approach

    def run_with_recovery(self, plan, resumes: int = 2) -> bool:
        """Run the plan; when a step fails, sidestep and resume from the navigation before it
        (twice at most for one step), then give its target up for another instance of the class
        (RETARGETS times at most). False when a step keeps failing."""
        start, failed_at, tries, retargets = 0, -1, 0, 0
        while True:
            try:
                self.run(plan, start)
                return True
            except StepFailed as exc:
                self.actor.out.reason = str(exc)
                k = exc.args[1] if len(exc.args) > 1 else start
                tries = tries + 1 if k == failed_at else 1
                failed_at = k
                if tries > resumes:
                    if retargets >= RETARGETS or (plan := self.retarget(plan, k)) is None:
                        return False
                    retargets, tries, failed_at = retargets + 1, 0, -1
                    start = k - 1 if k > 0 and plan[k - 1][0] == "GotoLocation" else k
                    continue
                self.sidestep()
                start = k
                action, args = plan[k]
                if action != "GotoLocation" and args:  # walk up to what the failed step acts on again
                    try:
                        self.approach.goto(acted_on(action, args))
                    except StepFailed:
                        pass

    def retarget(self, plan, k: int):
        """The plan with the target of failed step k swapped for the nearest other mapped instance
        of its class, from the navigation to step k on; None when there is none or the target
        cannot change (a step before k acted on it: the fridge opened is the one to put into).
        The instance given up is left out of later plans too."""
        action, args = plan[k]
        failed = goto_target(plan, k) if action == "GotoLocation" else (acted_on(action, args) if args else "")
        if not failed:
            return None
        target = failed.partition("|")[0]
        if any(a != "GotoLocation" and target in (x.partition("|")[0] for x in xs) for a, xs in plan[:k]):
            return None
        in_plan = {x.partition("|")[0] for _a, xs in plan for x in xs}
        p = self.actor.agent.last.pose
        others = [o for o in self.belief.alternatives(target) if o.id not in in_plan]
        if not others:  # the only one: a later plan tries it again
            return None
        self.belief.give_up(target)
        best = min(others, key=lambda o: (math.hypot(o.x - p.x, o.z - p.z), o.id))
        new = best.id
        self.actor.out.retargeted.append((target, new))
        self.actor.out.plan_objects.setdefault(new, (round(best.x, 2), round(best.z, 2)))

        def swap(x: str) -> str:
            base, bar, piece = x.partition("|")
            return new + bar + piece if base == target else x

        first = k - 1 if k > 0 and plan[k - 1][0] == "GotoLocation" else k  # where the run resumes
        return plan[:first] + [(a, tuple(swap(x) for x in xs)) for a, xs in plan[first:]]

    def sidestep(self) -> None:
        """Step to a side the map shows free and turn back, to see and reach the target from
        elsewhere; no step at all when neither side is free (a bump is a failure)."""
        a = self.actor
        obstacle, explored = a.mapview.layers()
        p = a.agent.last.pose
        trav = a.nav.traversible(obstacle, (p.x, p.z), explored)
        for turn, back in (("RotateLeft", "RotateRight"), ("RotateRight", "RotateLeft")):
            heading = (p.rotation + (-90 if turn == "RotateLeft" else 90)) % 360
            if a.nav.segment_free(trav, p.x, p.z, heading):
                a.act(turn)
                a.act("MoveAhead")
                a.act(back)
                return

    def run(self, plan, start: int = 0) -> None:
        for k, (action, args) in enumerate(plan):
            if k < start:
                continue
            if action == "GotoLocation":
                try:
                    target = goto_target(plan, k)
                    if target and target != self.belief.holding:  # going to what is in hand goes nowhere
                        self.approach.goto(target)
                except StepFailed as exc:
                    raise StepFailed(str(exc), k) from None
                continue
            target = acted_on(action, args)
            if not self.approach.interact(action, target):
                actions = self.actor.out.actions
                last = actions[-1] if actions else None
                why = last.reason if last is not None and not last.success else "not in view"
                raise StepFailed(f"{action} {target} failed: {why}", k)
            self.belief.acted(action, args)
