"""Start states no demonstration recorded, made from real scenes by the simulator's own actions,
and `plan-eval --start-states` planning from them with real learned domains: on the floor-plan
holdout, success by start state."""

from __future__ import annotations

import json

import pytest

from htnlift.common.alfred.training import TrainingSplit, floor_plans_to_hold_out
from htnlift.common.config import load_config
from htnlift.common.goal import FormalGoal
from htnlift.evaluation.plans import evaluate_trajectory
from htnlift.evaluation.start_states import START_STATES
from htnlift.planner.engine import make_engine
from htnlift.sim.oracle import Oracle

from .alfred import ALFRED_ROOT, first_of, knowledge, needs_alfred, world_of
from .helpers import run_cli
from .warm import HOLDOUT

pytestmark = [needs_alfred, pytest.mark.timeout(1200)]


def made(task_type: str, state: str, pred=lambda t: True):
    """(trajectory, world, goal) with the start state made, or None when its scene cannot have it."""
    traj = first_of(task_type, pred)
    world = world_of(traj)
    goal = FormalGoal.from_trajectory(traj)
    return (traj, world, goal) if START_STATES[state](Oracle(world, goal), goal) else None


def objects_of(world, cls):
    return [o for o in world.state.objects.values() if o.cls == cls]


def test_each_start_state_is_the_state_it_names():
    traj, w, goal = made("pick_and_place_simple", "inside_closed")
    hidden = [o for o in objects_of(w, goal.object) if w.hidden(o)]
    assert hidden and all(not w.state.objects[o.parent].is_open for o in hidden)
    assert w.state.holding is None
    traj, w, goal = made("pick_heat_then_place_in_recep", "appliance_open")
    assert all(o.is_open for o in objects_of(w, "Microwave"))
    assert not w.state.heated  # opening heats nothing
    traj, w, goal = made("look_at_obj_in_light", "light_on")
    assert all(o.is_on for o in objects_of(w, goal.toggle))
    traj, w, goal = made("pick_cool_then_place_in_recep", "in_hand")
    assert w.state.objects[w.state.holding].cls == goal.object
    traj, w, goal = made("pick_two_obj_and_place", "one_placed")
    placed = [o for o in objects_of(w, goal.object) if o.parent and w.state.objects[o.parent].cls == goal.parent]
    assert len(placed) == 1 and w.state.holding is None
    assert made("pick_heat_then_place_in_recep", "light_on") is None  # nothing to switch on


def test_the_learned_domains_plan_from_start_states_and_the_plans_are_scored(tmp_path):
    """From a start no expert had (the object already in hand, the fridge already open, the
    object shut in a cabinet), the learned domains are asked for a plan, which is executed and
    scored like any other, and succeeds; a start the scene cannot have gives no result, not a
    failure."""
    from .helpers import learned_domains

    cfg = load_config(None)
    cfg.planner.domains = str(learned_domains())
    engine = make_engine(cfg, strict=True)
    try:
        traj = first_of("pick_cool_then_place_in_recep")
        recorded = evaluate_trajectory(traj, knowledge(), engine, "", 20.0)
        assert recorded is not None and recorded.success and recorded.start_state == "recorded"
        traj = first_of("pick_and_place_simple")
        for state in ("in_hand", "appliance_open", "inside_closed", "one_placed"):
            r = evaluate_trajectory(traj, knowledge(), engine, "", 20.0, state)
            if r is None:
                continue
            assert r.start_state == state and r.outcome in ("PLAN", "UNSOLVABLE", "TIMEOUT")
            assert r.outcome == "PLAN" or not r.success
        shut = evaluate_trajectory(traj, knowledge(), engine, "", 20.0, "inside_closed")
        assert shut is not None and shut.success, (shut.outcome, shut.reason, shut.failure)  # open, take, close
        assert evaluate_trajectory(traj, knowledge(), engine, "", 20.0, "light_on") is None

        # learned for starts the demonstrations never had: a step's work already done is skipped,
        # and an object to be sliced where it lies is put down first when it starts in hand
        def sliced(t) -> bool:
            return FormalGoal.from_trajectory(t).sliced

        for task_type, state, pred in (
            ("pick_cool_then_place_in_recep", "in_hand", lambda t: True),
            ("pick_heat_then_place_in_recep", "in_hand", sliced),
            ("pick_heat_then_place_in_recep", "appliance_open", lambda t: True),
            ("look_at_obj_in_light", "light_on", lambda t: True),
        ):
            r = evaluate_trajectory(first_of(task_type, pred), knowledge(), engine, "", 20.0, state)
            assert r is not None and r.success, (task_type, state, r and (r.outcome, r.reason, r.failure))
    finally:
        engine.close()


