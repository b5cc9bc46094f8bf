"""Generalized methods as HDDL domains (dissertation 4.7.3). The primitive actions, predicates
and compound tasks come from the shared schema (services/common/alfred/hddl.py); the methods
of the compound tasks (the simple methods) are learned as the distinct primitive sequences the
demonstrations show for each high-level action, with the relations among their arguments as
method preconditions; the recipes and common methods come from generalization."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, replace

from ..common.alfred import class_of
from ..common.alfred.hddl import (
    BASINS,
    COMPOUND_TASKS,
    COOLERS,
    FAUCETS,
    HEATERS,
    ROLES,
    TOP_TASK,
    domain_text,
    hddl_name,
    primitive_effects,
    type_of,
)
from ..common.alfred.ids import same_object
from .construct import SimpleMethod
from .generalize import CommonRef, GeneralMethod, Recipe
from .parameterize import Call

MIN_VARIANT_SUPPORT = 20  # a variant seen fewer times is noise; rare but real ones (slices) are seen more
MAX_VARIANTS = 12
EFFECTS = primitive_effects()


@dataclass(frozen=True)
class Variant:
    task: str
    params: tuple[tuple[str, str], ...]  # (variable, type)
    preconditions: tuple[tuple[str, tuple[str, ...]], ...]
    primitives: tuple[tuple[str, tuple[str, ...]], ...]


def _container_of(oid: str) -> str:
    """A stand-in id for 'what oid is in', which no real id can equal."""
    return "container-of:" + oid.replace("|", "/")


def _variant(step: SimpleMethod) -> Variant | None:
    task = step.m_name
    if task == "GotoLocation" or task not in COMPOUND_TASKS:
        return None
    names: list[tuple[str, str]] = []  # (id, variable)
    params: dict[str, str] = {}
    pre: list[tuple[str, tuple[str, ...]]] = []
    head = [a.split()[0] for a in COMPOUND_TASKS[task]]  # ?o, ?r, ?t

    def bind(oid: str, var: str, typ: str = "thing") -> str:
        for known, v in names:
            if same_object(known, oid):
                return v
        names.append((oid, var))
        params.setdefault(var, typ)
        return var

    for i, var in enumerate(head):
        if i < len(step.ids) and step.ids[i]:
            bind(step.ids[i], var)
    if task in ("CleanObject", "HeatObject", "CoolObject") and len(step.ids) > 1 and step.ids[1]:
        cls = class_of(step.ids[1])
        bind(step.ids[1], f"?{hddl_name(cls)}", type_of(cls))
    prims = []
    for s in step.subtasks:
        args = []
        for k, oid in enumerate(s.ids):
            if not oid:
                if s.primitive == "pickup" and k == 1:  # where it lay is unknown: any container
                    args.append(bind(_container_of(step.ids[0]), "?r"))
                    continue
                if s.primitive == "slice" and k == 1:  # where the whole lies is unknown: any container,
                    # named as a known one would be, so the two make one variant
                    args.append(bind(_container_of(s.ids[0]), f"?x{len(params)}"))
                    continue
                if s.primitive == "pickup-slice" and k == 2:  # where its whole was sliced is unknown
                    args.append(bind(_container_of(s.ids[1]), f"?x{len(params)}"))
                    continue
                return None
            v = next((v for known, v in names if same_object(known, oid)), None)
            if v is None:
                cls = class_of(oid)
                if s.primitive == "slice" and k == 2:
                    v = bind(oid, "?k")
                    pre.append(("holding", (v,)))
                elif s.primitive == "pickup-slice" and k == 1:
                    v = bind(oid, "?w")
                    pre.append(("slice-of", (args[0], v)))
                elif cls in FAUCETS:
                    v = bind(oid, "?faucet", type_of(cls))
                elif cls in BASINS | HEATERS | COOLERS:
                    v = bind(oid, f"?{hddl_name(cls)}", type_of(cls))
                else:
                    v = bind(oid, f"?x{len(params)}")
            args.append(v)
        # a relation is a precondition only when no earlier primitive of this variant makes it
        # (after `put ?o ?m`, picking ?o up from ?m needs nothing at the method's start)
        made = {("in", a[:2]) for p, a in prims if p == "put"} | {
            ("pieces-in", (a[0], a[1])) for p, a in prims if p == "slice"
        }
        if s.primitive in ("pickup", "slice") and ("in", (args[0], args[1])) not in made:
            pre.append(("in", (args[0], args[1])))
        elif s.primitive == "pickup-slice" and ("pieces-in", (args[1], args[2])) not in made:
            pre.append(("pieces-in", (args[1], args[2])))
        if s.primitive == "put":  # the receptacle's own container, bound from the state
            c = bind(_container_of(s.ids[1]), f"?c{len(params)}")
            pre.append(("in", (args[1], c)))
            args.append(c)
        prims.append((s.primitive, tuple(args)))
    if not prims:
        return None
    return Variant(task, tuple(params.items()), tuple(dict.fromkeys(pre)), tuple(prims))


def learn_variants(steps: list[SimpleMethod]) -> dict[str, list[tuple[Variant, int]]]:
    """The most frequent distinct primitive sequences of each compound task, with support."""
    counts: dict[str, Counter] = {}
    for step in steps:
        v = _variant(step)
        if v is not None:
            counts.setdefault(v.task, Counter())[v] += 1
    out = {}
    for t, c in sorted(counts.items()):
        ranked = sorted(c.items(), key=lambda vc: (-vc[1], str(vc[0].primitives)))
        out[t] = [vc for vc in ranked if vc[1] >= MIN_VARIANT_SUPPORT][:MAX_VARIANTS] or ranked[:1]
    return out


def skip_achieved(v: Variant) -> Variant | None:
    """The variant for a start where its first primitive's effects already hold (an appliance
    already open, a lamp already on, the object already in hand): the same primitives without
    the first, with those effects as preconditions in place of what it consumed. None when the
    first primitive makes nothing true (a close, a toggle-off: their being done cannot be
    stated as a positive fact), or when a later primitive names what only the first tied down."""
    first, args = v.primitives[0]
    adds, deletes = EFFECTS[first].bound(args)
    if not adds:
        return None
    rest = v.primitives[1:]
    head = [a.split()[0] for a in COMPOUND_TASKS[v.task]]
    used = set(head) | {a for _p, xs in rest for a in xs}
    pre = [f for f in v.preconditions if f not in deletes and set(f[1]) <= used]
    pre += [f for f in adds if f not in pre]
    bound = set(head) | {a for _p, xs in pre for a in xs}
    if not {a for _p, xs in rest for a in xs} <= bound:
        return None  # a later step names what only the skipped one tied down (where it was picked from)
    params = tuple((x, t) for x, t in v.params if x in bound)
    return Variant(v.task, params, tuple(pre), rest)


def with_done(variants: list[Variant]) -> list[Variant]:
    """Each task's learned variants followed by their skip_achieved forms (deduplicated): the
    demonstrations all start with the hand empty and appliances shut, so without these a start
    where a step's work is already done has no decomposition."""
    out = list(variants)
    for v in variants:
        d = skip_achieved(v)
        if d is not None and all((d.preconditions, d.primitives) != (o.preconditions, o.primitives) for o in out):
            out.append(d)
    return out


