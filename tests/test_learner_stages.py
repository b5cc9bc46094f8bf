"""Each learner stage on small hand-checked inputs, the dissertation's listings among them."""

from __future__ import annotations

import numpy as np
import pytest

from htnlift.common.alfred import Trajectory, load_ontology
from htnlift.learner.cluster import cluster_task_types, purity, scores
from htnlift.learner.construct import hierarchical_methods, simple_methods
from htnlift.learner.generalize import CommonRef, GeneralMethod, Recipe, generalize, longest_common_run, merge
from htnlift.learner.hddl_writer import Variant, holding_recipes, put_down_first, skip_achieved, with_done
from htnlift.learner.parameterize import Call, ParamMethod, parameterize
from htnlift.learner.sentences import sentence
from htnlift.llm.nl2fl import MethodName, formalize, name_method, repair_json
from htnlift.llm.nl2fl import parameterize as nl_parameterize

from .alfred import ALFRED_ROOT, needs_alfred

ONT = load_ontology(ALFRED_ROOT) if ALFRED_ROOT.exists() else None
CLASSES = frozenset(ONT.objects | ONT.receptacles) if ONT else frozenset()
BREAD, MICRO, COUNTER = (
    "Bread|+00.50|+00.95|+01.20",
    "Microwave|+01.00|+00.90|+01.00",
    "CounterTop|+00.40|+00.95|+01.30",
)


def _trajectory() -> Trajectory:
    """Listing 4.1: take the bread out of the microwave and place it on the counter top."""
    low = [
        ("MoveAhead", "", "", 0),
        ("OpenObject", MICRO, "", 1),
        ("PickupObject", BREAD, "", 1),
        ("CloseObject", MICRO, "", 1),
        ("RotateLeft", "", "", 2),
        ("PutObject", BREAD, COUNTER, 3),
    ]
    data = {
        "task_id": "t",
        "task_type": "pick_and_place_simple",
        "pddl_params": {
            "object_target": "Bread",
            "parent_target": "CounterTop",
            "mrecep_target": "",
            "toggle_target": "",
            "object_sliced": False,
        },
        "turk_annotations": {"anns": [{"task_desc": "Place heated bread on counter top", "high_descs": ["a", "b"]}]},
        "plan": {
            "high_pddl": [
                {
                    "high_idx": 0,
                    "discrete_action": {"action": "GotoLocation", "args": ["microwave"]},
                    "planner_action": {"action": "GotoLocation"},
                },
                {
                    "high_idx": 1,
                    "discrete_action": {"action": "PickupObject", "args": ["bread"]},
                    "planner_action": {
                        "action": "PickupObject",
                        "objectId": BREAD,
                        "coordinateReceptacleObjectId": ["Microwave", [4.0, 4.0, 4.0, 4.0, 3.6, 3.6]],
                    },
                },
                {
                    "high_idx": 2,
                    "discrete_action": {"action": "GotoLocation", "args": ["countertop"]},
                    "planner_action": {"action": "GotoLocation"},
                },
                {
                    "high_idx": 3,
                    "discrete_action": {"action": "PutObject", "args": ["bread", "countertop"]},
                    "planner_action": {"action": "PutObject", "objectId": BREAD, "receptacleObjectId": COUNTER},
                },
                {"high_idx": 4, "discrete_action": {"action": "NoOp", "args": []}, "planner_action": {"action": "End"}},
            ],
            "low_actions": [
                {
                    "high_idx": h,
                    "api_action": {
                        "action": a,
                        **({"objectId": o} if o else {}),
                        **({"receptacleObjectId": r} if r else {}),
                    },
                }
                for a, o, r, h in low
            ],
        },
        "scene": {
            "floor_plan": "FloorPlan1",
            "scene_num": 1,
            "object_poses": [],
            "dirty_and_empty": False,
            "init_action": {"x": 0.0, "y": 0.9, "z": 0.0, "rotation": 0, "horizon": 30},
        },
    }
    return Trajectory.parse(data, "listing-4.1")


