"""Egocentric frames (z-depth in metres, instance segmentation) and top-down pictures.

Every object is a box of its class-typical size (receptacles: the box fitted to the floor
plan); walls are boxes on the ring of cells around the room, which is the reachable grid and
the furniture's footprints with holes filled. Floor (y = 0) and ceiling are planes. Frames are
ray-cast exactly through the shared camera model, so depth is consistent from step to step:
back-projecting a pixel's depth from any pose lands on the same box face.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from ..common.camera import Intrinsics, project, world_to_camera
from .knowledge import GRID_M, Box
from .world import World

CEILING_M = 2.8
WALL_HEIGHT_M = 2.8
MAX_DEPTH_M = 12.0
NEAR_M = 0.02
_EDGES = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
_EDGE_A, _EDGE_B = np.array([a for a, _ in _EDGES]), np.array([b for _, b in _EDGES])
_CORNER_BITS = np.array([[a & 1, a & 2, a & 4] for a in range(8)], dtype=bool)  # corner a: hi on axis k if bit k


def wall_boxes(world: World) -> list[Box]:
    """Boxes on the ring of grid cells just outside the room."""
    cells = set(world.know.reachable)
    for s in world.know.statics.values():
        if s.box is None:
            continue
        x0, x1 = math.floor(s.box.lo[0] / GRID_M + 0.5), math.floor(s.box.hi[0] / GRID_M + 0.5)
        z0, z1 = math.floor(s.box.lo[2] / GRID_M + 0.5), math.floor(s.box.hi[2] / GRID_M + 0.5)
        cells |= {(x, z) for x in range(x0, x1 + 1) for z in range(z0, z1 + 1)}
    xs = [c[0] for c in cells]
    zs = [c[1] for c in cells]
    ox, oz = min(xs) - 3, min(zs) - 3
    grid = np.zeros((max(xs) - ox + 4, max(zs) - oz + 4), bool)
    for x, z in cells:
        grid[x - ox, z - oz] = True
    room = ndimage.binary_fill_holes(ndimage.binary_dilation(grid, structure=np.ones((3, 3))))
    ring = ndimage.binary_dilation(room, structure=np.ones((3, 3))) & ~room
    boxes = []
    for i in range(ring.shape[0]):  # merge runs along z into one box each
        j = 0
        while j < ring.shape[1]:
            if not ring[i, j]:
                j += 1
                continue
            k = j
            while k + 1 < ring.shape[1] and ring[i, k + 1]:
                k += 1
            x = (i + ox) * GRID_M
            boxes.append(
                Box(
                    (x - GRID_M / 2, 0.0, (j + oz) * GRID_M - GRID_M / 2),
                    (x + GRID_M / 2, WALL_HEIGHT_M, (k + oz) * GRID_M + GRID_M / 2),
                )
            )
            j = k + 1
    return boxes


@dataclass
class Frame:
    depth: np.ndarray  # float32 (H, W) metres, z-depth
    instance_ids: np.ndarray  # int32 (H, W), 0 = walls, floor, ceiling
    classes: dict[int, str]  # instance id -> class, for the ids in this frame


class Renderer:
    def __init__(self, world: World, intrinsics: Intrinsics | None = None):
        self.world = world
        self.intr = intrinsics or world.intr
        self.walls = wall_boxes(world)
        self._ids: dict[str, int] = {}
        self.last: Frame | None = None
        self._last_owner: dict[int, str] = {}

    def instance_id(self, object_id: str) -> int:
        if object_id not in self._ids:
            self._ids[object_id] = len(self._ids) + 1
        return self._ids[object_id]

    def object_at(self, row: int, col: int) -> str | None:
        """The object under a pixel of the last frame."""
        if self.last is None or not (0 <= row < self.intr.height and 0 <= col < self.intr.width):
            return None
        return self._last_owner.get(int(self.last.instance_ids[row, col]))

    def object_of_instance(self, instance: int) -> str | None:
        return self._last_owner.get(int(instance))

    def _rects(self, lo: np.ndarray, hi: np.ndarray, eye: np.ndarray, axes: np.ndarray) -> np.ndarray:
        """(N, 4) pixel rectangles r0, r1, c0, c1 bounding each box's projection (its edges
        clipped at the near plane), empty (r0 >= r1 or c0 >= c1) when it is out of view. All
        boxes at once: per box, this is most of a frame's cost."""
        corners = np.where(_CORNER_BITS[None], hi[:, None, :], lo[:, None, :])  # (N, 8, 3)
        cam = world_to_camera(corners, eye, axes)
        z = cam[..., 2]
        front = z > NEAR_M
        a, b = cam[:, _EDGE_A], cam[:, _EDGE_B]  # (N, 12, 3): each edge's ends
        crossing = front[:, _EDGE_A] != front[:, _EDGE_B]
        with np.errstate(divide="ignore", invalid="ignore"):  # an edge not crossing: unused below
            t = (NEAR_M - a[..., 2]) / (b[..., 2] - a[..., 2])
            clipped = a + t[..., None] * (b - a)
        pts = np.concatenate([cam, clipped], axis=1)  # (N, 20, 3)
        use = np.concatenate([front, crossing], axis=1)
        pts[..., 2] = np.where(use, pts[..., 2], 1.0)  # points left out still project, harmlessly
        px = project(pts.reshape(-1, 3), self.intr).reshape(len(lo), pts.shape[1], 2)
        col, row = px[..., 0], px[..., 1]
        c0 = np.floor(np.where(use, col, np.inf).min(axis=1))
        r0 = np.floor(np.where(use, row, np.inf).min(axis=1))
        c1 = np.ceil(np.where(use, col, -np.inf).max(axis=1)) + 1
        r1 = np.ceil(np.where(use, row, -np.inf).max(axis=1)) + 1
        seen = front.any(axis=1)
        W, H = self.intr.width, self.intr.height
        out = np.zeros((len(lo), 4), dtype=np.int64)
        out[seen, 0] = np.clip(r0[seen], 0, H)
        out[seen, 1] = np.clip(r1[seen], 0, H)
        out[seen, 2] = np.clip(c0[seen], 0, W)
        out[seen, 3] = np.clip(c1[seen], 0, W)
        return out

    def _drawables(self) -> list[tuple[Box, str, tuple[str, ...]]]:
        """(box, object id, ids it shows through) for everything drawn, containers before
        contents. An object shows through its containers' walls, and through the bounding box
        of a fixed, non-openable fixture that encloses it: an L-shaped counter's or a desk's box
        covers its drawers, cabinets, basin and burners, which in the scene are on its faces."""
        w = self.world
        shown = [o for o in w.state.objects.values() if not w.hidden(o)]
        lo = np.array([o.box.lo for o in shown]).reshape(-1, 3)
        hi = np.array([o.box.hi for o in shown]).reshape(-1, 3)
        fixture = np.array([o.static and not o.pickupable and not o.openable for o in shown], dtype=bool)
        tol = 0.02
        encloses = (
            (lo[None, :, :] <= lo[:, None, :] + tol).all(-1)
            & (hi[None, :, :] >= hi[:, None, :] - tol).all(-1)
            & fixture[None, :]
        )  # [i, j]: j's box holds i's
        np.fill_diagonal(encloses, False)
        out = []
        for i, o in enumerate(shown):
            through = []
            p = o.parent
            while p is not None and p in w.state.objects:
                through.append(p)
                p = w.state.objects[p].parent
            through += [shown[j].id for j in np.nonzero(encloses[i])[0] if shown[j].id not in through]
            out.append((o.box, o.id, tuple(through)))
        out.sort(key=lambda d: len(d[2]))
        return out

    def render(self) -> Frame:
        w = self.world
        eye, axes = w.camera()
        rays = (self.intr.rays @ axes).astype(np.float32)  # (H, W, 3) world directions, camera-forward 1
        eye32 = eye.astype(np.float32)
        H, W = self.intr.height, self.intr.width
        depth = np.full((H, W), MAX_DEPTH_M, np.float32)
        owner = np.zeros((H, W), np.int32)
        dy = rays[..., 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            t_floor = np.where(dy < -1e-6, (0.0 - eye[1]) / dy, np.inf)
            t_ceil = np.where(dy > 1e-6, (CEILING_M - eye[1]) / dy, np.inf)
        depth = np.minimum(depth, np.minimum(t_floor, t_ceil)).astype(np.float32)
        items = [(b, "", ()) for b in self.walls] + self._drawables()
        ids = {oid: self.instance_id(oid) for _b, oid, _a in items if oid}
        with np.errstate(divide="ignore"):
            inv = [np.ascontiguousarray(1.0 / rays[..., k]) for k in range(3)]  # once per frame
        lo = np.array([b.lo for b, _o, _a in items], dtype=float).reshape(-1, 3)
        hi = np.array([b.hi for b, _o, _a in items], dtype=float).reshape(-1, 3)
        for (box, oid, ancestors), (r0, r1, c0, c1) in zip(items, self._rects(lo, hi, eye, axes).tolist()):
            if r0 >= r1 or c0 >= c1:
                continue
            tmin = tmax = None
            with np.errstate(invalid="ignore"):
                for k in range(3):
                    ik = inv[k][r0:r1, c0:c1]
                    a = (box.lo[k] - eye32[k]) * ik
                    b = (box.hi[k] - eye32[k]) * ik
                    lo_k, hi_k = np.minimum(a, b), np.maximum(a, b)
                    tmin = lo_k if tmin is None else np.maximum(tmin, lo_k)
                    tmax = hi_k if tmax is None else np.minimum(tmax, hi_k)
            hit = (tmax >= tmin) & (tmin > NEAR_M)
            cur_d = depth[r0:r1, c0:c1]
            closer = hit & (tmin < cur_d)
            if ancestors:  # contents show through their own container's walls
                cur_o = owner[r0:r1, c0:c1]
                inside = np.isin(cur_o, [ids[a] for a in ancestors if a in ids])
                closer |= hit & inside
            if closer.any():
                cur_d[closer] = tmin[closer]
                owner[r0:r1, c0:c1][closer] = ids[oid] if oid else 0
        present = set(np.flatnonzero(np.bincount(owner.ravel(), minlength=1)).tolist()) - {0}
        by_id = {v: k for k, v in ids.items()}
        self._last_owner = {i: by_id[i] for i in present}
        classes = {i: w.state.objects[by_id[i]].cls for i in present}
        self.last = Frame(depth, owner, classes)
        return self.last


WALL_BGR, REACHABLE_BGR = (90, 90, 90), (235, 235, 235)
RECEPTACLE_BGR, OPENABLE_BGR, OBJECT_BGR = (180, 220, 250), (150, 200, 150), (40, 90, 220)
PATH_BGR, AGENT_BGR, PLAN_BGR = (200, 60, 60), (200, 40, 40), (0, 150, 0)


def topdown(
    world: World,
    path: list[tuple[float, float]] | None = None,
    px_per_m: int = 60,
    walls: list[Box] | None = None,
    labels: dict[str, tuple[float, float]] | None = None,
) -> np.ndarray:
    """A BGR picture of the scene from above: walls, reachable cells, receptacles, objects,
    the agent and its path; each of `labels` (a name and where it is, x and z) ringed and named;
    a legend under it."""
    walls = walls if walls is not None else wall_boxes(world)
    xs = [b.lo[0] for b in walls] + [b.hi[0] for b in walls]
    zs = [b.lo[2] for b in walls] + [b.hi[2] for b in walls]
    x0, z1 = min(xs), max(zs)
    Wp = int((max(xs) - x0) * px_per_m) + 1
    Hp = int((z1 - min(zs)) * px_per_m) + 1
    img = np.full((Hp, Wp, 3), 255, np.uint8)

    def to_px(x: float, z: float) -> tuple[int, int]:
        return int((x - x0) * px_per_m), int((z1 - z) * px_per_m)

    def fill(b: Box, color, thickness=-1):
        cv2.rectangle(img, to_px(b.lo[0], b.hi[2]), to_px(b.hi[0], b.lo[2]), color, thickness)

    for cx, cz in world.know.reachable:
        fill(Box((cx * GRID_M - 0.1, 0, cz * GRID_M - 0.1), (cx * GRID_M + 0.1, 0, cz * GRID_M + 0.1)), REACHABLE_BGR)
    for b in walls:
        fill(b, WALL_BGR)
    for o in world.state.objects.values():
        if o.static and o.receptacle:
            fill(o.box, RECEPTACLE_BGR if not o.openable else OPENABLE_BGR)
            fill(o.box, (60, 60, 60), 1)
    for o in world.state.objects.values():
        if not o.static and not world.hidden(o):
            cv2.circle(img, to_px(o.pos[0], o.pos[2]), 3, OBJECT_BGR, -1)
    if path and len(path) > 1:
        cv2.polylines(img, [np.array([to_px(x, z) for x, z in path], np.int32)], False, PATH_BGR, 2)
    a = world.state.agent
    r = math.radians(a.rotation)
    tip = to_px(a.x + 0.25 * math.sin(r), a.z + 0.25 * math.cos(r))
    cv2.circle(img, to_px(a.x, a.z), 7, AGENT_BGR, -1)
    cv2.line(img, to_px(a.x, a.z), tip, AGENT_BGR, 3)
    for name, (x, z) in sorted((labels or {}).items()):
        u, v = to_px(x, z)
        cv2.circle(img, (u, v), 8, PLAN_BGR, 2)
        width = cv2.getTextSize(name, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)[0][0]
        left = u + 10 if u + 10 + width <= Wp else max(0, u - 10 - width)  # on the map, not off its edge
        cv2.putText(img, name, (left, v + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, PLAN_BGR, 1, cv2.LINE_AA)
    return np.vstack([img, _legend(Wp, bool(labels))])


def _legend(width: int, with_plan: bool) -> np.ndarray:
    """Rows of swatches and what they mean, as wide as the map (wrapped to fit)."""
    entries = [
        ("wall", WALL_BGR),
        ("reachable", REACHABLE_BGR),
        ("receptacle", RECEPTACLE_BGR),
        ("openable", OPENABLE_BGR),
        ("object", OBJECT_BGR),
        ("path", PATH_BGR),
        ("agent", AGENT_BGR),
    ] + ([("plan's objects, as mapped", PLAN_BGR)] if with_plan else [])
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.4
    rows: list[list[tuple[str, tuple, int]]] = [[]]
    used = 0
    for text, color in entries:
        w = 22 + cv2.getTextSize(text, font, scale, 1)[0][0] + 12
        if rows[-1] and used + w > width:
            rows.append([])
            used = 0
        rows[-1].append((text, color, w))
        used += w
    panel = np.full((18 * len(rows) + 6, width, 3), 255, np.uint8)
    for i, row in enumerate(rows):
        u, v = 4, 16 + 18 * i
        for text, color, w in row:
            cv2.rectangle(panel, (u, v - 10), (u + 14, v + 2), color, -1)
            cv2.rectangle(panel, (u, v - 10), (u + 14, v + 2), (60, 60, 60), 1)
            cv2.putText(panel, text, (u + 20, v), font, scale, (30, 30, 30), 1, cv2.LINE_AA)
            u += w
    return panel
