"""Method construction (dissertation 4.6): simple methods from each high-level step and its
low-level actions; hierarchical methods, one per annotation, named by NL2FL of its goal
sentence. Each low-level interaction is also labelled with the schema primitive it is (a
light symbolic state is kept through the trajectory for that: what is in what, what has been
sliced, which close cools)."""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from ..common.alfred import Trajectory, class_of, format_id, pivot_of
from ..common.alfred.hddl import FAUCETS, HEATERS
from ..common.alfred.vocabulary import to_class

NAVIGATION = {"MoveAhead", "RotateLeft", "RotateRight", "LookUp", "LookDown"}


@dataclass(frozen=True)
class Subtask:
    """A primitive subtask (the dissertation's s_name, s_args) and the schema primitive it is."""

    s_name: str  # ALFRED action: Navigate, PickupObject, OpenObject, ...
    s_args: tuple[str, ...]  # classes
    primitive: str  # navigate, pickup, put, open, close, heat-on, ...
    ids: tuple[str, ...]  # the primitive's arguments as THOR ids ("" where unknown)


@dataclass(frozen=True)
class SimpleMethod:
    m_name: str  # ALFRED high-level action
    m_args: tuple[str, ...]  # classes
    ids: tuple[str, ...]  # THOR ids of m_args
    subtasks: tuple[Subtask, ...]


@dataclass(frozen=True)
class HierarchicalMethod:
    m_name: str  # from NL2FL of the goal sentence
    m_args: tuple[str, ...]
    subtasks: tuple[SimpleMethod, ...]
    trajectory: str
    annotation: int
    task_type: str = field(default="", compare=False)  # ground truth: for external metrics only
    goal: tuple[str, str, str, str, bool] = field(default=("", "", "", "", False), compare=False)  # pddl_params

    def to_json(self) -> dict:
        return {
            "m_name": self.m_name,
            "m_args": list(self.m_args),
            "subtasks": [
                {
                    "m_name": s.m_name,
                    "m_args": list(s.m_args),
                    "subtasks": [{"s_name": t.s_name, "s_args": list(t.s_args)} for t in s.subtasks],
                }
                for s in self.subtasks
            ],
        }


def _cls(arg: str, classes: frozenset[str]) -> str:
    return to_class(arg, classes) or arg


class _State:
    """What the demonstration has done so far: containers, held object, slicing."""

    def __init__(self) -> None:
        self.parent: dict[str, str] = {}
        self.holding = ""
        self.sliced_at: dict[str, str] = {}  # whole id -> where it was sliced
        self.taken: set[str] = set()  # slices picked up already
        self.put_this_step: list[tuple[str, str]] = []
        self.opened_this_step = ""  # the last receptacle this step opened


def simple_methods(traj: Trajectory, classes: frozenset[str]) -> tuple[SimpleMethod, ...]:
    st = _State()
    out = []
    steps = [h for h in traj.high_pddl if h.action != "NoOp"]
    named = {i for a in traj.low_actions for i in (a.object_id, a.receptacle_object_id) if i}
    for h in steps:
        lows = [a for a in traj.low_actions if a.high_idx == h.high_idx]
        pa = h.planner_action
        st.put_this_step, st.opened_this_step = [], ""
        held_before = st.holding
        if h.action in ("PickupObject", "SliceObject") and pa.get("objectId") and "coordinateReceptacleObjectId" in pa:
            oid = pa["objectId"]
            if oid.count("|") == 3 and oid not in st.parent:  # where it starts: the plan's receptacle
                rcls, coords = pa["coordinateReceptacleObjectId"]
                st.parent[oid] = _receptacle_id(rcls, (coords[0] / 4, coords[4] / 4, coords[2] / 4), named)
        subtasks = []
        if h.action == "GotoLocation":
            target = _cls(h.args[0], classes) if h.args else ""
            subtasks.append(Subtask("Navigate", (target,), "navigate", ("", target)))
        for a in lows:
            if a.action in NAVIGATION:
                continue
            subtasks.append(_label(a.action, a.object_id, a.receptacle_object_id, h.action, st))
        m_args = tuple(_cls(x, classes) for x in h.args)
        ids = _step_ids(h.action, pa, held_before)
        out.append(SimpleMethod(h.action, m_args, ids, tuple(subtasks)))
    return tuple(out)


def _receptacle_id(cls: str, pivot: tuple[float, float, float], named: set[str]) -> str:
    """The id of a receptacle the plan names by class and position: a basin's own position
    is not its sink's, whose compound id (`Sink|..|SinkBasin`) the actions use."""
    same = [i for i in named if class_of(i) == cls]
    for i in same:
        if i.count("|") == 3 and max(abs(a - b) for a, b in zip(pivot_of(i), pivot)) <= 0.011:
            return i
    compound = [i for i in same if i.count("|") > 3]
    if compound:
        return min(compound, key=lambda i: (pivot_of(i)[0] - pivot[0]) ** 2 + (pivot_of(i)[2] - pivot[2]) ** 2)
    return format_id(cls, *pivot)


