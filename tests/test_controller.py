"""The low-level policy and the episode runner: fast marching to a goal, the search prior,
exploration filling the map, perception-noise overrides, recovery and re-planning, and whole
episodes on real valid_seen trajectories with the real learned domains and parser."""

from __future__ import annotations

import math

import numpy as np
import pytest

from htnlift.common.alfred import load_ontology
from htnlift.common.config import load_config
from htnlift.common.goal import FormalGoal
from htnlift.common.grid import GridFrame
from htnlift.controller.approach import _aligned_cells
from htnlift.controller.episode import EpisodeLimits, EpisodeRunner, StepFailed, needed_classes
from htnlift.controller.policy.exploration import explore
from htnlift.controller.policy.navigation import Navigator, disk
from htnlift.controller.policy.search import learn_search_prior
from htnlift.controller.scoring import run_scored_episode
from htnlift.sim.agent import AgentInterface
from htnlift.sim.perception import NoisyPerception, perception_with
from htnlift.vision.mapping import MapFeed, SemanticMap

from .alfred import ALFRED_ROOT, by_class, first_of, knowledge, needs_alfred, valid_seen, world_of
from .alfred import VALID_SEEN as VALID_SEEN_DIR

pytestmark = [needs_alfred, pytest.mark.timeout(1200)]  # the first run trains the parser (minutes)
ONT = load_ontology(ALFRED_ROOT)
CLASSES = sorted(ONT.world_classes)


class Walker:
    """A point agent on the 0.25 m grid with a wall map: the navigator's contract alone."""

    def __init__(self, x, z, rotation, blocked):
        self.x, self.z, self.rotation, self.blocked = x, z, rotation, blocked

    def act(self, a):
        if a == "MoveAhead":
            import math

            r = math.radians(self.rotation)
            nx, nz = self.x + 0.25 * math.sin(r), self.z + 0.25 * math.cos(r)
            if self.blocked(nx, nz):
                return False
            self.x, self.z = round(nx * 4) / 4, round(nz * 4) / 4
        else:
            self.rotation = (self.rotation + (90 if a == "RotateRight" else -90)) % 360
        return True


def test_fast_marching_reaches_the_goal_around_a_wall_and_stops_at_the_distance():
    frame = GridFrame(0.0, 0.0, 0.05, 120)  # 6 m square
    obstacle = np.zeros((120, 120), dtype=bool)
    obstacle[60, 0:100] = True  # a wall across z = 3 m with a gap at x > 5 m
    nav = Navigator(frame)
    target = np.array([[100, 20]])  # the object at z = 5 m, x = 1 m
    goal = disk(obstacle.shape, target, 0.75 / 0.05) & ~disk(obstacle.shape, target, 0.3 / 0.05)
    trav = nav.traversible(obstacle, (1.0, 1.0))
    dist = nav.distance_field(trav, goal)
    assert np.isfinite(dist[frame.cell(1.0, 1.0)])
    w = Walker(1.0, 1.0, 0, lambda x, z: obstacle[frame.cell(x, z)])
    xs = []
    for _ in range(200):
        a = nav.next_action(dist, trav, w.x, w.z, w.rotation)
        if a is None:
            break
        assert w.act(a), "the planned move ran into the wall"
        xs.append(w.x)
    d = np.hypot(w.x - 1.0, w.z - 5.0)
    assert 0.3 <= d <= 0.75 + 0.05, (w.x, w.z)
    assert max(xs) >= 5.0  # it went round through the gap, not through the wall


def test_cells_stood_on_are_free_and_a_walled_in_agent_is_let_out():
    frame = GridFrame(0.0, 0.0, 0.05, 120)
    obstacle = np.zeros((120, 120), dtype=bool)
    obstacle[40:80, 40:80] = True  # the map claims a 2 m block of furniture round the agent
    obstacle[100:115, 100:115] = True  # and a real one far away
    nav = Navigator(frame)
    inside = (3.0, 3.0)
    trav = nav.traversible(obstacle, inside)
    assert nav.boxed_in(trav, inside)
    goal = np.zeros_like(obstacle)
    goal[10:20, 10:20] = True
    assert not np.isfinite(nav.distance_field(trav, goal)[frame.cell(*inside)])
    relaxed = nav.traversible(obstacle, inside, relax_m=1.0)
    assert np.isfinite(nav.distance_field(relaxed, goal)[frame.cell(*inside)])
    assert not relaxed[frame.cell(5.5, 5.5)]  # far obstacles still count
    nav.note(2.25, 3.0)  # the agent has stood here: free whatever the map says
    assert nav.traversible(obstacle, inside)[frame.cell(2.25, 3.0)]
    nav.mark_blocked(2.25, 3.0, 270)  # a bump outranks having been near
    assert not nav.traversible(obstacle, inside)[frame.cell(2.05, 3.0)]


