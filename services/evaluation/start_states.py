"""Start states the demonstrations did not record, made from a trajectory's own scene: what
`plan-eval --start-states` measures the learned domains' coverage by. An unseen scene starts
where no expert's did: the object inside a closed cabinet, the fridge already open, the lamp
already on, the object already in hand, one of two already where it belongs. Each is made by
the simulator's own actions (a teleport to a view, then a pick-up, open, put, close or
toggle), so the state is one the world can be in, and the scoring is ALFRED's as ever."""

from __future__ import annotations

from collections.abc import Callable

from ..common.alfred.hddl import COOLERS, HEATERS
from ..common.goal import FormalGoal
from ..sim.oracle import Oracle

RECORDED = "recorded"  # the trajectory's own start


def _act(oracle: Oracle, action: str, target: str, receptacle: str = "") -> bool:
    """One action of the world's, from a place where what it acts on is in view."""
    if not oracle.teleport_to_view(receptacle or target):
        return False
    return oracle.world.step(action, object_id=target, receptacle_id=receptacle).success


def _of_class(oracle: Oracle, cls: str) -> list:
    return sorted((o for o in oracle.world.state.objects.values() if o.cls == cls), key=lambda o: o.id)


def _take(oracle: Oracle, oid: str) -> bool:
    """Pick oid up; from inside a closed receptacle, open it first and close it again after
    (the rest of the scene stays as recorded)."""
    w = oracle.world
    o = w.state.objects[oid]
    box = w.state.objects.get(o.parent) if o.parent else None
    closed = box is not None and box.openable and not box.is_open and w.hidden(o)
    if closed and not _act(oracle, "OpenObject", box.id):
        return False
    if not _act(oracle, "PickupObject", oid):
        return False
    return not closed or _act(oracle, "CloseObject", box.id)


def _place(oracle: Oracle, rid: str, close: bool = False) -> bool:
    """Put what is in hand in rid (opened first when closed, closed again when asked)."""
    r = oracle.world.state.objects[rid]
    if r.openable and not r.is_open and not _act(oracle, "OpenObject", rid):
        return False
    if not _act(oracle, "PutObject", oracle.world.state.holding or "", rid):
        return False
    return not (close and r.openable) or _act(oracle, "CloseObject", rid)


def _move_into(oracle: Oracle, oid: str, hosts: list, close: bool = False) -> bool:
    """oid picked up and put in the first of hosts that takes it."""
    if not _take(oracle, oid):
        return False
    return any(_place(oracle, r.id, close) for r in hosts)


def _task_appliances(goal: FormalGoal) -> frozenset[str]:
    """The appliance classes a heat or a cool works with; none for other tasks."""
    return {"pick_heat_then_place_in_recep": HEATERS, "pick_cool_then_place_in_recep": COOLERS}.get(
        goal.task_type, frozenset()
    )


def _shut_in_nearest(oracle: Oracle, goal: FormalGoal, host_ok: Callable) -> bool:
    """The goal's first visible object put in the nearest openable receptacle host_ok allows
    that takes it, and shut there; False when none is visible (the recorded start has it inside)."""
    w = oracle.world
    objs = [o for o in _of_class(oracle, goal.object) if not w.hidden(o)]
    if not objs:
        return False
    o = objs[0]
    hosts = [
        r for r in w.state.objects.values() if r.openable and r.receptacle and host_ok(r) and w.kb.accepts(r.cls, o.cls)
    ]
    hosts.sort(key=lambda r: (float(((r.pos - o.pos) ** 2).sum()), r.id))
    return _move_into(oracle, o.id, hosts, close=True)


def inside_closed(oracle: Oracle, goal: FormalGoal) -> bool:
    """The goal's object (one of them for Pick Two) inside a closed receptacle that takes it,
    the nearest such: a cabinet or drawer, not an appliance (closing a fridge on it would cool
    it) and not one of the goal's own receptacles (that is `one_placed`)."""
    taken = {goal.parent, goal.mrecep} | HEATERS | COOLERS
    return _shut_in_nearest(oracle, goal, lambda r: r.cls not in taken)


def inside_appliance(oracle: Oracle, goal: FormalGoal) -> bool:
    """The goal's object inside the nearest fridge or microwave that takes it, shut: the start
    of a slice or a heat whose object lies in the fridge. Apart from `inside_closed` because
    shutting the fridge on it cools it (ALFRED's rule), which a cabinet does not. Not made
    when the appliance is one of the goal's (a cool's fridge, a heat's microwave: the task's
    own step), nor for Pick Two (its two go in one receptacle)."""
    if goal.task_type == "pick_two_obj_and_place":
        return False
    own = _task_appliances(goal)
    hosts = (HEATERS | COOLERS) - own - {goal.parent, goal.mrecep}
    return _shut_in_nearest(oracle, goal, lambda r: r.cls in hosts)


def appliance_open(oracle: Oracle, goal: FormalGoal) -> bool:
    """The appliance of a heat or cool (microwave, fridge), or the goal's receptacle when it
    opens, already open: every instance of its class."""
    classes = _task_appliances(goal)
    parent = [r for r in _of_class(oracle, goal.parent) if r.openable]
    todo = [o for c in sorted(classes) for o in _of_class(oracle, c)] + parent
    opened = 0
    for o in todo:
        if not o.is_open and _act(oracle, "OpenObject", o.id):
            opened += 1
    return opened > 0


def light_on(oracle: Oracle, goal: FormalGoal) -> bool:
    """The lamp of a look-at already on (every instance of its class). A microwave or a tap
    left running is not made: this simulator heats and cleans when one is switched on, which
    is not what AI2-THOR does with one left on, so such a start would measure the simulator."""
    if goal.task_type != "look_at_obj_in_light" or not goal.toggle:
        return False
    lamps = [o for o in _of_class(oracle, goal.toggle) if not o.is_on]
    return sum(_act(oracle, "ToggleObjectOn", o.id) for o in lamps) > 0


def in_hand(oracle: Oracle, goal: FormalGoal) -> bool:
    """The goal's object (the whole, for a slice) already in hand."""
    return any(_take(oracle, o.id) for o in _of_class(oracle, goal.object)[:3])


def one_placed(oracle: Oracle, goal: FormalGoal) -> bool:
    """Part of the task already done: for Pick Two, one of the two in the receptacle; for a
    movable receptacle, the object already in the container; for a plain pick and place, the
    object already there (the goal holds at the start, and a plan must not undo it)."""
    where = {
        "pick_two_obj_and_place": goal.parent,
        "pick_and_place_simple": goal.parent,
        "pick_and_place_with_movable_recep": goal.mrecep,
    }.get(goal.task_type)
    if not where or goal.sliced:
        return False
    objs = _of_class(oracle, goal.object)
    return bool(objs) and _move_into(oracle, objs[0].id, _of_class(oracle, where))


# name -> how to make it; each returns False when the scene cannot have it (nothing to change)
START_STATES: dict[str, Callable[[Oracle, FormalGoal], bool]] = {
    "inside_closed": inside_closed,
    "inside_appliance": inside_appliance,
    "appliance_open": appliance_open,
    "light_on": light_on,
    "in_hand": in_hand,
    "one_placed": one_placed,
}
