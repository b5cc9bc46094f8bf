"""HDDL problems from a formal goal and a scene.

Only the objects a goal can involve enter the problem: one instance per role (the target,
the receptacle, ...), the receptacles those are in, instances of the tool classes the domain's
methods name (sink basins, faucets, microwaves, fridges, knives), and a slice placeholder per
target when the goal wants it sliced. Instances are chosen nearest-first; `choice` walks the
alternatives when a choice turns out unsolvable. Problems are built as a small intermediate
form (facts), turned into HDDL text for PANDA or into unified-planning objects for Aries.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

from ..common.alfred import Ontology
from ..common.alfred.hddl import BASINS, COOLERS, FAUCETS, HEATERS, KNIVES, NONE, TOP_TASK, hddl_name, type_of
from ..common.contracts import Pose, Scene, SceneObject
from ..common.goal import FormalGoal

START = "start"
FLOOR = "floor"  # where an object in no receptacle lies: GotoLocation(floor) is the object itself
SLICED_SUFFIX = "Sliced"
ORIGIN = Pose(0.0, 0.0, 0.0, 0.0, 0.0)  # where a scene that gives no agent has it (the wire's default)


class ProblemError(ValueError):
    """The scene cannot support the goal (e.g. no object of the target class): unsolvable."""


@dataclass(frozen=True)
class DomainInfo:
    """What the problem builder needs of a domain: its top task's roles, its tool classes."""

    name: str
    task_type: str
    roles: tuple[str, ...]
    tool_classes: frozenset[str]


@dataclass
class ProblemIR:
    objects: list[tuple[str, str]] = field(default_factory=list)  # (name, type)
    init: list[tuple[str, tuple[str, ...]]] = field(default_factory=list)
    goals: list[tuple[str, tuple[str, ...]]] = field(default_factory=list)
    task: tuple[str, tuple[str, ...]] = (TOP_TASK, ())
    names: dict[str, str] = field(default_factory=dict)  # HDDL name -> scene id (slices: "<whole id>|<Class>Sliced")
    bindings: dict[str, str] = field(default_factory=dict)  # role -> HDDL name

    def to_hddl(self, domain_name: str, problem_name: str = "p") -> str:
        objs = "\n    ".join(f"{n} - {t}" for n, t in self.objects)
        fact = lambda p, a: f"({p}{''.join(' ' + x for x in a)})"
        init = "\n    ".join(fact(p, a) for p, a in self.init)
        goals = " ".join(fact(p, a) for p, a in self.goals)
        name, args = self.task
        return (
            f"(define (problem {problem_name}) (:domain {hddl_name(domain_name)})\n"
            f"  (:objects\n    {objs})\n"
            f"  (:htn :parameters () :ordered-subtasks (and ({name}{''.join(' ' + a for a in args)})))\n"
            f"  (:init\n    {init})\n"
            f"  (:goal (and {goals}))\n)\n"
        )


def _dist(a: SceneObject, b: SceneObject | Pose) -> float:
    return math.dist((a.x, a.z), (b.x, b.z))


def _closed_in(obj: SceneObject, by_id: dict[str, SceneObject], ontology: Ontology) -> bool:
    p = by_id.get(obj.parent_id)
    return p is not None and p.object_class in ontology.openable and not p.is_open