@needs_alfred
def test_simple_methods_listing_4_2():
    steps = simple_methods(_trajectory(), CLASSES)
    pick = steps[1]
    assert (pick.m_name, pick.m_args) == ("PickupObject", ("Bread",))
    assert [(s.s_name, s.s_args) for s in pick.subtasks] == [
        ("OpenObject", ("Microwave",)),
        ("PickupObject", ("Bread",)),
        ("CloseObject", ("Microwave",)),
    ]
    assert [s.primitive for s in pick.subtasks] == ["open", "pickup", "close"]
    assert pick.subtasks[1].ids == (BREAD, MICRO)  # picked from where the plan says it lay
    assert steps[0].subtasks[0].s_name == "Navigate" and steps[-1].subtasks[0].primitive == "put"


@needs_alfred
def test_hierarchical_method_listing_4_3():
    (m,) = hierarchical_methods(_trajectory(), CLASSES, lambda s: name_method(s, CLASSES))
    j = m.to_json()
    assert j["m_name"] == "place" and j["m_args"] == ["Bread", "CounterTop"]
    assert [s["m_name"] for s in j["subtasks"]] == ["GotoLocation", "PickupObject", "GotoLocation", "PutObject"]
    assert j["subtasks"][0]["subtasks"] == [{"s_name": "Navigate", "s_args": ["Microwave"]}]


@needs_alfred
def test_sentence_variations_5_1_4():
    (m,) = hierarchical_methods(_trajectory(), CLASSES, lambda s: MethodName("put", ("Bread", "CounterTop")))
    assert sentence(m, "neither") == "put GotoLocation PickupObject GotoLocation PutObject"
    assert sentence(m, "no_arguments") == (
        "put GotoLocation Navigate PickupObject OpenObject PickupObject CloseObject "
        "GotoLocation Navigate PutObject PutObject"
    )
    assert sentence(m, "no_subtasks").startswith("put Bread CounterTop GotoLocation Microwave PickupObject Bread")
    assert sentence(m, "full").startswith("put Bread CounterTop GotoLocation Microwave Navigate Microwave")
    assert sentence(m, "relevant") == "PickupObject_A PutObject_A_B"
    with pytest.raises(ValueError):
        sentence(m, "poetry")


@needs_alfred
def test_parameterize_listings_4_4_to_4_6():
    (m,) = hierarchical_methods(_trajectory(), CLASSES, lambda s: MethodName("put", ("Bread", "CounterTop")))
    p = parameterize(m)
    # the object and the location become variables; where the bread lay is the `on` precondition
    assert [str(c) for c in p.calls] == [
        "GotoLocation(?loc1)",
        "PickupObject(?obj)",
        "GotoLocation(?parent)",
        "PutObject(?obj, ?parent)",
    ]
    assert p.preconditions == (("in", ("?obj", "?loc1")),)
    assert set(p.has) == {"?obj", "?parent", "?loc1"}


def _pm(*calls, pre=()):
    return ParamMethod(tuple(Call(t, tuple(a)) for t, *a in calls), pre, (), ())


def test_lcs_run():
    assert longest_common_run(list("xabcy"), list("zabcw")) == (1, 1, 3)
    assert longest_common_run(list("abc"), list("xyz"))[2] == 0


def test_merge_without_a_common_sequence_adds_a_recipe():
    a = _pm(("PickupObject", "?obj"), ("PutObject", "?obj", "?parent"))
    b = _pm(("ToggleObject", "?toggle"), ("HeatObject", "?obj"))
    g = generalize(0, "t", [a, a, b, b], base=a)
    assert [r.body for r in g.recipes] == [list(a.calls), list(b.calls)] and not g.commons


