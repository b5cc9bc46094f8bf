"""ALFRED's goal conditions. Each returns (conditions met, conditions in all); task success
is all met, goal-condition success their fraction."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from ..common.goal import FormalGoal

if TYPE_CHECKING:
    from .world import World


@dataclass(frozen=True)
class GoalScore:
    met: int
    total: int

    @property
    def success(self) -> bool:
        return self.met == self.total

    @property
    def fraction(self) -> float:
        return self.met / self.total if self.total else 0.0


def _parent_cls(world: World, oid: str) -> str:
    o = world.state.objects.get(oid)
    p = world.state.objects.get(o.parent) if o and o.parent else None
    return p.cls if p else ""


def goal_conditions(goal: FormalGoal, world: World) -> GoalScore:
    objs = world.state.objects.values()
    cls = goal.object_class
    targets = [o for o in objs if o.cls == cls]
    met, total = 0, 0
    if goal.sliced:
        n = 2 if goal.task_type == "pick_two_obj_and_place" else 1
        total += n
        met += min(sum(1 for o in objs if o.cls == cls), n)
    in_parent = {o.id for o in targets if _parent_cls(world, o.id) == goal.parent}
    t = goal.task_type
    if t == "pick_and_place_simple":
        total += 1
        met += bool(in_parent)
    elif t == "pick_two_obj_and_place":
        total += 2
        per_receptacle: dict[str, int] = {}
        for oid in in_parent:
            p = world.state.objects[oid].parent
            per_receptacle[p] = per_receptacle.get(p, 0) + 1
        met += min(max(per_receptacle.values(), default=0), 2)
    elif t == "look_at_obj_in_light":
        total += 2
        met += any(o.cls == goal.toggle and o.is_on and world.visible(o) for o in objs)
        held = world.state.objects.get(world.state.holding) if world.state.holding else None
        met += bool(held is not None and held.cls == cls)
    elif t in ("pick_clean_then_place_in_recep", "pick_heat_then_place_in_recep", "pick_cool_then_place_in_recep"):
        changed = {
            "pick_clean_then_place_in_recep": world.state.cleaned,
            "pick_heat_then_place_in_recep": world.state.heated,
            "pick_cool_then_place_in_recep": world.state.cooled,
        }[t]
        done = {o.id for o in targets if o.id in changed}
        total += 3
        met += bool(in_parent) + bool(done) + bool(in_parent & done)
    elif t == "pick_and_place_with_movable_recep":
        total += 3
        in_mrecep = [o for o in targets if _parent_cls(world, o.id) == goal.mrecep]
        mrecep_in_parent = {o.id for o in objs if o.cls == goal.mrecep and _parent_cls(world, o.id) == goal.parent}
        met += bool(in_mrecep) + bool(mrecep_in_parent) + any(o.parent in mrecep_in_parent for o in in_mrecep)
    else:
        raise ValueError(f"unknown task type {t!r}")
    return GoalScore(met, total)


def path_weighted(score: float, expert_steps: int, agent_steps: int) -> float:
    """ALFRED's path-length weighting: score * L_expert / max(L_expert, L_agent)."""
    return score * expert_steps / max(expert_steps, agent_steps, 1)