def test_the_speed_field_keeps_paths_off_furniture_and_on_floor_already_walked():
    frame = GridFrame(0.0, 0.0, 0.05, 80)
    obstacle = np.zeros((80, 80), dtype=bool)
    obstacle[20:60, 20:60] = True  # a block in the middle: round it left or right, as far either way
    start, goal_xz = (2.0, 0.5), (2.0, 3.5)

    def walk(walked_x):
        nav = Navigator(frame)
        for z in np.arange(0.75, 3.5, 0.25):
            nav.note(walked_x, z)
        goal = disk(obstacle.shape, np.array([frame.cell(*goal_xz)]), 3)
        trav = nav.traversible(obstacle, start)
        speed = nav.speed(obstacle)
        assert speed[frame.cell(walked_x, 2.0)] == 1.0 and speed[frame.cell(2.0, 0.9)] < 0.6  # walked; beside the block
        field = nav.distance_field(trav, goal, speed)
        w = Walker(*start, 0, lambda x, z: obstacle[frame.cell(x, z)])
        xs = []
        for _ in range(100):
            a = nav.next_action(field, trav, w.x, w.z, w.rotation)
            if a is None:
                break
            assert w.act(a)
            xs.append(w.x)
        assert np.hypot(w.x - goal_xz[0], w.z - goal_xz[1]) <= 0.2
        return xs

    assert max(walk(3.5)) >= 3.25  # the way walked before, not the equally long other one
    assert min(walk(0.5)) <= 0.75


def test_what_a_plan_needs_on_the_map_follows_the_task_type():
    def needs(**goal):
        return {(tuple(sorted(a)), n) for a, n in needed_classes(FormalGoal(**goal))}

    assert needs(task_type="pick_two_obj_and_place", object="Book", parent="Desk") == {(("Book",), 2), (("Desk",), 1)}
    assert (("Microwave",), 1) in needs(task_type="pick_heat_then_place_in_recep", object="Egg", parent="CounterTop")
    clean = needs(task_type="pick_clean_then_place_in_recep", object="Mug", parent="Cabinet")
    assert {(("SinkBasin",), 1), (("Faucet",), 1)} <= clean
    assert (("ButterKnife", "Knife"), 1) in needs(
        task_type="pick_and_place_simple", object="Apple", parent="Fridge", sliced=True
    )


def test_small_targets_are_approached_in_line_with_a_heading():
    frame = GridFrame(0.0, 0.0, 0.05, 60)
    aligned = _aligned_cells(frame, (60, 60), 1.5, 1.5)
    assert aligned[frame.cell(1.5, 0.5)] and aligned[frame.cell(0.5, 1.5)]  # straight south and west of it
    assert not aligned[frame.cell(0.5, 0.5)]  # on the diagonal: out of view after a turn


def test_a_slice_put_in_a_receptacle_is_looked_for_there_not_where_the_loaf_was():
    """A cooled bread slice is taken back out of the fridge it was put in: the belief knows it is
    there (a slice placeholder is the piece put there), and of the slices in view only one near
    the fridge is it, not another slice of the loaf on the counter within reach."""
    from htnlift.common.contracts import SceneObject
    from htnlift.controller.belief import Belief
    from htnlift.controller.policy.interaction import SeenInstance, choose

    belief = Belief(frozenset({"Fridge"}))
    inventory = [
        SceneObject("Bread_0", "Bread", x=-0.56, y=1.0, z=5.93),
        SceneObject("Fridge_21", "Fridge", x=-0.52, y=0.86, z=3.82),
        SceneObject("CounterTop_12", "CounterTop", x=-0.3, y=0.9, z=4.97),
    ]
    belief.refresh(inventory)
    assert belief.container_of("Bread_0|BreadSliced") is None
    belief.acted("PickupObject", ("Bread_0|BreadSliced",))
    belief.acted("PutObject", ("Bread_0|BreadSliced", "Fridge_21"))
    belief.refresh(inventory)  # a fresh map still has the loaf's slices where they were cut
    assert belief.container_of("Bread_0|BreadSliced").id == "Fridge_21"
    cls, pos = belief.target_of("Bread_0|BreadSliced")
    assert cls == "BreadSliced" and (pos[0], pos[2]) == (-0.52, 3.82)

    def seen(x, z, distance):
        none = np.zeros((0, 2))
        return SeenInstance(1, "BreadSliced", (x, 1.0, z), (10, 10), 50, distance, none, none)

    on_counter, in_fridge = seen(-0.6, 4.9, 0.9), seen(-0.35, 3.57, 1.2)
    assert choose([on_counter], "BreadSliced", pos, max_distance=1.45) is on_counter  # nearest the target, no limit
    assert choose([on_counter], "BreadSliced", pos, max_distance=1.45, within_m=1.0) is None
    assert choose([on_counter, in_fridge], "BreadSliced", pos, max_distance=1.45, within_m=1.0) is in_fridge
    belief.acted("PickupObject", ("Bread_0|BreadSliced",))
    assert belief.container_of("Bread_0|BreadSliced") is None  # taken out: no longer there


def test_another_of_the_class_in_reach_is_not_taken_for_the_target_seen_beyond_it():
    """The apple heated in the microwave is seen just beyond reach, another (beside the sink) in
    reach: the one in reach is not taken, in this frame or after the heated one was seen in an
    earlier one; once in reach, the heated one is. Two halves of one split mask are one thing."""
    from htnlift.controller.policy.interaction import SeenInstance, choose, out_of_reach_offset

    def seen(x, z, distance):
        none = np.zeros((0, 2))
        return SeenInstance(1, "Apple", (x, 0.9, z), (10, 10), 50, distance, none, none)

    in_microwave = (-0.29, 0.9, 0.10)
    heated, beside_sink = seen(-0.38, 0.25, 1.66), seen(-1.01, 0.37, 1.35)
    assert choose([beside_sink], "Apple", in_microwave, max_distance=1.45) is beside_sink  # nothing nearer seen
    assert choose([heated, beside_sink], "Apple", in_microwave, max_distance=1.45) is None
    earlier = out_of_reach_offset([heated], in_microwave, 1.45)
    assert earlier == pytest.approx(0.175, abs=0.001)
    assert choose([beside_sink], "Apple", in_microwave, max_distance=1.45, out_of_reach_off=earlier) is None
    heated_near = seen(-0.38, 0.25, 1.2)
    assert choose([heated_near, beside_sink], "Apple", in_microwave, 1.45, out_of_reach_off=earlier) is heated_near
    half, other_half = seen(-0.36, 0.22, 1.4), seen(-0.40, 0.28, 1.5)  # one apple's split mask
    assert choose([half, other_half], "Apple", in_microwave, max_distance=1.45) is half