def test_merge_extracts_a_shared_sequence_into_a_common_method():
    a = _pm(
        ("GotoLocation", "?loc1"),
        ("PickupObject", "?obj"),
        ("GotoLocation", "?parent"),
        ("PutObject", "?obj", "?parent"),
    )
    b = _pm(
        ("GotoLocation", "?loc1"),
        ("PickupObject", "?obj"),
        ("GotoLocation", "?microwave"),
        ("HeatObject", "?obj"),
        ("GotoLocation", "?parent"),
        ("PutObject", "?obj", "?parent"),
    )
    g = generalize(0, "t", [a, a, b, b], base=a)
    assert len(g.commons) == 1
    body = g.commons["common0"]
    assert body == [Call("GotoLocation", ("?loc1",)), Call("PickupObject", ("?obj",))] or body == [
        Call("GotoLocation", ("?parent",)),
        Call("PutObject", ("?obj", "?parent")),
    ]
    ref = CommonRef("common0", g.common_params("common0"))
    assert all(ref in r.body for r in g.recipes)
    assert len(g.recipes) == 2


def test_merge_reuses_a_common_method_that_holds_the_sequence():
    g = GeneralMethod(0, "t")
    g.commons["common0"] = [Call("GotoLocation", ("?loc1",)), Call("PickupObject", ("?obj",))]
    new = [Call("GotoLocation", ("?loc1",)), Call("PickupObject", ("?obj",)), Call("ToggleObject", ("?toggle",))]
    stored = merge(g, new)
    assert stored == [CommonRef("common0", ("?loc1", "?obj")), Call("ToggleObject", ("?toggle",))]
    assert list(g.commons) == ["common0"]  # no new common method


def test_rare_methods_are_left_out():
    a = _pm(("PickupObject", "?obj"), ("PutObject", "?obj", "?parent"))
    odd = _pm(
        ("ToggleObject", "?toggle"),
    )
    g = generalize(0, "t", [a] * 50 + [odd], base=a, min_support=2)
    assert len(g.recipes) == 1 and g.recipes[0].support == 50


def test_a_step_already_done_is_skipped_with_its_effects_as_preconditions():
    """The demonstrations all start with an empty hand and shut appliances; the variant without
    its first primitive, for a start where that primitive's effects hold, comes from the
    schema's effects alone."""
    heat = Variant(
        "HeatObject",
        (("?o", "thing"), ("?microwave", "microwave"), ("?c2", "thing")),
        (("in", ("?microwave", "?c2")),),
        (("open", ("?microwave",)), ("put", ("?o", "?microwave", "?c2")), ("close", ("?microwave",))),
    )
    done = skip_achieved(heat)
    assert done.primitives == heat.primitives[1:]
    assert done.preconditions == (("in", ("?microwave", "?c2")), ("is-open", ("?microwave",)))
    pick = Variant(
        "PickupObject", (("?o", "thing"), ("?r", "thing")), (("in", ("?o", "?r")),), (("pickup", ("?o", "?r")),)
    )
    done = skip_achieved(pick)
    assert done.primitives == () and done.preconditions == (("holding", ("?o",)),) and done.params == (("?o", "thing"),)
    # closing makes nothing true: that it is done cannot be stated, so no variant
    shut = Variant("PickupObject", pick.params, pick.preconditions, (("close", ("?o",)), ("pickup", ("?o", "?r"))))
    assert skip_achieved(shut) is None
    # the close after the pickup names where it was picked from, which only the pickup tied down
    from_box = Variant("PickupObject", pick.params, pick.preconditions, (("pickup", ("?o", "?r")), ("close", ("?r",))))
    assert skip_achieved(from_box) is None
    assert with_done([pick, from_box, pick]) == [pick, from_box, pick, skip_achieved(pick)]