def _step_ids(action: str, pa: dict, held: str) -> tuple[str, ...]:
    if action == "GotoLocation":
        return ("",)  # its place is the next step's, resolved when parameterizing
    if action == "PutObject":
        return (pa.get("objectId", ""), pa.get("receptacleObjectId", ""))
    if action in ("CleanObject", "HeatObject", "CoolObject"):
        return (held, pa.get("objectId", ""))  # the object changed, and the appliance that does it
    return (pa.get("objectId", ""),)


def _label(action: str, oid: str, rid: str, high: str, st: _State) -> Subtask:
    cls = class_of(oid) if oid else ""
    if action == "PickupObject":
        whole = "|".join(oid.split("|")[:4])
        if oid.count("|") > 3 and oid not in st.taken and whole in st.sliced_at:
            st.taken.add(oid)
            st.holding = oid
            return Subtask(action, (cls,), "pickup-slice", (oid, whole, st.sliced_at[whole]))
        src = st.parent.pop(oid, "")
        st.holding = oid
        return Subtask(action, (cls,), "pickup", (oid, src))
    if action == "PutObject":
        held = st.holding
        st.parent[held] = rid
        st.holding = ""
        st.put_this_step.append((held, rid))
        return Subtask(action, (class_of(held) if held else "", class_of(rid)), "put", (held, rid))
    if action == "SliceObject":
        # the plan does not say where the whole lies (a SliceObject step has no receptacle);
        # when the step opened something first, the whole lies in it: the opening is what
        # puts it in view (a demonstration never opens one thing and slices another)
        where = st.parent.get(oid, "") or st.opened_this_step
        st.sliced_at[oid] = where
        return Subtask(action, (cls,), "slice", (oid, where, st.holding))
    if action == "OpenObject":
        st.opened_this_step = oid
        return Subtask(action, (cls,), "open", (oid,))
    if action == "CloseObject":
        inside = [o for o, r in st.put_this_step if r == oid]
        if high == "CoolObject" and inside:
            st.put_this_step = [(o, r) for o, r in st.put_this_step if r != oid]
            return Subtask(action, (cls,), "cool-close", (oid, inside[-1]))
        return Subtask(action, (cls,), "close", (oid,))
    if action == "ToggleObjectOn":
        inside = [o for o, r in st.put_this_step]
        if cls in HEATERS and high == "HeatObject" and inside:
            return Subtask(action, (cls,), "heat-on", (oid, inside[-1]))
        if cls in FAUCETS and high == "CleanObject" and inside:
            return Subtask(action, (cls,), "clean-on", (oid, st.put_this_step[-1][1], inside[-1]))
        return Subtask(action, (cls,), "toggle-on", (oid,))
    if action == "ToggleObjectOff":
        return Subtask(action, (cls,), "toggle-off", (oid,))
    raise ValueError(f"unknown low-level action {action!r}")


SLICE_WORDS = re.compile(r"\b(slice[sd]?|slicing|cut|knife)\b", re.I)


def nl2fl_goal(m_args: tuple[str, ...], sentence: str) -> tuple[str, str, str, str, bool]:
    """The dissertation's roles (4.6, 4.8.3): the object and the location of the NL2FL template,
    sliced when the sentence says slice, cut or knife; no movable receptacle or toggle role."""
    obj = m_args[0] if m_args else ""
    parent = m_args[-1] if len(m_args) > 1 else ""
    return (obj, parent, "", "", bool(SLICE_WORDS.search(sentence)))


def hierarchical_methods(
    traj: Trajectory, classes: frozenset[str], namer, roles_from: str = "pddl"
) -> list[HierarchicalMethod]:
    """One method per annotation of the trajectory; namer(goal sentence) -> MethodName. The
    roles of its arguments come from the demonstration's pddl_params, or (roles_from="nl2fl",
    the dissertation's way) from NL2FL of the annotation's goal sentence."""
    if roles_from not in ("pddl", "nl2fl"):
        raise ValueError(f"roles come from pddl or nl2fl, not {roles_from!r}")
    subtasks = simple_methods(traj, classes)
    p = traj.pddl_params
    truth = (p.object_target, p.parent_target, p.mrecep_target, p.toggle_target, p.object_sliced)
    out = []
    for k, ann in enumerate(traj.annotations):
        name = namer(ann.task_desc)
        goal = truth if roles_from == "pddl" else nl2fl_goal(tuple(name.m_args), ann.task_desc)
        out.append(HierarchicalMethod(name.m_name, name.m_args, subtasks, traj.path, k, traj.task_type, goal))
    return out
