"""Each primitive action's preconditions and effects, on worlds built from real scenes."""

from __future__ import annotations

import numpy as np
import pytest

from htnlift.sim.knowledge import GRID_M, grid_cell

from .alfred import by_class, face, first_of, needs_alfred, world_of

pytestmark = needs_alfred


def _kitchen():
    return world_of(first_of("pick_heat_then_place_in_recep"))


def test_move_ahead_on_the_grid_and_blocked_off_it():
    w = _kitchen()
    a = w.state.agent
    for rot in (0, 90, 180, 270):
        a.rotation = rot
        dx, dz = {0: (0, 1), 90: (1, 0), 180: (0, -1), 270: (-1, 0)}[rot]
        target = grid_cell(a.x + dx * GRID_M, a.z + dz * GRID_M)
        before = (a.x, a.z)
        r = w.step("MoveAhead")
        if target in w.know.reachable:
            assert r.success and grid_cell(a.x, a.z) == target
            w.state.agent.x, w.state.agent.z = before
        else:
            assert not r.success and r.reason == "blocked" and (a.x, a.z) == before
    # walk into a wall: eventually blocked, never off the grid
    for _ in range(60):
        r = w.step("MoveAhead")
        assert grid_cell(a.x, a.z) in w.know.reachable
        if not r.success:
            assert r.reason == "blocked"
            break
    else:
        pytest.fail("never blocked")


def test_rotate_and_look_limits():
    w = _kitchen()
    a = w.state.agent
    r0 = a.rotation
    assert w.step("RotateRight").success and a.rotation == (r0 + 90) % 360
    assert w.step("RotateLeft").success and w.step("RotateLeft").success and a.rotation == (r0 - 90) % 360
    a.horizon = 45
    assert w.step("LookDown").success and a.horizon == 60
    r = w.step("LookDown")
    assert not r.success and r.reason == "horizon-limit" and a.horizon == 60
    a.horizon = -15
    assert w.step("LookUp").success and a.horizon == -30 and w.step("LookUp").reason == "horizon-limit"
    assert w.state.failures == 2


def test_pickup_rules():
    w = _kitchen()
    apple = next(o for o in w.state.objects.values() if o.pickupable and not w.hidden(o))
    w.state.agent.x += 20  # far away, off the map: out of range
    assert w.step("PickupObject", apple.id).reason == "out-of-range"
    assert face(w, apple)
    counter = next(o for o in w.state.objects.values() if o.static and o.cls == "CounterTop")
    assert w.step("PickupObject", counter.id).reason == "not-pickupable"
    assert w.step("PickupObject", "Nothing|+00.00|+00.00|+00.00").reason == "unknown-object"
    r = w.step("PickupObject", apple.id)
    assert r.success and w.state.holding == apple.id and apple.parent is None
    other = next(o for o in w.state.objects.values() if o.pickupable and o.id != apple.id and not w.hidden(o))
    assert w.step("PickupObject", other.id).reason == "hand-full"


def test_closed_receptacles_hide_and_put_rules():
    w = _kitchen()
    fridge = by_class(w, "Fridge")[0]
    inside = [o for o in w.state.objects.values() if o.parent == fridge.id]
    egg_like = next(
        o for o in w.state.objects.values() if o.pickupable and not w.hidden(o) and w.kb.accepts("Fridge", o.cls)
    )
    assert face(w, egg_like) and w.step("PickupObject", egg_like.id).success
    assert face(w, fridge)
    assert w.step("PutObject", receptacle_id=fridge.id).reason == "receptacle-closed"
    for o in inside:
        assert w.hidden(o) and w.step("PickupObject", o.id).reason in ("inside-closed-receptacle", "hand-full")
    assert w.step("OpenObject", fridge.id).success and fridge.is_open
    assert w.step("OpenObject", fridge.id).reason == "already-open"
    assert all(not w.hidden(o) for o in inside)
    r = w.step("PutObject", receptacle_id=fridge.id)
    assert r.success and egg_like.parent == fridge.id and w.state.holding is None
    lo, hi = np.array(fridge.box.lo), np.array(fridge.box.hi)
    assert np.all(egg_like.pos >= lo - 1e-6) and np.all(egg_like.pos <= hi + 1e-6)  # it lies inside
    assert w.step("PutObject", receptacle_id=fridge.id).reason == "hand-empty"
    assert egg_like.id not in w.state.cooled
    assert w.step("CloseObject", fridge.id).success and egg_like.id in w.state.cooled  # closing cools
    assert w.step("CloseObject", fridge.id).reason == "already-closed"
    assert w.hidden(egg_like)