def test_a_recipe_for_a_start_with_the_object_in_hand():
    g = GeneralMethod(0, "t")
    g.commons["common0"] = [Call("GotoLocation", ("?loc1",)), Call("PickupObject", ("?obj",))]
    body = [
        CommonRef("common0", ("?loc1", "?obj")),
        Call("GotoLocation", ("?parent",)),
        Call("PutObject", ("?obj", "?parent")),
    ]
    g.recipes.append(Recipe("recipe0", body, (("in", ("?obj", "?loc1")),), (), (), 5))
    # sliced where it lies, not picked up: held, it has no recipe
    sliced = [Call("GotoLocation", ("?obj",)), Call("SliceObject", ("?obj",))]
    g.recipes.append(Recipe("recipe1", sliced, (("in", ("?obj", "?loc1")),), (), (), 3))
    (held,) = holding_recipes(g, ("obj", "parent"))
    assert held.name == "recipe0-holding0" and held.preconditions == (("holding", ("?obj",)),)
    # where it lay served only as where to go for the pickup: it becomes the object itself
    assert held.body[0] == CommonRef("common0", ("?obj", "?obj")) and held.body[1:] == body[1:]
    # a place a role names stays, only the precondition changes
    g.recipes[:] = [Recipe("recipe0", body, (("in", ("?obj", "?parent")),), (), (), 5)]
    (held,) = holding_recipes(g, ("obj", "parent"))
    assert held.body == body and held.preconditions == (("holding", ("?obj",)),)


def test_a_recipe_that_slices_the_object_where_it_lies_puts_it_down_first_when_it_is_in_hand():
    g = GeneralMethod(0, "t")
    g.commons["common0"] = [Call("GotoLocation", ("?loc1",)), Call("PickupObject", ("?knife",))]
    body = [
        CommonRef("common0", ("?loc1", "?knife")),
        Call("GotoLocation", ("?obj",)),
        Call("SliceObject", ("?obj",)),
        Call("PutObject", ("?knife", "?loc2")),
        Call("PickupObject", ("?slice",)),
    ]
    pre = (("in", ("?knife", "?loc1")), ("slice-of", ("?slice", "?obj")))
    g.recipes.append(Recipe("recipe0", body, pre, (), (), 5))
    # picked up first: holding_recipes has it, not this
    g.recipes.append(Recipe("recipe1", [Call("PickupObject", ("?obj",))], (), (), (), 3))
    # the object `in` somewhere at the start: it cannot be in hand
    g.recipes.append(Recipe("recipe2", body, (("in", ("?obj", "?loc3")), *pre), (), (), 3))
    (down,) = put_down_first(g, ("obj", "parent", "slice"))
    assert down.name == "recipe0-putdown" and down.preconditions == (("holding", ("?obj",)), *pre)
    assert down.body == [Call("GotoLocation", ("?put",)), Call("PutObject", ("?obj", "?put")), *body]
    assert put_down_first(g, ("parent",)) == []  # no goal object, no recipe for it in hand


def test_cluster_metrics_and_mapping():
    X = np.array([[0, 0], [0, 0.1], [5, 5], [5, 5.1]], dtype=float)
    labels = np.array([0, 0, 1, 1])
    truth = ["a", "a", "b", "a"]
    s = scores(X, labels, truth)
    assert s.clusters == 2 and s.purity == 0.75 and purity(truth, labels) == 0.75
    assert s.silhouette > 0.9 and 0 <= s.ari <= 1
    m = cluster_task_types(labels, truth)
    assert m[0]["task_type"] == "a" and m[1]["counts"] == {"b": 1, "a": 1}


def test_nl2fl_post_processing():
    assert formalize({"Action": "place", "Object": "spatula", "Into": "the sink"}) == "place spatula sink"
    assert repair_json("```json {'Action': 'pick up', Object: 'knife',} ```") == {
        "Action": "pick up",
        "Object": "knife",
    }
    assert (
        repair_json("Action: pick up\nObject: yellow-handled knife\nFrom: the wall")["Object"] == "yellow-handled knife"
    )


@needs_alfred
def test_nl2fl_argument_check():
    m = nl_parameterize({"Action": "place", "Object": "spatula", "Into": "the counter top"}, CLASSES)
    assert m == MethodName("place", ("Spatula", "CounterTop"))
    nav = nl_parameterize(
        {"Action": "turn", "Direction": "left", "Preposition": "face", "Landmark": "dresser"}, CLASSES
    )
    assert nav == MethodName("GotoLocation", ("Dresser",))
    assert nl_parameterize({"Action": "put", "Object": "the apples", "Into": "fridge"}, CLASSES).m_args == (
        "Apple",
        "Fridge",
    )