def expand(body, commons: GeneralMethod) -> list[Call]:
    """A recipe body's compound-task calls with its common methods inlined."""
    out: list[Call] = []
    for t in body:
        if isinstance(t, CommonRef):
            sub = dict(zip(commons.common_params(t.name), t.args))
            out += [
                Call(c.task, tuple(sub.get(a, a) for a in c.args)) for c in expand(commons.commons[t.name], commons)
            ]
        else:
            out.append(t)
    return out


def holding_recipes(general: GeneralMethod, roles: tuple[str, ...]) -> list[Recipe]:
    """For each recipe and each object whose first use in it (beyond going to it) is picking it
    up from where the recipe's `in` precondition has it, the same recipe for a start with that
    object already in hand: `(holding ?x)` in place of `(in ?x ?loc)`. When ?loc served only as
    where to go for the pickup, it becomes ?x itself (going to what is held is going nowhere)
    rather than a free variable the planner would ground over every object."""
    out: list[Recipe] = []
    role_vars = {f"?{r}" for r in roles}
    for r in general.recipes:
        calls = expand(r.body, general)
        for k, (pred, (x, loc)) in enumerate((p, a) for p, a in r.preconditions if p == "in" and len(a) == 2):
            first = next((c for c in calls if x in c.args and c.task != "GotoLocation"), None)
            if first is None or first != Call("PickupObject", (x,)):
                continue
            pre = [f for f in r.preconditions if f != (pred, (x, loc))] + [("holding", (x,))]
            only_goto = all(c.task == "GotoLocation" for c in calls if loc in c.args)
            free = loc not in role_vars and not any(loc in a for _p, a in pre)
            body = r.body
            if only_goto and free:
                body = [replace(t, args=tuple(x if a == loc else a for a in t.args)) for t in r.body]
            out.append(Recipe(f"{r.name}-holding{k}", body, tuple(pre), r.types, r.has, r.support))
    return out


PUT_VAR = "?put"