def test_a_pot_something_was_put_in_is_the_one_there_and_is_taken_by_its_rim():
    """A fork was put in the pan on one burner; the pot on the next, 0.3 m away and labelled a
    pan in this frame, is not the one to take. The pan is taken by the interior pixel farthest
    from the fork, not the one on the fork (a pixel there picks up the fork)."""
    from htnlift.controller.approach import FILLED_M
    from htnlift.controller.policy.interaction import SeenInstance, choose, pointing_away

    fork_at = (-2.36, 0.95, 1.98)
    pixels = np.array([[10, 10], [10, 20], [10, 30]])
    on_the_fork_to_rim = np.array([[-2.36, 1.98], [-2.30, 2.05], [-2.22, 2.12]])
    pan = SeenInstance(1, "Pan", (-2.33, 0.93, 2.04), (10, 10), 200, 0.9, pixels, on_the_fork_to_rim)
    pot = SeenInstance(2, "Pan", (-2.40, 0.93, 1.74), (30, 10), 200, 1.0, pixels, on_the_fork_to_rim - [0, 0.3])
    assert choose([pot], "Pan", fork_at, max_distance=1.45, within_m=FILLED_M) is None
    taken = choose([pot, pan], "Pan", fork_at, max_distance=1.45, within_m=FILLED_M)
    assert taken.instance == 1 and taken.pixel == (10, 10)  # pointed near the fork
    assert pointing_away(taken, [(fork_at[0], fork_at[2])]).pixel == (10, 30)  # by the rim


def test_the_first_of_two_put_down_is_not_taken_again_and_the_second_goes_where_it_went():
    """Pick two: the noisy map has a duplicate of the first candle where it was taken from, and
    the first, put down beside that, must not be taken again as the second; nor is one seen as a
    candle within the uncertain disc of one put down unseen. The second goes to the receptacle
    the first went into: to where the first lies, not to the mapped middle of a region that
    the map made of two cabinets."""
    from htnlift.common.contracts import SceneObject
    from htnlift.controller.belief import Belief
    from htnlift.controller.policy.interaction import SeenInstance, choose

    belief = Belief(frozenset({"Cabinet"}))
    inventory = [
        SceneObject("Candle_5", "Candle", x=0.6, y=1.0, z=4.32),
        SceneObject("Candle_6", "Candle", x=1.03, y=1.0, z=4.38),
        SceneObject("SoapBar_7", "SoapBar", x=3.0, y=1.0, z=1.0),
        SceneObject("Cabinet_19", "Cabinet", x=-0.12, y=0.28, z=2.8),
    ]
    belief.refresh(inventory)
    assert belief.target_of("Cabinet_19") == ("Cabinet", (-0.12, 0.28, 2.8))
    belief.acted("PickupObject", ("Candle_5",))
    belief.put_down["Candle_5"] = (0.21, 3.58, 0.3)  # seen there after the put
    belief.acted("PutObject", ("Candle_5", "Cabinet_19"))
    belief.refresh(inventory)
    assert belief.put_down_others("Candle_6", "Candle") == [(0.21, 3.58, 0.3)]
    assert belief.put_down_others("Candle_5", "Candle") == []  # itself: taking it out again is right
    assert belief.put_down_others("SoapBar_7", "SoapBar") == []
    cls, pos = belief.target_of("Cabinet_19")
    assert cls == "Cabinet" and (pos[0], pos[2]) == (0.21, 3.58)  # where the first went

    def seen(x, z, distance):
        none = np.zeros((0, 2))
        return SeenInstance(1, "Candle", (x, 1.0, z), (10, 10), 50, distance, none, none)

    first, second = seen(0.25, 3.62, 0.6), seen(1.0, 4.9, 1.3)
    avoid = belief.put_down_others("Candle_6", "Candle")
    target = belief.target_of("Candle_6")[1]
    assert choose([first], "Candle", target, max_distance=1.45) is first  # without the memory: taken again
    assert choose([first], "Candle", target, max_distance=1.45, avoid=avoid) is None
    assert choose([first, second], "Candle", target, max_distance=1.45, avoid=avoid) is second
    assert choose([first], "Candle", target, max_distance=1.45, avoid=[(0.5, 3.9, 0.6)]) is None  # unseen: wider
    belief.acted("PickupObject", ("Candle_5",))
    assert belief.put_down_others("Candle_6", "Candle") == []  # taken back: it lies nowhere now
    assert belief.target_of("Cabinet_19")[1] == (-0.12, 0.28, 2.8)


