"""Typed records of an ALFRED trajectory (traj_data.json)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

TASK_TYPES = (
    "pick_and_place_simple",
    "pick_two_obj_and_place",
    "look_at_obj_in_light",
    "pick_clean_then_place_in_recep",
    "pick_heat_then_place_in_recep",
    "pick_cool_then_place_in_recep",
    "pick_and_place_with_movable_recep",
)


class FieldError(ValueError):
    """A missing or mistyped field; `path` names it (e.g. plan.low_actions[3].api_action)."""

    def __init__(self, path: str, problem: str) -> None:
        super().__init__(f"{path}: {problem}")
        self.path = path


def _get(d: Any, key: str, typ: type | tuple[type, ...], where: str, default: Any = ...) -> Any:
    if not isinstance(d, dict):
        raise FieldError(where, f"expected an object, got {type(d).__name__}")
    if key not in d:
        if default is not ...:
            return default
        raise FieldError(f"{where}.{key}" if where else key, "missing")
    value = d[key]
    if typ is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, typ):
        names = typ.__name__ if isinstance(typ, type) else "/".join(t.__name__ for t in typ)
        raise FieldError(f"{where}.{key}" if where else key, f"expected {names}, got {type(value).__name__}")
    return value


@dataclass(frozen=True)
class PddlParams:
    object_target: str
    parent_target: str
    mrecep_target: str
    toggle_target: str
    object_sliced: bool

    @classmethod
    def parse(cls, d: Any, where: str = "pddl_params") -> PddlParams:
        return cls(
            object_target=_get(d, "object_target", str, where),
            parent_target=_get(d, "parent_target", str, where),
            mrecep_target=_get(d, "mrecep_target", str, where),
            toggle_target=_get(d, "toggle_target", str, where),
            object_sliced=_get(d, "object_sliced", bool, where),
        )


@dataclass(frozen=True)
class Annotation:
    task_desc: str
    high_descs: tuple[str, ...]

    @classmethod
    def parse(cls, d: Any, where: str) -> Annotation:
        descs = _get(d, "high_descs", list, where)
        if not all(isinstance(s, str) for s in descs):
            raise FieldError(f"{where}.high_descs", "expected a list of strings")
        return cls(_get(d, "task_desc", str, where), tuple(descs))


@dataclass(frozen=True)
class HighStep:
    high_idx: int
    action: str  # discrete_action.action: GotoLocation, PickupObject, ...
    args: tuple[str, ...]  # discrete_action.args, lower case
    planner_action: dict  # the grounded form, as released

    @classmethod
    def parse(cls, d: Any, where: str) -> HighStep:
        da = _get(d, "discrete_action", dict, where)
        return cls(
            _get(d, "high_idx", int, where),
            _get(da, "action", str, f"{where}.discrete_action"),
            tuple(_get(da, "args", list, f"{where}.discrete_action")),
            _get(d, "planner_action", dict, where),
        )


@dataclass(frozen=True)
class LowAction:
    high_idx: int
    action: str  # api_action.action
    object_id: str = ""
    receptacle_object_id: str = ""

    @classmethod
    def parse(cls, d: Any, where: str) -> LowAction:
        api = _get(d, "api_action", dict, where)
        w = f"{where}.api_action"
        return cls(
            _get(d, "high_idx", int, where),
            _get(api, "action", str, w),
            _get(api, "objectId", str, w, ""),
            _get(api, "receptacleObjectId", str, w, ""),
        )


@dataclass(frozen=True)
class ObjectPose:
    object_name: str  # Type_hash
    x: float
    y: float
    z: float

    @property
    def object_class(self) -> str:
        return self.object_name.split("_", 1)[0]

    @classmethod
    def parse(cls, d: Any, where: str) -> ObjectPose:
        pos = _get(d, "position", dict, where)
        return cls(_get(d, "objectName", str, where), *(_get(pos, k, float, f"{where}.position") for k in "xyz"))


@dataclass(frozen=True)
class AgentStart:
    x: float
    y: float
    z: float
    rotation: float
    horizon: float


@dataclass(frozen=True)
class TrajectoryScene:
    """The scene a trajectory starts in, as ALFRED records it (the world's starting state)."""

    floor_plan: str
    scene_num: int
    agent_start: AgentStart
    object_poses: tuple[ObjectPose, ...]
    object_toggles: tuple[tuple[str, bool], ...]  # (object class, is on)
    dirty_and_empty: bool
    random_seed: int

    @classmethod
    def parse(cls, d: Any, where: str = "scene") -> TrajectoryScene:
        ia = _get(d, "init_action", dict, where)
        w = f"{where}.init_action"
        start = AgentStart(*(_get(ia, k, float, w) for k in ("x", "y", "z", "rotation", "horizon")))
        poses = tuple(
            ObjectPose.parse(p, f"{where}.object_poses[{i}]")
            for i, p in enumerate(_get(d, "object_poses", list, where))
        )
        toggles = tuple(
            (
                _get(t, "objectType", str, f"{where}.object_toggles[{i}]"),
                _get(t, "isOn", bool, f"{where}.object_toggles[{i}]"),
            )
            for i, t in enumerate(_get(d, "object_toggles", list, where, []))
        )
        return cls(
            _get(d, "floor_plan", str, where),
            _get(d, "scene_num", int, where),
            start,
            poses,
            toggles,
            bool(_get(d, "dirty_and_empty", (bool, int), where, False)),
            int(_get(d, "random_seed", int, where, 0)),
        )


@dataclass(frozen=True)
class Trajectory:
    path: str  # the traj_data.json it came from
    task_id: str
    task_type: str
    pddl_params: PddlParams
    annotations: tuple[Annotation, ...]
    high_pddl: tuple[HighStep, ...]
    low_actions: tuple[LowAction, ...]
    scene: TrajectoryScene
    raw: dict = field(repr=False, compare=False, default_factory=dict)

    @property
    def floor_plan(self) -> str:
        return self.scene.floor_plan

    @classmethod
    def parse(cls, d: Any, path: str) -> Trajectory:
        task_type = _get(d, "task_type", str, "")
        if task_type not in TASK_TYPES:
            raise FieldError("task_type", f"unknown task type {task_type!r}")
        plan = _get(d, "plan", dict, "")
        anns = _get(_get(d, "turk_annotations", dict, ""), "anns", list, "turk_annotations")
        return cls(
            path=path,
            task_id=_get(d, "task_id", str, "", ""),
            task_type=task_type,
            pddl_params=PddlParams.parse(_get(d, "pddl_params", dict, "")),
            annotations=tuple(Annotation.parse(a, f"turk_annotations.anns[{i}]") for i, a in enumerate(anns)),
            high_pddl=tuple(
                HighStep.parse(h, f"plan.high_pddl[{i}]") for i, h in enumerate(_get(plan, "high_pddl", list, "plan"))
            ),
            low_actions=tuple(
                LowAction.parse(a, f"plan.low_actions[{i}]")
                for i, a in enumerate(_get(plan, "low_actions", list, "plan"))
            ),
            scene=TrajectoryScene.parse(_get(d, "scene", dict, "")),
            raw=d,
        )
