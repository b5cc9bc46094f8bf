"""The contracts between the stages of an episode: what the controller asks of language, the
map and the planner, and what it gets from the robot (the agent). Each has an in-process
implementation and a client of its running service; both satisfy the same Protocol, so one
EpisodeRunner drives either. The data they exchange is defined here once."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from .camera import CAMERA_HEIGHT_ABOVE_AGENT_M, DEPTH_WIRE_UNIT_M, Intrinsics
from .goal import FormalGoal
from .grid import GridFrame

# failures of a dependency -------------------------------------------------------------------

TRANSIENT_CODES = frozenset({"UNAVAILABLE", "RESOURCE_EXHAUSTED"})  # worth another try


class ServiceError(RuntimeError):
    """A service an episode depends on failed: the one error type every client raises. `code`
    is the gRPC status name (or DEADLINE_EXCEEDED for a wait that ran out); `transient` says
    whether trying again later may succeed."""

    def __init__(self, service: str, code: str, details: str) -> None:
        super().__init__(f"{service} service: {code} {details}".strip())
        self.service, self.code, self.details = service, code, details

    @property
    def transient(self) -> bool:
        return self.code in TRANSIENT_CODES


# language ---------------------------------------------------------------------------------


class InstructionError(ValueError):
    """Input no parser should try: `code` is empty | too_long | bad_scene | bad_parser."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class Instruction:
    goal: str
    steps: tuple[str, ...] = ()
    scene_classes: tuple[str, ...] = ()  # one entry per instance seen (counts matter); () = unknown


@dataclass(frozen=True)
class ParseResult:
    goal: FormalGoal
    template: dict


class Language(Protocol):
    def parse(self, ins: Instruction, parser: str = "") -> ParseResult: ...


# planning ---------------------------------------------------------------------------------

PLAN, UNSOLVABLE, TIMEOUT, ERROR = "PLAN", "UNSOLVABLE", "TIMEOUT", "ERROR"
UNSUPPORTED = "UNSUPPORTED"  # a user's HDDL uses a construct the backend lacks (planner/hddl.py)


class PlannerBusy(ServiceError):
    """Every search slot is taken."""

    def __init__(self, details: str = "every search slot is busy") -> None:
        super().__init__("planner", "RESOURCE_EXHAUSTED", details)


@dataclass
class TreeNode:
    """A node of a plan's decomposition tree: a compound task and its method, or a primitive."""

    task: str
    args: tuple[str, ...]
    method: str = ""  # "" for a primitive action
    children: list[int] = field(default_factory=list)


@dataclass
class PlanOutcome:
    outcome: str  # PLAN | UNSOLVABLE | TIMEOUT | ERROR
    reason: str
    steps: list[tuple[str, tuple[str, ...]]] = field(default_factory=list)  # (ALFRED action, scene ids)
    primitives: list[tuple[str, tuple[str, ...]]] = field(default_factory=list)  # (HDDL action, HDDL args)
    tree: list[TreeNode] = field(default_factory=list)
    search_seconds: float = 0.0
    backend: str = ""
    domain: str = ""
    version: str = ""
    names: dict[str, str] = field(default_factory=dict)  # HDDL name -> scene id


class Planner(Protocol):
    def plan(
        self,
        goal: FormalGoal,
        scene: Scene,
        backend: str = "",
        timeout_s: float = 0.0,
        cancelled: Callable[[], bool] | None = None,
    ) -> PlanOutcome:
        """A plan for goal in scene within timeout_s."""
        ...

    def close(self) -> None: ...


# the robot --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Pose:
    x: float
    y: float  # agent height; the camera is CAMERA_HEIGHT_ABOVE_AGENT_M above
    z: float
    rotation: float
    horizon: float

    @property
    def camera_y(self) -> float:
        return self.y + CAMERA_HEIGHT_ABOVE_AGENT_M


