"""Bus messages (Zenoh, msgpack): one dataclass per concept, shared by every service."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .codec import bus_message


@bus_message
@dataclass
class AgentPose:
    x: float
    y: float
    z: float
    rotation: float  # yaw, degrees
    horizon: float  # camera pitch, degrees, positive looks down


@bus_message
@dataclass
class CameraFrame:
    """One egocentric observation, controller -> vision."""

    robot: str
    episode_id: str
    step: int
    pose: AgentPose
    depth: np.ndarray  # (H, W): float metres, or uint16 in depth_unit_m (camera.depth_to_wire)
    instance_ids: np.ndarray  # (H, W) integers, 0 = nothing (camera.ids_to_wire)
    classes: dict[int, str]  # instance id -> ALFRED class
    stamp: float = 0.0
    depth_unit_m: float = 1.0  # metres per unit of an integer depth; 1.0 with float depth


@bus_message
@dataclass
class MapSnapshot:
    """The semantic map of a robot's episode, vision -> anyone."""

    robot: str
    episode_id: str
    step: int
    cell_m: float
    origin_x: float
    origin_z: float
    channels: list[str]
    data: np.ndarray  # uint8 (C, M, M)


@bus_message
@dataclass
class DomainVersionAnnounced:
    """The learner wrote a new good domain version; planners load it without restart."""

    version: str
    directory: str
    manifest_sha256: str
    domains: dict[str, str] = field(default_factory=dict)  # task type -> file name


@bus_message
@dataclass
class EpisodeEvent:
    """Progress of an episode on a robot: stage changes, actions, outcome."""

    robot: str
    episode_id: str
    stage: str
    detail: str = ""
    step: int = 0
