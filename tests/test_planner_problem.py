"""Problem generation for each task type from real scenes (the simulator's oracle)."""

from __future__ import annotations

import pytest

from htnlift.common.alfred import TASK_TYPES, load_ontology
from htnlift.common.alfred.hddl import NONE, ROLES
from htnlift.common.goal import FormalGoal
from htnlift.planner.problem import DomainInfo, ProblemError, build_problem
from htnlift.sim.oracle import Oracle

from .alfred import ALFRED_ROOT, first_of, needs_alfred, world_of

pytestmark = needs_alfred
ONT = load_ontology(ALFRED_ROOT)
ALL_ROLES = DomainInfo(
    "all", "", ROLES, frozenset({"Microwave", "Fridge", "SinkBasin", "Faucet", "Knife", "ButterKnife"})
)


def _problem(traj, **kw):
    w = world_of(traj)
    scene = Oracle(w, FormalGoal.from_trajectory(traj)).scene_description()
    return build_problem(FormalGoal.from_trajectory(traj), scene, kw.get("domain", ALL_ROLES), ONT), scene


def _facts(ir, pred):
    return [a for p, a in ir.init if p == pred]


@pytest.mark.parametrize("task_type", TASK_TYPES)
def test_problem_for_each_task_type(task_type):
    traj = first_of(task_type)
    ir, scene = _problem(traj)
    p = traj.pddl_params
    by_name = dict(ir.objects)
    obj = ir.bindings["obj"]
    assert ir.names[obj] and next(o for o in scene.objects if o.id == ir.names[obj]).object_class == p.object_target
    assert len(ir.objects) < 40  # only what the goal can involve
    assert ("at", ("start",)) in ir.init and (("hand-empty", ()) in ir.init)
    goals = dict((pred, args) for pred, args in ir.goals)
    placed = ir.bindings.get("slice", obj)
    if task_type == "look_at_obj_in_light":
        assert goals["holding"] == (placed,) and goals["is-on"] == (ir.bindings["toggle"],)
    elif task_type == "pick_and_place_with_movable_recep":
        assert (("in", (placed, ir.bindings["mrecep"])) in ir.goals) and (
            ("in", (ir.bindings["mrecep"], ir.bindings["parent"])) in ir.goals
        )
    else:
        assert ("in", (placed, ir.bindings["parent"])) in ir.goals
    change = {
        "pick_clean_then_place_in_recep": "is-clean",
        "pick_heat_then_place_in_recep": "is-hot",
        "pick_cool_then_place_in_recep": "is-cold",
    }.get(task_type)
    if change:
        assert goals[change] == (placed,)
    if task_type == "pick_two_obj_and_place" and not p.object_sliced:
        assert ir.bindings["obj2"] != obj and ("in", (ir.bindings["obj2"], ir.bindings["parent"])) in ir.goals
    # every role is bound: to an instance, a slice placeholder, or `none`
    assert ir.task[0] == "solve" and len(ir.task[1]) == len(ROLES) and all(a in by_name for a in ir.task[1])
    # the target's receptacle is in the problem, with the `in` fact
    parent_name = next(a[1] for a in _facts(ir, "in") if a[0] == obj)
    assert parent_name in by_name
    # receptacles accept only what the ontology says
    cls_of = {o.id: o.object_class for o in scene.objects}

    def cls(name):
        sid = ir.names[name]
        return cls_of.get(sid) or sid.rsplit("|", 1)[-1]  # slice placeholders end in their class

    accepts = _facts(ir, "accepts")
    assert accepts and all(ONT.accepts(cls(r), cls(o)) for r, o in accepts)


def test_sliced_goal_gets_placeholders():
    traj = first_of("pick_two_obj_and_place", lambda t: t.pddl_params.object_sliced)
    ir, _ = _problem(traj)
    s1, s2 = ir.bindings["slice"], ir.bindings["slice2"]
    whole = ir.bindings["obj"]
    assert ("slice-of", (s1, whole)) in ir.init and ("slice-of", (s2, whole)) in ir.init
    assert ("is-sliced", (whole,)) in ir.goals and ("in", (s2, ir.bindings["parent"])) in ir.goals
    assert ir.names[s1].endswith("Sliced") and ir.task[1][ROLES.index("obj2")] == NONE