def test_a_thing_put_down_is_noted_where_it_went_not_at_another_of_its_class_brought_into_view():
    """The first spray bottle goes into the garbage can; the put brings the second, on the
    toilet beside it and mapped there, into view. The first is noted in the can (or at the aim,
    unseen), never at the second, and the disc avoided reaches only halfway to the second."""
    from htnlift.controller.approach import PUT_DOWN_SEEN_M, PUT_DOWN_UNSEEN_M, where_put_down

    aimed, in_can, on_toilet = (-0.47, -3.8), (-0.5, -3.78), (-0.2, -3.87)
    mapped_second = [(-0.19, -3.9)]
    assert where_put_down(aimed, [], [in_can, on_toilet], []) == (*in_can, PUT_DOWN_SEEN_M)
    x, z, r = where_put_down(aimed, [], [on_toilet], mapped_second)  # the first unseen in the can
    assert (x, z) == aimed and r < 0.3 / 2 + 0.01 < PUT_DOWN_UNSEEN_M
    assert where_put_down(aimed, [], [on_toilet], [])[:2] == on_toilet  # without the map: taken for it
    x, z, r = where_put_down(aimed, [], [in_can, on_toilet], mapped_second)
    assert (x, z) == in_can and math.hypot(on_toilet[0] - x, on_toilet[1] - z) > r
    assert where_put_down(aimed, [in_can], [in_can], []) == (*in_can, PUT_DOWN_SEEN_M)  # seen before: the nearest


def test_a_put_into_what_was_opened_aims_where_it_was_opened():
    """The noisy map makes one instance of two cabinets side by side; the put into it aims at
    the point the cabinet was opened at, not the mapped middle (the closed one beside it), and
    once something went in, at where that went."""
    from htnlift.common.contracts import SceneObject
    from htnlift.controller.belief import Belief

    belief = Belief(frozenset({"Cabinet"}))
    belief.refresh([SceneObject("Cabinet_4", "Cabinet", x=1.0, y=0.4, z=2.0)])
    assert belief.target_of("Cabinet_4") == ("Cabinet", (1.0, 0.4, 2.0))
    belief.opened_at["Cabinet_4"] = (1.4, 2.1)
    assert belief.target_of("Cabinet_4") == ("Cabinet", (1.4, 0.4, 2.1))
    belief.put_down["Cup_2"] = (1.35, 2.2, 0.3)
    belief.placed["Cup_2"] = "Cabinet_4"
    assert belief.target_of("Cabinet_4") == ("Cabinet", (1.35, 0.4, 2.2))


def test_search_prior_sends_the_agent_to_a_likely_receptacle():
    prior = learn_search_prior(valid_seen())
    eggs = prior.where("Egg")
    assert eggs and eggs[0][0] in ("Fridge", "CounterTop", "DiningTable", "SinkBasin")
    assert abs(sum(p for _, p in eggs) - 1) < 1e-9
    only = prior.where("Egg", present={"Fridge", "Sofa"})
    assert [r for r, _ in only] == ["Fridge"]


def test_frontier_exploration_maps_the_goal_objects_and_random_covers_less():
    traj = first_of("pick_heat_then_place_in_recep")

    def run(kind, budget):
        agent = AgentInterface(world_of(traj))
        p = agent.last.pose
        feed = MapFeed(SemanticMap(CLASSES, (p.x, p.z)))
        trace = explore(kind, agent, feed, budget)
        assert trace.steps <= budget
        _, explored = feed.layers()
        return explored.sum(), {o.object_class for o in feed.map.objects(ONT.receptacles, ONT.pickupable)}

    assert run("frontier", 40)[0] > run("random", 40)[0]  # the same steps see more
    assert {"Microwave", traj.pddl_params.parent_target} <= run("frontier", 150)[1]


def test_noise_overrides_replace_the_noisy_perceptions_parameters_and_bad_ones_are_refused():
    from htnlift.evaluation.maps import map_eval

    p = perception_with("noisy", "max_recall=0.9, confusion=0.05,boundary_px=1", seed=4)
    assert p == NoisyPerception(max_recall=0.9, confusion=0.05, boundary_px=1, seed=4)
    assert perception_with("noisy", "") == NoisyPerception() and perception_with("gt") is None
    for bad, match in [
        ("miss=0.1", "unknown perception parameter 'miss'; the parameters are max_recall, size_px, confusion"),
        ("seed=3", "unknown perception parameter 'seed'"),  # --seed sets it
        ("confusion=lots", "confusion needs a number, got 'lots'; the parameters are max_recall"),
        ("boundary_px=1.5", "boundary_px needs a whole number"),
        ("merge", "merge needs a value"),
        ("merge=0.1,merge=0.2", "given twice"),
        ("max_recall=2", "max_recall=2.0 is out of range"),
        ("size_px=nan", "out of range"),
    ]:
        with pytest.raises(ValueError, match=match):
            perception_with("noisy", bad)
    with pytest.raises(ValueError, match="overrides are of the noisy perception"):
        perception_with("gt", "confusion=0.2")
    with pytest.raises(ValueError, match="unknown perception parameter 'misclassify'"):  # before any loading
        map_eval(VALID_SEEN_DIR, ALFRED_ROOT, None, noise="misclassify=0.05", progress=False)


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    from htnlift.controller.runtime import LocalStack

    from .helpers import learned_domains

    s = LocalStack(load_config(None), learned_domains())
    yield s
    s.close()


def test_an_episode_end_to_end_on_a_real_trajectory(stack):
    traj = first_of("pick_and_place_simple")
    # annotation 1 ("Place book on right bedside table"): annotation 0 names only "the table" in a
    # room with a dining table too, a parsing question parse-eval measures, not this test's
    report = run_scored_episode(traj, 1, knowledge(), stack.make_runtime)
    assert report.goal == report.truth  # the goal sentence parsed right
    assert report.plan and report.plan[0][0] == "GotoLocation"
    assert report.success and report.failure_stage == "none" and report.goal_condition == 1.0
    assert 0 < report.plw_success <= 1 and report.steps <= 1000
    assert all(a["action"] for a in report.actions)


