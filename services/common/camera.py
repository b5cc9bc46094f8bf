"""The egocentric camera: one model for the simulator's renderer and the vision service.

World frame (AI2-THOR's): y up; yaw `rotation` 0 faces +z and 90 faces +x; `horizon` is the
pitch, positive looking down. Depth is z-depth (along the optical axis), in metres."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

CAMERA_HEIGHT_ABOVE_AGENT_M = 0.675  # THOR's camera sits this far above the agent's y (0.90 -> 1.576 m)
MIN_DEPTH_M = 0.05  # nearer is no return (a depth estimator's or a sensor's): skipped by mapping and targeting


@dataclass(frozen=True)
class Intrinsics:
    width: int = 300
    height: int = 300
    hfov_deg: float = 60.0

    @property
    def focal(self) -> float:
        return (self.width / 2) / math.tan(math.radians(self.hfov_deg) / 2)

    @cached_property
    def rays(self) -> np.ndarray:
        """(H, W, 3) camera-frame ray directions (x right, y up, z forward = 1)."""
        c = (np.arange(self.width) + 0.5 - self.width / 2) / self.focal
        r = -(np.arange(self.height) + 0.5 - self.height / 2) / self.focal
        xs, ys = np.meshgrid(c, r)
        return np.stack([xs, ys, np.ones_like(xs)], axis=-1)


def camera_axes(rotation_deg: float, horizon_deg: float) -> np.ndarray:
    """Rows: right, up, forward of the camera in world coordinates."""
    yaw, pitch = math.radians(rotation_deg), math.radians(horizon_deg)
    forward_flat = np.array([math.sin(yaw), 0.0, math.cos(yaw)])
    right = np.array([math.cos(yaw), 0.0, -math.sin(yaw)])
    up0 = np.array([0.0, 1.0, 0.0])
    forward = forward_flat * math.cos(pitch) - up0 * math.sin(pitch)
    up = up0 * math.cos(pitch) + forward_flat * math.sin(pitch)
    return np.stack([right, up, forward])


def world_to_camera(points: np.ndarray, eye: np.ndarray, axes: np.ndarray) -> np.ndarray:
    return (np.asarray(points) - eye) @ axes.T


def project(points_cam: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """(N, 3) camera-frame points -> (N, 2) pixel (col, row); z must be > 0."""
    z = points_cam[:, 2]
    col = points_cam[:, 0] / z * intr.focal + intr.width / 2
    row = -points_cam[:, 1] / z * intr.focal + intr.height / 2
    return np.stack([col, row], axis=1)


def depth_to_points(depth: np.ndarray, eye: np.ndarray, axes: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Back-project a z-depth image to (H, W, 3) world points."""
    return eye + (intr.rays * depth[..., None]) @ axes


# A frame on the bus (CameraFrame, schema 2): depth as uint16 in the sensor's unit, instance ids
# as uint16 when they fit. The unit is what the depth is worth (Observation.depth_unit_m): a depth
# camera's millimetre; an estimate whose error is centimetres, a centimetre. What it rounds away is
# below the map's 5 cm cells and the sensor's own error (docs/robot.md: the maps compared).
DEPTH_WIRE_UNIT_M = 0.001  # a depth camera's own unit (millimetres)
MAX_DEPTH_WIRE_UNIT_M = 0.01  # vision refuses a coarser one: it is no camera's
DEPTH_WIRE_MAX = np.iinfo(np.uint16).max  # 65,535 units: farther saturates, far beyond mapping's range


def depth_wire_unit(error_m: float) -> float:
    """The unit to send a depth in whose smallest error (one sigma) is error_m: half of it, in
    whole millimetres, between DEPTH_WIRE_UNIT_M and MAX_DEPTH_WIRE_UNIT_M. Rounding then adds at
    most a quarter of the error, and a 48th of its variance (uniform rounding: unit^2 / 12)."""
    if not (math.isfinite(error_m) and error_m > 0):
        return DEPTH_WIRE_UNIT_M
    mm = math.floor(error_m / 2 / DEPTH_WIRE_UNIT_M)
    return min(round(max(mm, 1) * DEPTH_WIRE_UNIT_M, 6), MAX_DEPTH_WIRE_UNIT_M)


def depth_to_wire(depth_m: np.ndarray, unit_m: float = DEPTH_WIRE_UNIT_M) -> np.ndarray:
    """z-depth in metres as uint16 in unit_m; no return (NaN, inf, <= 0) as 0."""
    if not (DEPTH_WIRE_UNIT_M / 10 <= unit_m <= MAX_DEPTH_WIRE_UNIT_M):
        raise ValueError(
            f"a depth unit of {unit_m} m: it must be in [{DEPTH_WIRE_UNIT_M / 10}, {MAX_DEPTH_WIRE_UNIT_M}]"
        )
    d = np.asarray(depth_m, dtype=np.float64)
    units = np.rint(np.where(np.isfinite(d) & (d > 0), d, 0.0) / unit_m)
    return np.minimum(units, DEPTH_WIRE_MAX).astype(np.uint16)


def ids_to_wire(instance_ids: np.ndarray) -> np.ndarray:
    """Instance ids as uint16 when all fit (ALFRED's scenes have a few hundred), else int32."""
    ids = np.asarray(instance_ids)
    if ids.size == 0 or (int(ids.min()) >= 0 and int(ids.max()) <= np.iinfo(np.uint16).max):
        return ids.astype(np.uint16)
    return ids.astype(np.int32)