def build_problem(
    goal: FormalGoal,
    scene: Scene,
    domain: DomainInfo,
    ontology: Ontology,
    choice: int = 0,
    extra_objects: int = 0,
    accepts: frozenset[tuple[str, str]] = frozenset(),
) -> ProblemIR:
    """The `choice`-th most plausible binding of roles to instances (0 = nearest first).
    extra_objects: that many more scene objects, unrelated to the goal (for benchmarks).
    accepts: (object class, receptacle class) pairs a receptacle takes beyond the ontology's
    lists (the domain version's, from its demonstrations)."""
    objs = list(scene.objects)
    by_id = {o.id: o for o in objs}
    agent = scene.agent if scene.agent is not None else ORIGIN
    holding = by_id.get(scene.holding_id)

    def ranked(cls: str, near: SceneObject | Pose) -> list[SceneObject]:
        cands = [o for o in objs if o.object_class == cls]
        # what is in hand first (a re-plan from the hand is about it), then what is not shut away, nearest first
        return sorted(
            cands,
            key=lambda o: (o is not holding, _closed_in(o, by_id, ontology), _dist(o, near), o.id),
        )

    def need(cls: str, role: str) -> None:
        if not cls:
            raise ProblemError(f"the goal gives no class for role {role}")

    need(goal.object, "obj")
    targets = ranked(goal.object, agent)
    two = goal.task_type == "pick_two_obj_and_place"
    wanted = 2 if two and not goal.sliced else 1  # two slices come from one whole
    if len(targets) < wanted:
        raise ProblemError(f"the scene has {len(targets)} {goal.object}, the goal needs {wanted}")
    anchor = targets[0]
    options: dict[str, list[SceneObject]] = {}
    for role, cls in (("parent", goal.parent), ("mrecep", goal.mrecep), ("toggle", goal.toggle)):
        if cls:
            options[role] = ranked(cls, anchor)[:2]
            if not options[role]:
                raise ProblemError(f"no {cls} in the scene (role {role})")
    obj_choices = [tuple(targets[:wanted])] + ([tuple(targets[1 : 1 + wanted])] if len(targets) > wanted else [])
    keys = list(options)
    combos = sorted(itertools.product(range(len(obj_choices)), *[range(len(options[k])) for k in keys]), key=sum)
    if choice >= len(combos):
        raise ProblemError("no binding of roles to instances is left to try")
    pick = combos[choice]
    chosen = {"obj": obj_choices[pick[0]][0]}
    if wanted == 2:
        chosen["obj2"] = obj_choices[pick[0]][1]
    for k, i in zip(keys, pick[1:]):
        chosen[k] = options[k][i]
    return _facts(goal, domain, ontology, chosen, by_id, objs, holding, extra_objects, accepts)


def _facts(
    goal: FormalGoal,
    domain: DomainInfo,
    ontology: Ontology,
    chosen: dict[str, SceneObject],
    by_id: dict[str, SceneObject],
    objs: list[SceneObject],
    holding: SceneObject | None,
    extra_objects: int = 0,
    accepts: frozenset[tuple[str, str]] = frozenset(),
) -> ProblemIR:
    """The problem of the chosen binding: its objects, initial state, goal and top task."""
    ir = ProblemIR()
    include = _included(domain, chosen, by_id, objs, holding, extra_objects)
    name_of = _name_objects(ir, include)
    slices = _slice_placeholders(ir, goal, chosen["obj"], name_of)
    fact = ir.init.append
    fact(("at", (START,)))
    fact(("holding", (name_of[holding.id],)) if holding is not None else ("hand-empty", ()))
    items = _object_facts(ir, ontology, include, name_of, holding)
    items += [(s, chosen["obj"].object_class + SLICED_SUFFIX) for s in slices.values()]
    _accepts_facts(ir, ontology, include, name_of, items, accepts)
    _faucet_facts(ir, include, name_of)
    bind = {r: name_of[o.id] for r, o in chosen.items()}
    bind.update(slices)
    ir.bindings = bind
    _goal_facts(ir, goal, bind, slices)
    ir.task = (TOP_TASK, tuple(bind.get(r, NONE) for r in domain.roles))
    return ir


def _included(
    domain: DomainInfo,
    chosen: dict[str, SceneObject],
    by_id: dict[str, SceneObject],
    objs: list[SceneObject],
    holding: SceneObject | None,
    extra_objects: int,
) -> dict[str, SceneObject]:
    """The objects the problem has, by id, in the order they enter: the chosen ones, what is in
    hand, the two nearest of each tool class, extra_objects more nearest the target, each with
    the receptacles it is in."""
    include: dict[str, SceneObject] = {}

    def add(o: SceneObject | None) -> None:
        while o is not None and o.id not in include:
            include[o.id] = o
            o = by_id.get(o.parent_id)

    for o in chosen.values():
        add(o)
    if holding is not None:
        add(holding)
    anchor = chosen["obj"]
    for cls in sorted(domain.tool_classes):
        for o in sorted((x for x in objs if x.object_class == cls), key=lambda x: (_dist(x, anchor), x.id))[:2]:
            add(o)
    for o in sorted((x for x in objs if x.id not in include), key=lambda x: (_dist(x, anchor), x.id))[:extra_objects]:
        add(o)
    return include


def _name_objects(ir: ProblemIR, include: dict[str, SceneObject]) -> dict[str, str]:
    """The HDDL objects: one name per included object (its class and a count), then the
    constants start, none and floor. Returns scene id -> HDDL name."""
    counters: dict[str, int] = {}
    name_of: dict[str, str] = {}
    for oid, o in include.items():
        base = hddl_name(o.object_class)
        counters[base] = counters.get(base, 0) + 1
        name = f"{base}_{counters[base]}"
        name_of[oid] = name
        ir.objects.append((name, type_of(o.object_class)))
        ir.names[name] = oid
    for constant in (START, NONE, FLOOR):
        ir.objects.append((constant, "thing"))
        ir.names[constant] = ""
    return name_of