def test_a_failed_step_is_recovered_or_re_planned(stack):
    traj = first_of("pick_and_place_simple")
    agent = AgentInterface(world_of(traj))
    runner = EpisodeRunner(agent, stack.make_runtime(agent, "t"), EpisodeLimits())
    real = runner.approach.interact
    calls = {"n": 0}

    def flaky(action, sid):  # the first pick-up fails as if the gripper slipped
        calls["n"] += 1
        if action == "PickupObject" and calls["n"] == 1:
            return False
        return real(action, sid)

    runner.approach.interact = flaky
    out = runner.run(traj.annotations[0].task_desc, traj.annotations[0].high_descs)
    assert calls["n"] >= 3 and out.plan_completed
    assert any(a.action == "RotateLeft" for a in out.actions)  # the sidestep


def test_a_plan_that_fails_with_the_object_in_hand_is_re_planned_from_the_hand(stack):
    """Every put of the first plan fails, after the pick-up: the episode plans again from where
    it stands, holding the object (the learned recipes for a start with it in hand; going to
    what is in hand goes nowhere), and the second plan puts it where the goal wants it."""
    from htnlift.controller.scoring import score_episode

    traj = first_of("pick_and_place_simple")
    world = world_of(traj)
    agent = AgentInterface(world)
    runner = EpisodeRunner(agent, stack.make_runtime(agent, "t"), EpisodeLimits())
    real = runner.approach.interact

    def first_plan_cannot_put(action, sid, **kw):
        if action == "PutObject" and runner.out.replans == 0:
            return False
        return real(action, sid, **kw)

    runner.approach.interact = first_plan_cannot_put
    out = runner.run(traj.annotations[0].task_desc, traj.annotations[0].high_descs)
    assert out.replans == 1 and out.plan_completed, out.reason
    assert runner.belief.holding == ""
    assert score_episode(traj, 0, world, agent, out, 1.0).success


def test_a_target_nothing_of_its_class_is_found_at_is_given_up_for_another_instance(stack):
    """A noisy map's phantom: the candle the plan names is where no candle is ever found (every
    pick-up of it fails as not in view). After the retries, the plan takes the nearest other
    mapped candle instead, says so, and the trajectory's goal (a candle on the toilet, any
    candle) is met; the one given up stays out of the belief, whatever id the map gives it next."""
    from htnlift.controller.scoring import score_episode

    traj = next(t for t in valid_seen() if "pick_and_place_simple-Candle-None-Toilet-407" in t.path)
    world = world_of(traj)
    assert len(by_class(world, "Candle")) >= 2
    agent = AgentInterface(world)
    runner = EpisodeRunner(agent, stack.make_runtime(agent, "t"), EpisodeLimits())
    real = runner.approach.interact
    phantom: list[str] = []

    def never_there(action, sid, **kw):
        if action == "PickupObject":
            phantom[:] = phantom or [sid]  # the first candle the plan names
            if sid == phantom[0]:
                return False
        return real(action, sid, **kw)

    runner.approach.interact = never_there
    out = runner.run(traj.annotations[0].task_desc, traj.annotations[0].high_descs)
    (given_up, taken), *_ = out.retargeted
    assert given_up == phantom[0] and taken != given_up and taken.startswith("Candle_")
    assert out.plan_completed and runner.belief.holding == ""
    assert score_episode(traj, 0, world, agent, out, 1.0).success
    (cls, x, z), *_ = runner.belief.given_up
    runner.inventory()  # the map numbers its instances afresh: the one given up is left out by place
    candles = [o for o in runner.belief.objects.values() if o.object_class == "Candle"]
    assert cls == "Candle" and candles and all(np.hypot(o.x - x, o.z - z) > 0.5 for o in candles)


def test_a_thing_one_frame_labels_a_book_is_not_taken_where_the_map_saw_a_laptop(stack):
    """A detector labels a laptop a book in one frame of twenty; of seven views tried, one may.
    The sighting is checked against the map's votes where it is pointed at: a laptop's place is
    not a book's, a book's place is, and furniture (not checked: its votes stack) is taken."""
    from htnlift.controller.policy.interaction import SeenInstance

    traj = first_of("pick_and_place_simple")
    agent = AgentInterface(world_of(traj))
    runner = EpisodeRunner(agent, stack.make_runtime(agent, "t"), EpisodeLimits())
    feed = runner.actor.mapview
    frame, m = feed.frame, feed.map
    laptop_at, book_at = frame.cell(1.0, 1.0), frame.cell(2.0, 1.0)
    for (r, c), cls in ((laptop_at, "Laptop"), (book_at, "Book")):
        m.height_n[m.index[cls], r - 3 : r + 4, c - 3 : c + 4] = 20
    m.height_n[m.index["Book"], laptop_at[0] - 3 : laptop_at[0] + 4, laptop_at[1] - 3 : laptop_at[1] + 4] = 1

    def seen(inst, cls, x, z):
        return SeenInstance(inst, cls, (x, 0.8, z), (10, 10), 200, 1.0, np.zeros((0, 2)), np.zeros((0, 2)))

    on_laptop, on_book = seen(1, "Book", 1.0, 1.0), seen(2, "Book", 2.0, 1.0)
    choose = runner.approach._choose_confirmed
    assert choose([on_laptop], "Book", (1.0, 0.8, 1.0), None, []) is None
    assert choose([on_laptop, on_book], "Book", (1.0, 0.8, 1.0), None, []) is on_book
    desk = seen(3, "Desk", 1.0, 1.0)
    m.height_n[m.index["SideTable"], laptop_at[0] - 3 : laptop_at[0] + 4, laptop_at[1] - 3 : laptop_at[1] + 4] = 50
    assert choose([desk], "Desk", (1.0, 0.8, 1.0), None, []) is desk


