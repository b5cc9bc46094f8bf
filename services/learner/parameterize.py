"""Parameterizing a demonstration's method (dissertation 4.7.2, step 1 and 2): arguments become
variables by what they are to the goal (the target `?obj`, the receptacle `?parent`, ...), tools
become variables typed by their class, everything else `?locN`; and the `on` preconditions
(`in` here) come from where each object is first picked up, the `has` ones from what is
involved. The role of each argument is read off the demonstration's own goal (pddl_params),
matching classes and instances."""

from __future__ import annotations

from dataclasses import dataclass

from ..common.alfred import class_of
from ..common.alfred.hddl import BASINS, COOLERS, FAUCETS, HEATERS, KNIVES
from ..common.alfred.ids import same_object
from .construct import HierarchicalMethod, SimpleMethod

TOOLS = HEATERS | COOLERS | BASINS | FAUCETS | KNIVES


@dataclass(frozen=True)
class Call:
    """A compound task applied to variables: ("PickupObject", ("?obj",))."""

    task: str
    args: tuple[str, ...]

    def __str__(self) -> str:
        return f"{self.task}({', '.join(self.args)})"


@dataclass(frozen=True)
class ParamMethod:
    calls: tuple[Call, ...]
    preconditions: tuple[tuple[str, tuple[str, ...]], ...]  # ("in", ("?obj", "?loc1")), ...
    types: tuple[tuple[str, str], ...]  # variable -> class for tool variables
    has: tuple[str, ...]  # every variable involved

    @property
    def variables(self) -> tuple[str, ...]:
        seen: dict[str, None] = {}
        for c in self.calls:
            for a in c.args:
                seen.setdefault(a)
        for _p, args in self.preconditions:
            for a in args:
                seen.setdefault(a)
        return tuple(seen)


def goal_roles(method: HierarchicalMethod) -> list[tuple[str, str]]:
    """(id, role) of the instances the goal is about, read off what the demonstration does
    with them: the target and its slices, a second target, the receptacle the last put of a
    goal object goes into, the movable receptacle, the thing toggled."""
    obj, parent, mrecep, toggle, _sliced = method.goal
    roles: list[tuple[str, str]] = []

    def add(oid: str, role: str) -> None:
        if oid and not any(same_object(oid, i) for i, _r in roles) and role not in {r for _i, r in roles}:
            roles.append((oid, role))

    ids = [i for step in method.subtasks for i in step.ids if i]
    wholes = list(dict.fromkeys(i for i in ids if class_of(i) == obj and i.count("|") == 3))
    wholes = [w for k, w in enumerate(wholes) if not any(same_object(w, x) for x in wholes[:k])]
    if wholes:
        add(wholes[0], "?obj")
    if len(wholes) > 1:
        add(wholes[1], "?obj2")
    slices = [
        i
        for step in method.subtasks
        if step.m_name == "PickupObject"
        for i in step.ids[:1]
        if i.count("|") > 3 and i.split("|")[0] == obj
    ]
    for sid, role in zip(dict.fromkeys(slices), ("?slice", "?slice2")):
        add(sid, role)
    if mrecep:
        add(next((i for i in ids if class_of(i) == mrecep), ""), "?mrecep")
    if parent:
        puts = [s.ids[1] for s in method.subtasks if s.m_name == "PutObject" and class_of(s.ids[1]) == parent]
        add(puts[-1] if puts else next((i for i in ids if class_of(i) == parent), ""), "?parent")
    if toggle:
        add(next((s.ids[0] for s in method.subtasks if s.m_name == "ToggleObject"), ""), "?toggle")
    return roles


