"""Executing a plan, with recovery: each step's navigation goes where the next interaction can
be done; a failed step gets a sidestep and a retry from the failed step."""

from __future__ import annotations

from .acting import Actor, StepFailed
from .approach import Approach
from .belief import Belief


class Execution:
    def __init__(self, actor: Actor, belief: Belief, approach: Approach) -> None:
        self.actor, self.belief, self.approach = actor, belief, approach

    def run_with_recovery(self, plan, resumes: int = 2) -> bool:
        """Run the plan; when a step fails, sidestep and resume from the navigation before it
        (twice at most for one step). False when a step keeps failing."""
        start, failed_at, tries = 0, -1, 0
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
                    return False
                self.sidestep()
                start = k
                action, args = plan[k]
                if action != "GotoLocation" and args:  # walk up to what the failed step acts on again
                    try:
                        self.approach.goto(args[1] if action == "PutObject" else args[0])
                    except StepFailed:
                        pass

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
                # go where the next interaction can be done: a place named by the plan (a long
                # counter, the floor) can be metres from the thing on it
                nxt = plan[k + 1] if k + 1 < len(plan) else None
                try:
                    if nxt is not None and nxt[0] != "GotoLocation" and nxt[1]:
                        self.approach.goto(nxt[1][1] if nxt[0] == "PutObject" else nxt[1][0])
                    elif args and args[0]:
                        self.approach.goto(args[0])
                except StepFailed as exc:
                    raise StepFailed(str(exc), k) from None
                continue
            acted_on = args[1] if action == "PutObject" else args[0]
            if not self.approach.interact(action, acted_on):
                actions = self.actor.out.actions
                last = actions[-1] if actions else None
                why = last.reason if last is not None and not last.success else "not in view"
                raise StepFailed(f"{action} {acted_on} failed: {why}", k)
            self.belief.acted(action, args)