def test_a_lamp_seen_beyond_reach_is_walked_up_to_by_where_it_was_seen(stack):
    """A noisy map's region of a floor lamp spreads toward where it was seen from, and the
    approach to it stood out of the lamp's reach, with the straight step toward it blocked. The
    lamp in view beyond reach is then walked up to by where it was seen and switched on; a
    sighting far from where the map has the target, or within reach already, is not followed."""
    import dataclasses
    import math

    from htnlift.common.contracts import SceneObject
    from htnlift.controller.approach import INTERACT_M, _far_sighting
    from htnlift.controller.policy.interaction import seen_instances
    from htnlift.sim.knowledge import GRID_M

    traj = first_of("look_at_obj_in_light", lambda t: "FloorLamp" in t.path)
    world = world_of(traj)
    (lamp,) = by_class(world, "FloorLamp")
    a = world.state.agent

    def stand(cx: int, cz: int) -> None:
        a.x, a.z, a.horizon = cx * GRID_M, cz * GRID_M, 15
        a.rotation = (round(math.degrees(math.atan2(lamp.pos[0] - a.x, lamp.pos[2] - a.z)) / 90) * 90) % 360

    def lamp_seen(agent):
        return [s for s in seen_instances(agent.last, agent.intrinsics) if s.object_class == "FloorLamp"]

    for cx, cz in sorted(world.know.reachable):  # a standpoint that sees the lamp out of reach
        stand(cx, cz)
        if 1.7 <= world.distance(lamp) <= 2.4 and world.in_view(lamp):
            agent = AgentInterface(world)
            runner = EpisodeRunner(agent, stack.make_runtime(agent, "t"), EpisodeLimits())
            for _ in range(4):  # map the room around from here
                runner.actor.act("RotateRight")
            obj = SceneObject("FloorLamp_1", "FloorLamp", float(lamp.pos[0]), float(lamp.pos[1]), float(lamp.pos[2]))
            runner.belief.refresh([obj])
            runner.approach.face(obj)
            if lamp_seen(agent):
                break
    else:
        raise AssertionError("no standpoint sees the lamp from beyond its reach")
    (seen,) = lamp_seen(agent)
    assert seen.distance > INTERACT_M
    assert _far_sighting([seen], "FloorLamp", lamp.pos, []) is not None
    assert _far_sighting([seen], "FloorLamp", (lamp.pos[0] + 3, 0, lamp.pos[2]), []) is None  # another lamp's place
    assert _far_sighting([seen], "DeskLamp", lamp.pos, []) is None
    near = dataclasses.replace(seen, distance=1.0)
    assert _far_sighting([near], "FloorLamp", lamp.pos, []) is None  # in reach: acted on, not walked to
    runner.approach.close_in = lambda *args, **kw: False  # the straight step toward it is blocked
    assert runner.approach.interact("ToggleObjectOn", "FloorLamp_1")
    assert lamp.is_on and world.distance(lamp) <= 1.5


def test_a_target_a_step_already_acted_on_is_not_swapped(stack):
    """The fridge opened is the one to put into: a failed put into it is not retargeted to
    another fridge, and neither is a target whose class has no other mapped instance."""
    from htnlift.common.contracts import SceneObject

    traj = first_of("pick_and_place_simple")
    agent = AgentInterface(world_of(traj))
    runner = EpisodeRunner(agent, stack.make_runtime(agent, "t"), EpisodeLimits())
    runner.belief.refresh(
        [
            SceneObject("Fridge_1", "Fridge", x=1.0, y=0.0, z=1.0),
            SceneObject("Fridge_2", "Fridge", x=3.0, y=0.0, z=1.0),
            SceneObject("Apple_3", "Apple", x=0.0, y=0.0, z=0.0),
        ]
    )
    plan = [
        ("GotoLocation", ("Fridge_1",)),
        ("OpenObject", ("Fridge_1",)),
        ("GotoLocation", ("Fridge_1",)),
        ("PutObject", ("Apple_3", "Fridge_1")),
    ]
    assert runner.execution.retarget(plan, 3) is None
    assert runner.execution.retarget(plan[2:], 1) == [
        ("GotoLocation", ("Fridge_2",)),
        ("PutObject", ("Apple_3", "Fridge_2")),
    ]
    assert runner.execution.retarget([("PickupObject", ("Apple_3",))], 0) is None  # the only apple
    assert [o.id for o in runner.belief.alternatives("Fridge_2")] == []  # Fridge_1 was given up


def test_unreachable_targets_end_in_a_clear_failure_not_a_hang(stack):
    traj = first_of("pick_and_place_simple")
    agent = AgentInterface(world_of(traj))
    rt = stack.make_runtime(agent, "t")
    runner = EpisodeRunner(agent, rt, EpisodeLimits(max_steps=60, explore_steps=20))
    out = runner.run("Put the pineapple on the moon.", ())
    assert out.reason and out.stage in ("planning", "control", "vision", "language")
    assert str(StepFailed("could not reach Fridge_21 (2.88 m away)", 2)) == "could not reach Fridge_21 (2.88 m away)"
    assert agent.steps <= 60
    with pytest.raises(StepFailed):
        runner.belief.target_of("Nothing_99")