def test_a_knife_goes_where_the_demonstrations_put_it(tmp_path):
    """The learned recipe for a sliced clean puts the knife in the goal's receptacle, as the
    demonstrations did with a fridge (which the ontology's lists do not say takes a knife): the
    learned version carries the puts its demonstrations made beyond the lists, and with them a
    slice bound for the fridge plans and succeeds."""
    from .helpers import learned_domains

    cfg = load_config(None)
    cfg.planner.domains = str(learned_domains())
    engine = make_engine(cfg, strict=True)
    try:
        accepts = engine.registry.accepts
        assert ("ButterKnife", "Fridge") in accepts
        assert not any(engine.ontology.accepts(r, o) for o, r in accepts)  # only what the lists leave out

        def sliced_to_fridge(t) -> bool:
            g = FormalGoal.from_trajectory(t)
            return g.sliced and g.parent == "Fridge"

        traj = first_of("pick_clean_then_place_in_recep", sliced_to_fridge)
        r = evaluate_trajectory(traj, knowledge(), engine, "", 20.0)
        assert r is not None and r.success, r and (r.outcome, r.reason, r.failure)
    finally:
        engine.close()


def test_plan_eval_on_the_holdout_reports_success_by_start_state(tmp_path):
    out = tmp_path / "plans.json"
    n, seed = HOLDOUT  # the tests' holdout: its domains are learned once per cache (tests/warm.py)
    args = ["plan-eval", "--holdout-floorplans", str(n), "--seed", str(seed), "--limit", "6", "--start-states"]
    p = run_cli(args + ["--json", str(out)], 1100)
    assert p.returncode == 0, p.stderr[-3000:]
    report = json.loads(out.read_text())
    held = floor_plans_to_hold_out(TrainingSplit.of(ALFRED_ROOT).directory, n, seed)
    assert report["holdout"] == {"floor_plans": sorted(held), "seed": seed}
    states = report["start_states"]
    assert states["recorded"]["episodes"] == report["episodes"] == 6
    assert set(states) <= {"recorded", *START_STATES} and len(states) >= 3
    assert all(1 <= s["episodes"] <= 6 and 0 <= s["success_rate"] <= 1 for s in states.values())
    assert all(f["start_state"] for f in report["failures"])


def test_plan_eval_refuses_a_holdout_with_data_or_domains():
    p = run_cli(["plan-eval", "--holdout-floorplans", "2", "--domains", "x"], 120)
    assert p.returncode == 2 and "takes no --data, --domains or --through-stack" in p.stderr, p.stderr[-1000:]
    p = run_cli(["plan-eval", "--data", "x"], 120)
    assert p.returncode == 2 and "--holdout-floorplans N" in p.stderr, p.stderr[-1000:]


def _slices_inside(t) -> bool:
    """A demonstration whose slice step opens a receptacle first: the whole lies inside it."""
    step = next((h.high_idx for h in t.high_pddl if h.action == "SliceObject"), None)
    return step is not None and any(a.action == "OpenObject" for a in t.low_actions if a.high_idx == step)


def test_a_whole_inside_the_fridge_or_microwave_is_sliced_where_it_lies(tmp_path):
    """The demonstrations open the fridge or microwave to slice what lies inside (the plan's
    SliceObject step does not say where the whole is; the opening does), and the learned domains
    do the same: a recorded start with the whole shut in an appliance, and one made so
    (`inside_appliance`), plan and succeed."""
    from htnlift.learner.construct import simple_methods

    from .helpers import learned_domains

    traj = first_of("pick_heat_then_place_in_recep", _slices_inside)
    step = next(m for m in simple_methods(traj, frozenset()) if m.m_name == "SliceObject")
    opened = next(s.ids[0] for s in step.subtasks if s.primitive == "open")
    (slice_,) = [s for s in step.subtasks if s.primitive == "slice"]
    assert slice_.ids[1] == opened and opened.split("|")[0] in ("Fridge", "Microwave")

    cfg = load_config(None)
    cfg.planner.domains = str(learned_domains())
    engine = make_engine(cfg, strict=True)
    try:
        r = evaluate_trajectory(traj, knowledge(), engine, "", 20.0)
        assert r is not None and r.success, r and (r.outcome, r.reason, r.failure)
        sliced_clean = first_of("pick_clean_then_place_in_recep", lambda t: FormalGoal.from_trajectory(t).sliced)
        made = evaluate_trajectory(sliced_clean, knowledge(), engine, "", 20.0, "inside_appliance")
        assert made is not None and made.success, made and (made.outcome, made.reason, made.failure)
    finally:
        engine.close()


def test_inside_appliance_shuts_the_object_in_a_fridge_or_microwave():
    traj, w, goal = made("pick_clean_then_place_in_recep", "inside_appliance")
    o = next(o for o in objects_of(w, goal.object) if w.hidden(o))
    host = w.state.objects[o.parent]
    assert host.cls in ("Fridge", "Microwave") and not host.is_open and w.state.holding is None
    assert made("pick_two_obj_and_place", "inside_appliance") is None