@dataclass(frozen=True)
class Observation:
    step: int
    pose: Pose
    depth: np.ndarray | None  # (H, W) float32 metres, z-depth
    instance_ids: np.ndarray | None  # (H, W) int32; 0 = structure
    classes: dict[int, str]  # instance id -> class for the instances in view
    action: str = ""
    success: bool = True
    reason: str = ""  # why the last action failed
    holding: bool = False  # whether something is in hand (the gripper knows)
    # the step this depth is worth sending in (camera.depth_wire_unit): a depth camera's
    # millimetre; an estimated depth, whose error is centimetres, a coarser one
    depth_unit_m: float = DEPTH_WIRE_UNIT_M


class Agent(Protocol):
    """A robot, or the simulator standing in for one: primitive actions in, observations out."""

    intrinsics: Intrinsics

    @property
    def last(self) -> Observation: ...

    @property
    def steps(self) -> int: ...

    @property
    def failures(self) -> int: ...

    def act(self, action: str, pixel: tuple[int, int] | None = None, instance: int | None = None) -> Observation: ...


# the scene --------------------------------------------------------------------------------


@dataclass
class SceneObject:
    """One object instance, as the simulator's oracle knows it or the map's inventory has it.
    Mutable: the controller's belief moves what it put somewhere. On the wire, common.proto's
    SceneObject."""

    id: str  # instance id (THOR object id in oracle mode)
    object_class: str
    x: float
    y: float
    z: float
    parent_id: str = ""  # the receptacle it is in or on, "" if none
    is_open: bool = False
    is_on: bool = False  # toggled on

    @classmethod
    def from_proto(cls, pb: Any) -> SceneObject:
        return cls(pb.id, pb.object_class, pb.x, pb.y, pb.z, pb.parent_id, pb.is_open, pb.is_on)

    def to_proto(self) -> Any:
        from .pb import common_pb2

        return common_pb2.SceneObject(
            id=self.id,
            object_class=self.object_class,
            x=self.x,
            y=self.y,
            z=self.z,
            parent_id=self.parent_id,
            is_open=self.is_open,
            is_on=self.is_on,
        )


@dataclass
class Scene:
    """What the planner needs to know of a scene: its objects, what is in hand, where the agent
    is. On the wire, common.proto's SceneDescription (its AgentPose the agent)."""

    objects: list[SceneObject]
    holding_id: str = ""  # the object in the agent's hand, "" if none
    agent: Pose | None = None  # None: not given (the wire's default pose, at the origin)

    @classmethod
    def from_proto(cls, pb: Any) -> Scene:
        a = pb.agent if pb.HasField("agent") else None
        return cls(
            [SceneObject.from_proto(o) for o in pb.objects],
            pb.holding_id,
            None if a is None else Pose(a.x, a.y, a.z, a.rotation, a.horizon),
        )

    def to_proto(self) -> Any:
        from .pb import common_pb2

        a = self.agent
        pose = None if a is None else common_pb2.AgentPose(x=a.x, y=a.y, z=a.z, rotation=a.rotation, horizon=a.horizon)
        return common_pb2.SceneDescription(
            objects=[o.to_proto() for o in self.objects], holding_id=self.holding_id, agent=pose
        )


# the map ----------------------------------------------------------------------------------


class MapView(Protocol):
    """One episode's semantic map: fed with observations, read as boolean layers on its grid
    and as an inventory of the objects mapped."""

    frame: GridFrame

    def update(self, obs: Observation) -> None: ...

    def layers(self) -> tuple[np.ndarray, np.ndarray]:
        """(obstacle, explored) boolean layers."""
        ...

    def class_layer(self, cls: str) -> np.ndarray: ...

    def confirmed_layer(self, cls: str) -> np.ndarray:
        """Where a sighting of cls is not outvoted by an alike class (a detector's confusion)."""
        ...

    def inventory(self, on_threshold_m: float = 0.25) -> Sequence[SceneObject]: ...