class _Namer:
    def __init__(self, method: HierarchicalMethod):
        self.known: list[tuple[str, str]] = goal_roles(method)  # (id, variable)
        self.locs = 0
        self.types: dict[str, str] = {}

    def var(self, oid: str, tool: bool = False) -> str:
        """The variable of an id; tool: it is used as a tool here (an appliance, a knife)."""
        for known, v in self.known:
            if same_object(known, oid):
                return v
        v = self._new(oid, tool)
        self.known.append((oid, v))
        return v

    def _new(self, oid: str, tool: bool) -> str:
        cls = class_of(oid)
        taken = {v for _i, v in self.known}
        if cls in TOOLS and tool:  # a place stays a place: an apple may start in a microwave
            base = f"?{cls.lower()}"
            v = base if base not in taken else f"{base}2"
            self.types[v] = cls
            return v
        self.locs += 1
        return f"?loc{self.locs}"


def _place(step: SimpleMethod) -> str:
    """Where the agent goes for a step: the container of what it picks up or slices, the
    receptacle it puts into, the appliance it uses, the thing it toggles."""
    sub = step.subtasks[0] if step.subtasks else None
    if step.m_name == "PickupObject":
        pick = next((s for s in step.subtasks if s.primitive in ("pickup", "pickup-slice")), None)
        if pick is not None:
            where = pick.ids[2] if pick.primitive == "pickup-slice" else pick.ids[1]
            return where or pick.ids[0]
    if step.m_name == "PutObject":
        return step.ids[1]
    if step.m_name == "SliceObject":
        sl = next((s for s in step.subtasks if s.primitive == "slice"), None)
        return (sl.ids[1] or sl.ids[0]) if sl else step.ids[0]
    if step.m_name in ("CleanObject", "HeatObject", "CoolObject"):
        return step.ids[1]
    return step.ids[0] if step.ids else (sub.ids[0] if sub else "")


def parameterize(method: HierarchicalMethod) -> ParamMethod:
    names = _Namer(method)
    steps = list(method.subtasks)
    calls: list[Call] = []
    pre: list[tuple[str, tuple[str, ...]]] = []
    picked: set[str] = set()
    for i, step in enumerate(steps):
        if step.m_name == "GotoLocation":
            nxt = next((s for s in steps[i + 1 :] if s.m_name != "GotoLocation"), None)
            place = _place(nxt) if nxt else ""
            if place:
                appliance = nxt.m_name in ("CleanObject", "HeatObject", "CoolObject")
                calls.append(Call("GotoLocation", (names.var(place, tool=appliance),)))
            continue
        if step.m_name == "PickupObject":
            pick = next((s for s in step.subtasks if s.primitive == "pickup"), None)
            x = names.var(step.ids[0], tool=class_of(step.ids[0]) in KNIVES)
            if pick is not None and pick.ids[1] and x not in picked:
                pre.append(("in", (x, names.var(pick.ids[1]))))  # the `on` precondition
            picked.add(x)
            calls.append(Call("PickupObject", (x,)))
        elif step.m_name == "PutObject":
            calls.append(Call("PutObject", (names.var(step.ids[0]), names.var(step.ids[1]))))
        elif step.m_name in ("CleanObject", "HeatObject", "CoolObject"):
            names.var(step.ids[1], tool=True)  # the appliance is involved (has) though the task names only the object
            calls.append(Call(step.m_name, (names.var(step.ids[0]),)))
        elif step.m_name in ("SliceObject", "ToggleObject"):
            calls.append(Call(step.m_name, (names.var(step.ids[0]),)))
    if "?slice" in {v for _i, v in names.known} and "?obj" in {v for _i, v in names.known}:
        pre.append(("slice-of", ("?slice", "?obj")))
        if "?slice2" in {v for _i, v in names.known}:
            pre.append(("slice-of", ("?slice2", "?obj")))
    used = {a for c in calls for a in c.args} | {a for _p, args in pre for a in args}
    has = tuple(dict.fromkeys(v for _i, v in names.known if v in used))
    return ParamMethod(tuple(calls), tuple(dict.fromkeys(pre)), tuple(sorted(names.types.items())), has)