def _slice_placeholders(ir: ProblemIR, goal: FormalGoal, whole: SceneObject, name_of: dict[str, str]) -> dict[str, str]:
    """When the goal wants the target sliced, a placeholder object per slice role (two for a
    pick-two goal), each a pickupable slice of the whole. Returns role -> HDDL name."""
    slices: dict[str, str] = {}
    if not goal.sliced:
        return slices
    scls = whole.object_class + SLICED_SUFFIX
    for role in ("slice", "slice2") if goal.task_type == "pick_two_obj_and_place" else ("slice",):
        sname = f"{name_of[whole.id]}_{role}"
        ir.objects.append((sname, type_of(scls)))
        ir.names[sname] = f"{whole.id}|{scls}"
        slices[role] = sname
        ir.init.append(("slice-of", (sname, name_of[whole.id])))
        ir.init.append(("pickupable", (sname,)))
    return slices


def _object_facts(
    ir: ProblemIR,
    ontology: Ontology,
    include: dict[str, SceneObject],
    name_of: dict[str, str],
    holding: SceneObject | None,
) -> list[tuple[str, str]]:
    """Each object's facts: where it is (but what is in hand), its affordances and state.
    Returns the (HDDL name, class) of the pickupable ones."""
    fact = ir.init.append
    items = []
    for oid, o in include.items():
        n, c = name_of[oid], o.object_class
        if o is not holding:
            fact(("in", (n, name_of.get(o.parent_id, FLOOR))))
        if c in ontology.pickupable:
            fact(("pickupable", (n,)))
            items.append((n, c))
        if c in ontology.openable:
            fact(("openable", (n,)))
            if o.is_open:
                fact(("is-open", (n,)))
        if ontology.toggleable(c):
            fact(("toggleable", (n,)))
            if o.is_on:
                fact(("is-on", (n,)))
        if ontology.can("Sliceable", c):
            fact(("sliceable", (n,)))
        if c in KNIVES:
            fact(("is-knife", (n,)))
        if c in HEATERS:
            fact(("heater", (n,)))
        if c in COOLERS:
            fact(("cooler", (n,)))
        if c in BASINS:
            fact(("basin", (n,)))
    return items


def _accepts_facts(
    ir: ProblemIR,
    ontology: Ontology,
    include: dict[str, SceneObject],
    name_of: dict[str, str],
    items: list[tuple[str, str]],
    accepts: frozenset[tuple[str, str]],
) -> None:
    """Which receptacle takes which item: the ontology's lists and the domain version's pairs."""
    for oid, r in include.items():
        if r.object_class not in ontology.receptacles:
            continue
        for n, c in items:
            if n != name_of[oid] and (ontology.accepts(r.object_class, c) or (c, r.object_class) in accepts):
                ir.init.append(("accepts", (name_of[oid], n)))


def _faucet_facts(ir: ProblemIR, include: dict[str, SceneObject], name_of: dict[str, str]) -> None:
    """Each faucet serves the nearest sink basin."""
    basins = [o for o in include.values() if o.object_class in BASINS]
    for f in (o for o in include.values() if o.object_class in FAUCETS):
        if basins:
            ir.init.append(("faucet-of", (name_of[f.id], name_of[min(basins, key=lambda b: (_dist(f, b), b.id)).id])))


def _goal_facts(ir: ProblemIR, goal: FormalGoal, bind: dict[str, str], slices: dict[str, str]) -> None:
    """The goal conditions of the task type, on the bound roles (a slice for a sliced target)."""
    placed = slices.get("slice", bind["obj"])
    t = goal.task_type
    goals = ir.goals.append
    if goal.sliced:
        goals(("is-sliced", (bind["obj"],)))
    if t == "pick_two_obj_and_place":
        goals(("in", (placed, bind["parent"])))
        goals(("in", (slices.get("slice2", bind.get("obj2", "")), bind["parent"])))
    elif t == "look_at_obj_in_light":
        goals(("holding", (placed,)))
        goals(("is-on", (bind["toggle"],)))
    elif t == "pick_and_place_with_movable_recep":
        goals(("in", (placed, bind["mrecep"])))
        goals(("in", (bind["mrecep"], bind["parent"])))
    else:
        goals(("in", (placed, bind["parent"])))
        change = {
            "pick_clean_then_place_in_recep": "is-clean",
            "pick_heat_then_place_in_recep": "is-hot",
            "pick_cool_then_place_in_recep": "is-cold",
        }.get(t)
        if change:
            goals((change, (placed,)))