def test_put_needs_a_compatible_receptacle():
    w = _kitchen()
    pan_or_pot = next(o for o in w.state.objects.values() if o.cls in ("Pan", "Pot") and not w.hidden(o))
    assert face(w, pan_or_pot) and w.step("PickupObject", pan_or_pot.id).success
    micro = by_class(w, "Microwave")[0]
    assert face(w, micro) and w.step("OpenObject", micro.id).success
    assert not w.kb.accepts("Microwave", pan_or_pot.cls)
    assert w.step("PutObject", receptacle_id=micro.id).reason == "receptacle-does-not-accept-object"
    assert w.state.holding == pan_or_pot.id
    faucet = by_class(w, "Faucet")
    if faucet:
        assert w.step("PutObject", receptacle_id=faucet[0].id).reason in (
            "not-a-receptacle",
            "out-of-range",
            "not-in-view",
        )


def test_microwave_heats_and_faucet_cleans():
    w = _kitchen()
    micro = by_class(w, "Microwave")[0]
    food = next(
        o
        for o in w.state.objects.values()
        if w.ontology.can("Heatable", o.cls) and not w.hidden(o) and w.kb.accepts("Microwave", o.cls)
    )
    assert face(w, food) and w.step("PickupObject", food.id).success
    assert face(w, micro) and w.step("OpenObject", micro.id).success
    assert w.step("PutObject", receptacle_id=micro.id).success
    assert w.step("ToggleObjectOn", micro.id).success and food.id in w.state.heated and micro.is_on
    assert w.step("ToggleObjectOn", micro.id).reason == "already-on"
    assert w.step("ToggleObjectOff", micro.id).success and w.step("ToggleObjectOff", micro.id).reason == "already-off"
    assert w.step("PickupObject", food.id).success
    basin = by_class(w, "SinkBasin")[0]
    assert face(w, basin) and w.step("PutObject", receptacle_id=basin.id).success and food.parent == basin.id
    faucet = min(by_class(w, "Faucet"), key=lambda f: float(np.linalg.norm(f.pivot - basin.pivot)))
    assert food.id not in w.state.cleaned
    assert face(w, faucet) and w.step("ToggleObjectOn", faucet.id).success and food.id in w.state.cleaned
    counter = next(o for o in w.state.objects.values() if o.static and o.cls == "CounterTop")
    assert w.step("ToggleObjectOn", counter.id).reason == "not-toggleable"


def test_slicing_needs_a_knife_and_makes_pieces():
    t = first_of("pick_cool_then_place_in_recep", lambda t: t.pddl_params.object_sliced)
    w = world_of(t)
    whole = next(o for o in w.state.objects.values() if o.cls == t.pddl_params.object_target)
    assert face(w, whole)
    assert w.step("SliceObject", whole.id).reason == "no-knife-in-hand"
    knife = next(o for o in w.state.objects.values() if o.cls in ("Knife", "ButterKnife") and not w.hidden(o))
    assert face(w, knife) and w.step("PickupObject", knife.id).success
    assert face(w, whole)
    parent = whole.parent
    assert w.step("SliceObject", whole.id).success
    assert whole.id not in w.state.objects and whole.id in w.state.sliced
    pieces = [o for o in w.state.objects.values() if o.id.startswith(whole.id + "|")]
    assert len(pieces) >= 1 and all(p.cls == f"{whole.cls}Sliced" and p.parent == parent for p in pieces)
    assert w.resolve(pieces[0].id) == pieces[0].id
    counter = next(o for o in w.state.objects.values() if o.static and o.cls == "CounterTop")
    assert w.step("SliceObject", counter.id).reason == "not-sliceable"