def test_map_eval_reports_targets_errors_coverage_and_draws_maps(tmp_path):
    from htnlift.evaluation.maps import map_eval

    r = map_eval(
        VALID_SEEN_DIR,
        ALFRED_ROOT,
        None,
        "frontier",
        120,
        "max_recall=0.9,confusion=0.05",  # the noisy perception, those two replaced
        limit=2,
        png_dir=tmp_path,
        progress=False,
    )
    assert r["episodes"] == 2 and 0 <= r["targets_located_rate"] <= r["targets_found_rate"] <= 1
    assert r["perception"] == "noisy" and r["noise"] == "max_recall=0.9,confusion=0.05"
    assert r["position_error_m"]["p50"] is not None and r["position_error_m"]["p50"] < 0.5
    assert 0.3 < r["coverage"] <= 1 and r["frame_ms"]["p50"] > 0
    assert sorted(p.name for p in tmp_path.glob("*.png")) == ["map-000.png", "map-001.png"]
    assert r["by_step"] and all(0 <= v["coverage"] <= 1 for v in r["by_step"].values())


def test_a_cancelled_episode_stops_at_its_next_action(stack):
    """A caller that went away (the RPC's context no longer active) ends the episode at once,
    in exploration or in the plan, with what it did so far."""
    traj = first_of("pick_and_place_simple")
    for after in (5, 100):  # while exploring, and (past its 96 exploring steps) while acting
        agent = AgentInterface(world_of(traj))
        # the whole exploration, so that step 100 falls in the plan
        limits = EpisodeLimits(cancelled=lambda a=agent, n=after: a.steps >= n, stop_once_mapped=False)
        out = EpisodeRunner(agent, stack.make_runtime(agent, "t"), limits).run(traj.annotations[1].task_desc)
        assert out.reason == "cancelled: the caller went away" and not out.plan_completed, out.reason
        assert agent.steps == after, agent.steps


def test_an_instruction_of_ones_own_is_scored_against_its_parsed_goal(stack):
    """`htnlift run "my own instruction"`: no annotation describes it, so the episode is judged
    against the goal parsed from it, not the trajectory's; no parsed goal is a language failure."""
    import dataclasses

    from htnlift.controller.scoring import score_episode

    traj = first_of("pick_and_place_simple")
    world = world_of(traj)
    agent = AgentInterface(world)
    out = EpisodeRunner(agent, stack.make_runtime(agent, "t"), EpisodeLimits()).run(traj.annotations[1].task_desc)
    truth = FormalGoal.from_trajectory(traj)
    assert out.goal.fields() == truth.fields() and score_episode(traj, 1, world, agent, out, 1.0).success
    own = score_episode(traj, 1, world, agent, out, 1.0, goal_of_instruction=True)
    assert own.success and own.scored_against == "instruction" and own.truth == truth.fields()
    elsewhere = dataclasses.replace(
        out, goal=dataclasses.replace(truth, parent="Fridge")
    )  # asked: the book in a fridge
    other = score_episode(traj, 1, world, agent, elsewhere, 1.0, goal_of_instruction=True)
    assert not other.success and other.truth["parent"] == "Fridge"
    unparsed = score_episode(traj, 1, world, agent, dataclasses.replace(out, goal=None), 1.0, goal_of_instruction=True)
    assert not unparsed.success and unparsed.failure_stage == "language"


def test_exploration_keeps_half_the_failure_budget_for_the_task(stack):
    """In this valid_seen episode the explorer bumped into unmapped furniture ten times, which
    ended the episode before its goal was parsed; it stops at half the budget and goes on."""
    from htnlift.controller.acting import exploration_failures

    traj = next(t for t in valid_seen() if "trial_T20190907_074425_330493" in t.path)
    limits = EpisodeLimits(stop_once_mapped=False)  # the whole exploration, bumps and all
    report = run_scored_episode(traj, 0, knowledge(), stack.make_runtime, limits)
    bumps = [a for a in report.actions if a["target"] == "explore" and not a["success"]]
    assert len(bumps) == exploration_failures(limits) == 5
    assert "spent exploring" not in report.reason and report.goal  # parsed, with the map it had


def test_exploration_stops_once_what_the_goal_needs_is_mapped(stack):
    """A kitchen the whole exploration takes 81 steps over; its goal's apple, microwave and
    dining table are mapped after 20."""
    traj = first_of("pick_heat_then_place_in_recep")
    events = []
    full = run_scored_episode(traj, 0, knowledge(), stack.make_runtime, EpisodeLimits(stop_once_mapped=False))
    early = run_scored_episode(
        traj,
        0,
        knowledge(),
        stack.make_runtime,
        EpisodeLimits(),
        on_event=lambda kind, data: events.append((kind, data)),
    )
    explored = lambda r: sum(a["target"] == "explore" for a in r.actions)  # noqa: E731
    assert explored(early) < explored(full) and early.steps < full.steps
    assert any(kind == "explored" and "what the goal needs is mapped" in d["stopped"] for kind, d in events)
    assert early.goal == full.goal and early.plan


def test_a_failure_budget_of_one_is_not_spent_before_exploring():
    from htnlift.controller.acting import exploration_failures

    assert exploration_failures(EpisodeLimits(max_failures=1)) == 1
    assert exploration_failures(EpisodeLimits(max_failures=0)) == 1  # the whole budget's check comes first


