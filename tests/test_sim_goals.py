"""ALFRED's goal conditions for all seven task types and the sliced variants: each rule
with a state that passes (the end of the expert's replay) and states that fail it."""

from __future__ import annotations

import pytest

from htnlift.common.goal import FormalGoal
from htnlift.sim.goals import goal_conditions, path_weighted

from .alfred import first_of, needs_alfred, world_of

pytestmark = needs_alfred


def _replayed(traj):
    w = world_of(traj)
    for a in traj.low_actions:
        assert w.step(a.action, a.object_id, a.receptacle_object_id).success, a
    return w, FormalGoal.from_trajectory(traj)


def _targets(w, goal):
    return [o for o in w.state.objects.values() if o.cls == goal.object_class]


def _other_receptacle(w, not_cls):
    return next(o for o in w.state.objects.values() if o.static and o.receptacle and o.cls != not_cls)


def test_pick_and_place():
    t = first_of("pick_and_place_simple")
    w0 = world_of(t)
    goal = FormalGoal.from_trajectory(t)
    assert not goal_conditions(goal, w0).success
    w, goal = _replayed(t)
    s = goal_conditions(goal, w)
    assert s.success and s.total == 1
    elsewhere = _other_receptacle(w, goal.parent)
    for o in _targets(w, goal):
        o.parent = elsewhere.id
    assert goal_conditions(goal, w).met == 0


def test_sliced_variant_counts_the_slice():
    # ALFRED has no sliced pick_and_place_simple; the sliced condition is shared by all types
    t = first_of("pick_heat_then_place_in_recep", lambda t: t.pddl_params.object_sliced)
    w, goal = _replayed(t)
    s = goal_conditions(goal, w)
    assert s.success and s.total == 4
    for pid in [o.id for o in _targets(w, goal)]:
        del w.state.objects[pid]
    assert goal_conditions(goal, w).met == 0


def test_pick_two():
    t = first_of("pick_two_obj_and_place", lambda t: not t.pddl_params.object_sliced)
    w, goal = _replayed(t)
    s = goal_conditions(goal, w)
    assert s.success and s.total == 2
    placed = [o for o in _targets(w, goal) if o.parent and w.state.objects[o.parent].cls == goal.parent]
    placed[0].parent = None
    assert goal_conditions(goal, w).met == 1


def test_pick_two_sliced_needs_two_pieces():
    t = first_of("pick_two_obj_and_place", lambda t: t.pddl_params.object_sliced)
    w, goal = _replayed(t)
    assert goal_conditions(goal, w).total == 4 and goal_conditions(goal, w).success


def test_look_at_in_light():
    t = first_of("look_at_obj_in_light")
    w, goal = _replayed(t)
    s = goal_conditions(goal, w)
    assert s.success and s.total == 2
    lamp = next(o for o in w.state.objects.values() if o.cls == goal.toggle and o.is_on)
    lamp.is_on = False
    assert goal_conditions(goal, w).met == 1
    lamp.is_on = True
    w.state.agent.rotation = (w.state.agent.rotation + 180) % 360  # the lamp out of view
    if not w.visible(lamp):
        assert goal_conditions(goal, w).met == 1
    w.state.agent.rotation = (w.state.agent.rotation + 180) % 360
    w.state.holding = None
    assert goal_conditions(goal, w).met == 1


@pytest.mark.parametrize(
    "task_type,changed",
    [
        ("pick_clean_then_place_in_recep", "cleaned"),
        ("pick_heat_then_place_in_recep", "heated"),
        ("pick_cool_then_place_in_recep", "cooled"),
    ],
)
def test_state_change_then_place(task_type, changed):
    t = first_of(task_type, lambda t: not t.pddl_params.object_sliced)
    w, goal = _replayed(t)
    s = goal_conditions(goal, w)
    assert s.success and s.total == 3
    done = getattr(w.state, changed)
    target = next(o for o in _targets(w, goal) if o.id in done)
    done.discard(target.id)
    assert goal_conditions(goal, w).met == 1  # placed, but not changed, so not both
    done.add(target.id)
    elsewhere = _other_receptacle(w, goal.parent).id
    for o in _targets(w, goal):
        o.parent = elsewhere
    assert goal_conditions(goal, w).met == 1  # changed, but not placed
    # changed one object, placed another: two conditions, not the third
    twin = next((o for o in w.state.objects.values() if o.cls == target.cls and o.id != target.id), None)
    if twin is not None:
        twin.parent = next(o.id for o in w.state.objects.values() if o.cls == goal.parent)
        assert goal_conditions(goal, w).met == 2


def test_state_change_sliced_variant():
    t = first_of("pick_cool_then_place_in_recep", lambda t: t.pddl_params.object_sliced)
    w, goal = _replayed(t)
    s = goal_conditions(goal, w)
    assert s.success and s.total == 4 and goal.object_class.endswith("Sliced")


def test_movable_receptacle():
    t = first_of("pick_and_place_with_movable_recep", lambda t: not t.pddl_params.object_sliced)
    w, goal = _replayed(t)
    s = goal_conditions(goal, w)
    assert s.success and s.total == 3
    mrecep = next(
        o
        for o in w.state.objects.values()
        if o.cls == goal.mrecep and o.parent and w.state.objects[o.parent].cls == goal.parent
    )
    obj = next(o for o in _targets(w, goal) if o.parent == mrecep.id)
    obj.parent = mrecep.parent  # out of the bowl, onto the table beside it
    assert goal_conditions(goal, w).met == 1
    obj.parent = mrecep.id
    mrecep.parent = _other_receptacle(w, goal.parent).id
    assert goal_conditions(goal, w).met == 1


def test_path_weighting():
    assert (
        path_weighted(1.0, 50, 100) == 0.5 and path_weighted(1.0, 50, 20) == 1.0 and path_weighted(0.5, 10, 20) == 0.25
    )
