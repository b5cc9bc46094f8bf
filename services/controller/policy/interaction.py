"""Seeing and pointing at a target: each instance of the current frame back-projected through
the depth to a 3-D centroid, the instance of a class nearest to where the map put it, and a
pixel inside its mask to interact with (FILM interacts by a pixel of the target's mask). Also
facing: the heading and camera pitch that bring a point into the middle of the view."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from ...common.camera import CAMERA_HEIGHT_ABOVE_AGENT_M, MIN_DEPTH_M, Intrinsics, camera_axes

HORIZON_STEP = 15.0
HORIZON_RANGE = (-30.0, 60.0)
# a mask's pixels this far inside its edge are the ones to point at: a detector's mask spills
# over its neighbour's rim, and an estimated depth is worst at edges
INTERIOR_PX = 2
POINTING_CANDIDATES = 256  # interior pixels kept per instance, evenly spread
# an instance out of reach (in this frame or one looked at before it) this much nearer the
# mapped position than the nearest one in reach is the target, and the one in reach another
# thing of its class: the agent steps closer instead. Taken, the one in reach was an apple beside
# the sink for the one heated in the microwave, and the empty mug beside the mug a pen was just
# put in (holdout, noisy perception)
OUT_OF_REACH_NEARER_M = 0.12


@dataclass(frozen=True)
class SeenInstance:
    instance: int
    object_class: str
    centroid: tuple[float, float, float]
    pixel: tuple[int, int]
    pixels: int
    distance: float  # on the floor plane, agent to the nearest of its points (ALFRED's reach is horizontal)
    # interior pixels (row, col) and where each lies on the floor plane (x, z): where to point
    candidates: np.ndarray = field(repr=False, compare=False)
    candidates_xz: np.ndarray = field(repr=False, compare=False)


def seen_instances(obs, intr: Intrinsics) -> list[SeenInstance]:
    if obs.depth is None or obs.instance_ids is None:
        return []
    p = obs.pose
    eye = np.array([p.x, p.y + CAMERA_HEIGHT_ABOVE_AGENT_M, p.z])
    depth = obs.depth
    axes = camera_axes(p.rotation, p.horizon)
    pts = eye + (intr.rays * depth[..., None]) @ axes
    # reach is judged on the median of each 5 x 5 window: an estimated depth's pixel errors would
    # make the nearest of many points far too near (a planar surface's median is its own depth)
    smooth = cv2.medianBlur(depth.astype(np.float32), 5)
    smooth_pts = eye + (intr.rays * smooth[..., None]) @ axes
    out = []
    has_depth = depth > MIN_DEPTH_M  # a pixel with no depth says nothing of where
    smooth_has_depth = smooth > MIN_DEPTH_M
    for inst, cls in obs.classes.items():
        whole = obs.instance_ids == inst
        rows, cols = np.flatnonzero(whole.any(axis=1)), np.flatnonzero(whole.any(axis=0))
        if rows.size == 0:
            continue
        # the mask's bounding box and a margin the erosion below reaches across: the same
        # pixels as the whole frame's, for a fraction of the work
        r0, c0 = max(int(rows[0]) - INTERIOR_PX - 1, 0), max(int(cols[0]) - INTERIOR_PX - 1, 0)
        box = np.s_[r0 : int(rows[-1]) + INTERIOR_PX + 2, c0 : int(cols[-1]) + INTERIOR_PX + 2]
        mask = whole[box] & has_depth[box]
        n = int(mask.sum())
        if n == 0:
            continue
        rr, cc = np.nonzero(mask)
        rr, cc = rr + r0, cc + c0
        P = pts[rr, cc]
        centre = P.mean(axis=0)
        # the mask pixel nearest the mask's own centre: inside the mask even when it is concave
        k = int(np.argmin((rr - rr.mean()) ** 2 + (cc - cc.mean()) ** 2))
        inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=INTERIOR_PX) > 0
        inner &= smooth_has_depth[box]
        if inner.any():
            ir, ic = np.nonzero(inner)
            ir, ic = ir + r0, ic + c0
            Q = smooth_pts[ir, ic]
        else:  # too thin to have an interior: its own pixels, unsmoothed
            ir, ic, Q = rr, cc, P
        dist = float(np.min(np.hypot(Q[:, 0] - p.x, Q[:, 2] - p.z)))
        keep = np.linspace(0, len(ir) - 1, min(len(ir), POINTING_CANDIDATES)).astype(int)
        out.append(
            SeenInstance(
                int(inst),
                cls,
                tuple(map(float, centre)),
                (int(rr[k]), int(cc[k])),
                n,
                dist,
                np.stack([ir[keep], ic[keep]], 1),
                Q[keep][:, [0, 2]],
            )
        )
    return out


def choose(
    instances: list[SeenInstance],
    object_class: str,
    near: tuple[float, float, float] | None,
    max_distance: float = 1.5,
    within_m: float | None = None,
    avoid: Sequence[tuple[float, float, float]] = (),
    out_of_reach_off: float = math.inf,
) -> SeenInstance | None:
    """The visible instance of the class within reach that is nearest `near` (the mapped
    position), or the largest when there is no such hint; with within_m, only one that near it;
    never one whose centroid lies within an avoided disc (x, z, radius); none when one out of
    reach, here or `out_of_reach_off` from `near` in an earlier frame, is markedly nearer `near`
    (OUT_OF_REACH_NEARER_M)."""
    seen = eligible(instances, object_class, near, within_m, avoid)
    cands = [s for s in seen if s.distance <= max_distance]
    if not cands:
        return None
    if near is None:
        return max(cands, key=lambda s: s.pixels)
    best = min(cands, key=lambda s: _off(s, near))
    if _off(best, near) - min(out_of_reach_off, out_of_reach_offset(seen, near, max_distance)) > OUT_OF_REACH_NEARER_M:
        return None  # the target is the one out of reach
    return pointing_near(best, near)


def eligible(
    instances: list[SeenInstance],
    object_class: str,
    near: tuple[float, float, float] | None,
    within_m: float | None = None,
    avoid: Sequence[tuple[float, float, float]] = (),
) -> list[SeenInstance]:
    """The instances of the class `choose` weighs: outside every avoided disc, and with within_m,
    that near `near`."""
    seen = [s for s in instances if s.object_class == object_class]
    if avoid:
        seen = [s for s in seen if outside(s, avoid)]
    if within_m is not None and near is not None:
        seen = [s for s in seen if _off(s, near) <= within_m]
    return seen


def out_of_reach_offset(seen: list[SeenInstance], near, max_distance: float) -> float:
    """How near `near` the nearest of these instances beyond max_distance lies (inf when none
    is): what a later frame's choice is weighed against."""
    if near is None:
        return math.inf
    return min((_off(s, near) for s in seen if s.distance > max_distance), default=math.inf)