def test_a_parse_the_searched_map_cannot_serve_gives_way_to_one_it_can(stack):
    """Language that recovers: "cup" said of the only drinking vessel in a bedroom, a mug. The
    first parse needs a Cup; none is mapped or found by the search, so the parse grounded in
    what is mapped (a Mug) replaces it, the episode says so, and the trajectory's goal is met."""
    from htnlift.controller.scoring import score_episode

    traj = next(t for t in valid_seen() if "pick_and_place_simple-Mug-None-Dresser-311" in t.path)
    world = world_of(traj)
    assert not by_class(world, "Cup")
    agent = AgentInterface(world)
    events: list[tuple[str, dict]] = []
    runner = EpisodeRunner(agent, stack.make_runtime(agent, "t"), EpisodeLimits(), lambda k, d: events.append((k, d)))
    out = runner.run("Put the cup on the dresser.")
    assert out.reparsed_from.get("object") == "Cup" and out.goal.object == "Mug"
    assert ("reparsed", {"because": "the first parse needs what is not mapped", "changed": {"object": "Mug"}}) in events
    report = score_episode(traj, 0, world, agent, out, 1.0)
    assert report.success and report.reparsed_from["object"] == "Cup"


def test_a_confident_parse_naming_what_is_not_mapped_yet_is_searched_for_before_grounding(stack):
    """Eight exploring steps in a kitchen map no microwave. Grounded in what they mapped, "put an
    egg in the microwave" would become another receptacle; the parse without the scene is
    confident and names the microwave, so the episode searches for it first, finds it, grounds
    the parse again, and puts the egg in the microwave."""
    from htnlift.controller.scoring import score_episode

    traj = next(t for t in valid_seen() if "pick_and_place_simple-Egg-None-Microwave-4" in t.path)
    world = world_of(traj)
    agent = AgentInterface(world)
    runner = EpisodeRunner(agent, stack.make_runtime(agent, "t"), EpisodeLimits(explore_steps=8))
    out = runner.run("Put an egg in the microwave.")
    # "searched, found": the grounded parse differed, and the free one's microwave was not mapped
    assert out.grounding == "searched, found" and out.goal.parent == "Microwave"
    assert score_episode(traj, 0, world, agent, out, 1.0).success


def test_a_right_first_parse_replaced_for_want_of_its_classes_is_a_vision_failure():
    """The map bent a right parse (the lamp it names was never mapped): the first stage that
    went wrong is vision, not the language the replacement parse was scored on."""
    from htnlift.controller.acting import EpisodeOutcome
    from htnlift.controller.scoring import attribute

    truth = FormalGoal("look_at_obj_in_light", "Statue", toggle="FloorLamp").fields()
    out = EpisodeOutcome(goal=FormalGoal("pick_and_place_simple", "Statue", "CoffeeTable"), reparsed_from=truth)
    assert attribute(out, truth, ["Statue", "FloorLamp"], success=False) == "vision"
    wrong_first = dict(truth, toggle="DeskLamp")
    out.reparsed_from = wrong_first
    assert attribute(out, truth, ["Statue", "FloorLamp"], success=False) == "language"


def test_a_cup_in_a_closed_wall_cabinet_is_found_by_the_search(stack):
    """FloorPlan26's cabinets hang on the wall above the counters, out of every exploring view
    (those look down); this train task's only cup is inside one, closed. The search, re-ranked
    after each visit, opens the cabinets that visiting the fridge, the microwave and the counters
    mapped, and finds the cup. It remembers what it searched by place, not by the map's
    instance ids (renumbered as the map grows), so it opens nothing twice."""
    from htnlift.controller.acting import ExploringView
    from htnlift.sim.knowledge import load_split
    from htnlift.sim.world import World

    from .alfred import CACHE

    name = "pick_and_place_with_movable_recep-Fork-Cup-SinkBasin-26/trial_T20190908_005603_789152"
    (traj,), kb = load_split(ALFRED_ROOT / "json_2.1.0" / "train" / name, ALFRED_ROOT, CACHE)
    world = World(traj, kb)
    (cup,) = [o for o in world.state.objects.values() if o.cls == "Cup"]
    assert cup.parent.startswith("Cabinet") and cup.pos[1] > 1.5 and not world.state.objects[cup.parent].is_open
    agent = AgentInterface(world)
    runner = EpisodeRunner(agent, stack.make_runtime(agent, "t"), EpisodeLimits())
    explore("frontier", agent, ExploringView(runner.actor), 300)
    runner.inventory()
    assert "Cup" not in {o.object_class for o in runner.belief.objects.values()}  # nothing explored saw it
    runner.search.search_missing(FormalGoal("pick_and_place_with_movable_recep", "Fork", "SinkBasin", mrecep="Cup"))
    assert "Cup" in {o.object_class for o in runner.belief.objects.values()}
    opened = [a for a in runner.out.actions if a.action == "OpenObject"]
    assert any(a.success and a.target.startswith("Cabinet") for a in opened)
    assert not any(a.reason == "already-open" for a in opened)


def test_cabinets_stay_possible_for_the_parse_while_none_is_mapped_above_a_mapped_counter():
    """Wall cabinets hang above the exploring views: with a counter mapped and no cabinet, a
    parse may still say "cabinet"; without a counter (a bedroom) it may not."""
    from htnlift.common.contracts import SceneObject
    from htnlift.controller.belief import grounding_classes

    def mapped(*classes):
        return [SceneObject(f"{c}_{i}", c, 0.0, 0.0, 0.0) for i, c in enumerate(classes)]

    assert "Cabinet" in grounding_classes(mapped("CounterTop", "Fridge"), ONT.pickupable)
    assert "Cabinet" not in grounding_classes(mapped("Bed", "Dresser"), ONT.pickupable)
    assert grounding_classes(mapped("CounterTop", "Cabinet"), ONT.pickupable).count("Cabinet") == 1