def test_tools_of_the_domain_are_included():
    traj = first_of("pick_heat_then_place_in_recep", lambda t: not t.pddl_params.object_sliced)
    ir, scene = _problem(traj, domain=DomainInfo("d", "", ("obj", "parent"), frozenset({"Microwave"})))
    assert _facts(ir, "heater") and ir.task[1] == (ir.bindings["obj"], ir.bindings["parent"])
    ir2, _ = _problem(traj, domain=DomainInfo("d", "", ("obj", "parent"), frozenset()))
    assert not _facts(ir2, "heater") and len(ir2.objects) < len(ir.objects)


def test_a_receptacle_takes_what_the_demonstrations_put_in_it_beyond_the_lists():
    """The ontology's lists (made for sampling goals) have no butter knife in a fridge; the
    demonstrations put one there after slicing, and a problem given that pair says so."""
    traj = first_of("pick_clean_then_place_in_recep", lambda t: t.pddl_params.object_sliced)
    w = world_of(traj)
    scene = Oracle(w, FormalGoal.from_trajectory(traj)).scene_description()
    goal = FormalGoal.from_trajectory(traj)
    names = lambda ir: {n: ir.names[n] for n, _t in ir.objects}  # noqa: E731
    cls_of = {o.id: o.object_class for o in scene.objects}

    def knife_in_fridge(ir) -> bool:
        c = {n: cls_of.get(sid, "") for n, sid in names(ir).items()}
        return any(c[r] == "Fridge" and c[o] == "ButterKnife" for r, o in _facts(ir, "accepts"))

    assert not ONT.accepts("Fridge", "ButterKnife")
    assert not knife_in_fridge(build_problem(goal, scene, ALL_ROLES, ONT))
    assert knife_in_fridge(build_problem(goal, scene, ALL_ROLES, ONT, accepts=frozenset({("ButterKnife", "Fridge")})))


def test_a_manifest_whose_accepts_are_not_class_pairs_is_refused(tmp_path):
    import json

    from htnlift.common.domain_store import MANIFEST, DomainStoreError, resolve, write_version

    files = {"a.hddl": "(define (domain a))"}
    v = write_version(
        tmp_path / "s", files, {"domains": {"t": {"files": ["a.hddl"]}}, "accepts": [["Knife", "Fridge"]]}
    )
    assert resolve(v.directory).accepts == frozenset({("Knife", "Fridge")})
    manifest = json.loads((v.directory / MANIFEST).read_text())
    for bad in (
        {"Knife": "Fridge"},
        [["Knife"]],
        [["Knife", "../etc"]],
        [["Knife", 3]],
        [["Knife", "Fridge"]] * 10_001,
    ):
        (v.directory / MANIFEST).write_text(json.dumps(manifest | {"accepts": bad}))
        with pytest.raises(DomainStoreError, match="accepts"):
            resolve(v.directory)


def test_missing_classes_are_unsolvable_not_crashes():
    traj = first_of("pick_and_place_simple")
    w = world_of(traj)
    scene = Oracle(w, FormalGoal.from_trajectory(traj)).scene_description()
    goal = FormalGoal.from_trajectory(traj).to_proto()  # a proto, to edit its fields
    goal.parent = "Bathtub"
    with pytest.raises(ProblemError, match="no Bathtub"):
        build_problem(goal, scene, ALL_ROLES, ONT)
    goal.parent, goal.object = traj.pddl_params.parent_target, "Unicorn"
    with pytest.raises(ProblemError, match="0 Unicorn"):
        build_problem(goal, scene, ALL_ROLES, ONT)


def test_hddl_text_round_trips_through_the_reader(tmp_path):
    from unified_planning.io import PDDLReader

    from .planner_domains import write_domains

    d = write_domains(tmp_path / "v1", ONT)
    traj = first_of("pick_and_place_simple")
    ir, _ = _problem(traj, domain=DomainInfo("hand_simple", "", ("obj", "parent"), frozenset()))
    (tmp_path / "p.hddl").write_text(ir.to_hddl("hand_simple"))
    problem = PDDLReader().parse_problem(str(d / "pick_and_place_simple.hddl"), str(tmp_path / "p.hddl"))
    assert len(list(problem.all_objects)) == len(ir.objects) and len(problem.goals) == len(ir.goals)