def _off(s: SeenInstance, near: tuple[float, float, float]) -> float:
    return math.hypot(s.centroid[0] - near[0], s.centroid[2] - near[2])


def outside(seen: SeenInstance, avoid: Sequence[tuple[float, float, float]]) -> bool:
    """Whether the instance's centroid lies outside every avoided disc (x, z, radius)."""
    return all(math.hypot(seen.centroid[0] - x, seen.centroid[2] - z) > r for x, z, r in avoid)


def pointing_near(seen: SeenInstance, near: tuple[float, float, float]) -> SeenInstance:
    """The instance pointed at by its interior pixel nearest the mapped position: when two
    objects' masks came out as one, the pixel on the one the map has there, not between them."""
    if seen.candidates is None or not len(seen.candidates):
        return seen
    k = int(np.argmin(np.hypot(seen.candidates_xz[:, 0] - near[0], seen.candidates_xz[:, 1] - near[2])))
    return _pointing_at(seen, k)


def pointing_away(seen: SeenInstance, points: Sequence[tuple[float, float]]) -> SeenInstance:
    """The instance pointed at by its interior pixel farthest from the points (x, z): a pot a
    spatula was put in is taken by its rim, not by the spatula (a pixel on what is inside picks
    that up instead)."""
    if seen.candidates is None or not len(seen.candidates) or not points:
        return seen
    at = np.asarray(points, dtype=float)
    gaps = np.hypot(
        seen.candidates_xz[:, 0, None] - at[None, :, 0], seen.candidates_xz[:, 1, None] - at[None, :, 1]
    ).min(axis=1)
    return _pointing_at(seen, int(np.argmax(gaps)))


def _pointing_at(seen: SeenInstance, k: int) -> SeenInstance:
    """The instance pointed at by its k-th interior pixel."""
    return dataclasses.replace(seen, pixel=(int(seen.candidates[k, 0]), int(seen.candidates[k, 1])))


def pointed_xz(seen: SeenInstance) -> tuple[float, float]:
    """Where on the floor plane the pixel pointed at lies (the centroid when it is not an interior one)."""
    if seen.candidates is not None and len(seen.candidates):
        hit = np.nonzero((seen.candidates[:, 0] == seen.pixel[0]) & (seen.candidates[:, 1] == seen.pixel[1]))[0]
        if len(hit):
            return float(seen.candidates_xz[hit[0], 0]), float(seen.candidates_xz[hit[0], 1])
    return seen.centroid[0], seen.centroid[2]


def heading_to(x: float, z: float, tx: float, tz: float) -> float:
    """The nearest of the four headings to the bearing from (x, z) to (tx, tz)."""
    bearing = math.degrees(math.atan2(tx - x, tz - z)) % 360
    return float(round(bearing / 90.0) % 4 * 90)


def horizon_to(camera_y: float, horizontal_m: float, target_y: float) -> float:
    """The camera pitch (positive down) toward a point, on ALFRED's 15 degree steps."""
    pitch = math.degrees(math.atan2(camera_y - target_y, max(horizontal_m, 0.05)))
    pitch = round(pitch / HORIZON_STEP) * HORIZON_STEP
    return float(min(max(pitch, HORIZON_RANGE[0]), HORIZON_RANGE[1]))


def turn_actions(rotation: float, heading: float) -> list[str]:
    d = int(round((heading - rotation) % 360))
    return {0: [], 90: ["RotateRight"], 180: ["RotateRight", "RotateRight"], 270: ["RotateLeft"]}[d]


def pitch_actions(horizon: float, target: float) -> list[str]:
    n = int(round((target - horizon) / HORIZON_STEP))
    return ["LookDown"] * n if n > 0 else ["LookUp"] * (-n)