def put_down_first(general: GeneralMethod, roles: tuple[str, ...]) -> list[Recipe]:
    """For each recipe that begins by picking up something other than the goal's object, which it
    then works on where it lies (a knife first, then the apple sliced on its counter), the same
    recipe for a start with that object in hand: go anywhere that takes it and put it down first,
    as the demonstrations free the hand (the knife put down after slicing). holding_recipes covers
    the recipes whose first use of the object is picking it up; one with the object `in`
    somewhere as a precondition cannot start with it in hand, so it has none."""
    if "obj" not in roles:
        return []
    obj = "?obj"
    out: list[Recipe] = []
    for r in general.recipes:
        calls = [c for c in expand(r.body, general) if c.task != "GotoLocation"]
        if not calls or calls[0].task != "PickupObject" or obj in calls[0].args:
            continue
        first_use = next((c for c in calls if obj in c.args), None)
        if first_use is None or first_use.task == "PickupObject":
            continue
        if any(p == "in" and a[:1] == (obj,) for p, a in r.preconditions):
            continue
        if any(PUT_VAR in t.args for t in r.body) or any(PUT_VAR in a for _p, a in r.preconditions):
            continue  # (no learned variable is named so; kept from capture all the same)
        body = [Call("GotoLocation", (PUT_VAR,)), Call("PutObject", (obj, PUT_VAR)), *r.body]
        pre = (("holding", (obj,)), *r.preconditions)
        out.append(Recipe(f"{r.name}-putdown", body, pre, r.types, r.has, r.support))
    return out


def _fact(pred: str, args: tuple[str, ...]) -> str:
    return f"({pred}{''.join(' ' + a for a in args)})"


def _method(
    name: str,
    params: list[tuple[str, str]],
    task: str,
    task_args: tuple[str, ...],
    pre: tuple[tuple[str, tuple[str, ...]], ...],
    subtasks: list[str],
) -> str:
    ps = " ".join(f"{v} - {t}" for v, t in params)
    cond = f"\n    :precondition (and {' '.join(_fact(p, a) for p, a in pre)})" if pre else ""
    subs = " ".join(subtasks)
    return (
        f"  (:method {name}\n    :parameters ({ps})\n    :task ({task}{''.join(' ' + a for a in task_args)})"
        f"{cond}\n    :ordered-subtasks (and {subs}))"
    )


def _call(t) -> str:
    if isinstance(t, CommonRef):
        return _fact(t.name, t.args)
    return _fact(hddl_name(t.task), t.args)


def domain(
    general: GeneralMethod, variants: dict[str, list[tuple[Variant, int]]], classes: list[str], name: str
) -> tuple[str, tuple[str, ...]]:
    """(HDDL text, roles of its top task) of one cluster's generalized method."""
    used = (
        {a for r in general.recipes for t in r.body for a in t.args}
        | {a for b in general.commons.values() for t in b for a in t.args}
        | {a for r in general.recipes for _p, args in r.preconditions for a in args}
    )
    roles = tuple(r for r in ROLES if f"?{r}" in used)
    role_vars = [f"?{r}" for r in roles]
    tasks = [f"  (:task {TOP_TASK} :parameters ({' '.join(f'{v} - thing' for v in role_vars)}))"]
    tasks += [f"  (:task {hddl_name(t)} :parameters ({' '.join(p)}))" for t, p in COMPOUND_TASKS.items()]
    for cname in general.commons:
        tasks.append(
            f"  (:task {cname} :parameters ({' '.join(f'{v} - thing' for v in general.common_params(cname))}))"
        )
    methods = [
        _method(
            "goto",
            [("?from", "thing"), ("?to", "thing")],
            "gotolocation",
            ("?to",),
            (("at", ("?from",)),),
            ["(navigate ?from ?to)"],
        ),
        _method(
            "goto-into",
            [("?from", "thing"), ("?to", "thing"), ("?c", "thing")],
            "gotolocation",
            ("?to",),
            (("at", ("?from",)), ("in", ("?to", "?c")), ("openable", ("?c",))),
            ["(navigate-into ?from ?to ?c)"],
        ),
    ]
    for task, vs in variants.items():
        learned = [v for v, _support in vs]
        for k, v in enumerate(with_done(learned)):
            methods.append(
                _method(
                    f"{hddl_name(task)}-v{k}" if k < len(learned) else f"{hddl_name(task)}-done{k - len(learned)}",
                    list(v.params),
                    hddl_name(task),
                    tuple(a.split()[0] for a in COMPOUND_TASKS[task]),
                    v.preconditions,
                    [_fact(p, a) for p, a in v.primitives],
                )
            )
    for cname, body in general.commons.items():
        params = [(v, "thing") for v in general.common_params(cname)]
        methods.append(_method(f"{cname}-m", params, cname, tuple(v for v, _t in params), (), [_call(t) for t in body]))
    for r in general.recipes + holding_recipes(general, roles) + put_down_first(general, roles):
        types = dict(r.types)
        variables = list(
            dict.fromkeys(
                role_vars + [a for t in r.body for a in t.args] + [a for _p, args in r.preconditions for a in args]
            )
        )
        params = [(v, type_of(types[v]) if v in types else "thing") for v in variables]
        methods.append(_method(r.name, params, TOP_TASK, tuple(role_vars), r.preconditions, [_call(t) for t in r.body]))
    return domain_text(name, classes, "\n".join(tasks), "\n".join(methods)), roles


def all_classes(ontology) -> list[str]:
    return sorted(ontology.world_classes)
