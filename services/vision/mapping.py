"""FILM-style semantic mapping (dissertation 4.8.1): each frame's depth becomes a point cloud
through the shared camera model, moves into the allocentric frame by the agent's pose, and is
binned into an M x M grid of 5 cm cells with C class channels, an obstacle channel and an
explored channel. Maps accumulate over an episode. numpy: a 300 x 300 frame is one small matrix
product and a few bincounts (docs/vision.md), and the vision image carries no torch."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

from ..common.alfred.confusable import alike
from ..common.camera import (
    CAMERA_HEIGHT_ABOVE_AGENT_M,
    MIN_DEPTH_M,
    Intrinsics,
    camera_axes,
    depth_to_wire,
)
from ..common.contracts import SceneObject
from ..common.grid import GridFrame
from .frames import clean_depth
from .spec import EXPLORED, OBSTACLE, MapSpec

MAX_RANGE_M = 5.0  # depth beyond this is too coarse to map
# a region mapped as a class that was seen as an alike class (common/alfred/confusable.py) far
# more often is the detector's confusion: under this share of the two, it is no object
MIN_CLASS_SHARE = 0.3
# a region with fewer points of its class than this is speckle, not an object: a depth estimate
# scatters a mask's pixels (and a dilated mask's rim) over cells far apart, and each scattered
# group became an instance (a one-off look at 40 train episodes: most noisy instances lay far from
# any true object of their class). What the rule does end to end is in docs/eval-holdout
MIN_INSTANCE_POINTS = 20
# Touching things of one class (two CDs side by side, candles on a toilet tank) make one connected
# region; the frames' instance masks tell them apart. A region is split in as many instances as
# enough frames showed of its class inside it: an instance seen with at least this many pixels,
# at least MIN_SPLIT_M from the others seen with it, at most MAX_SPLIT of them
MIN_SIGHTING_PIXELS = 30
MIN_SPLIT_M = 0.1
MAX_SPLIT = 4
SPLIT_SHARE = 0.3  # of the frames that saw the region, those that must show the instances apart
SIGHTINGS_KEPT = 4096  # per class: the newest frames' sightings, a bound on the map's memory
OBSTACLE_BAND_M = (0.15, 1.9)  # heights that block the agent (above the floor, below the camera)
# a cell is an obstacle once this many of its points lay in the band and they are at least this
# share of its points on the floor or in the band: an estimated depth puts a few floor points in
# the band at random (Neural SLAM and FILM threshold their point counts per cell the same way)
OBSTACLE_MIN_POINTS = 2
OBSTACLE_MIN_SHARE = 0.2


@dataclass(frozen=True)
class MappedObject:
    """An instance as the map finds it: a connected region of its class's channel, `cells` of
    it (what a scene object does not say), and the receptacle it lies in or on."""

    id: str
    object_class: str
    x: float
    y: float
    z: float
    cells: int
    parent_id: str = ""

    def scene_object(self) -> SceneObject:
        return SceneObject(self.id, self.object_class, float(self.x), float(self.y), float(self.z), self.parent_id)


class SemanticMap:
    """One robot's map of one episode, centred on where the episode started."""

    def __init__(
        self,
        classes: list[str],
        origin_xz: tuple[float, float],
        spec: MapSpec = MapSpec(),
        intrinsics: Intrinsics = Intrinsics(),
    ):
        self.spec, self.intr = spec, intrinsics
        self.classes = list(classes)
        self.index = {c: i for i, c in enumerate(self.classes)}
        self.channels = self.classes + [OBSTACLE, EXPLORED]
        half = spec.extent_m / 2
        self.origin = (origin_xz[0] - half, origin_xz[1] - half)  # world x, z of cell (0, 0)
        M, C = spec.size, len(self.classes)
        self.grid = np.zeros((C + 2, M, M), dtype=np.uint8)
        self.height_sum = np.zeros((C, M, M), dtype=np.float32)
        self.height_n = np.zeros((C, M, M), dtype=np.float32)
        self.obstacle_n = np.zeros((M, M), dtype=np.int32)
        self.floor_n = np.zeros((M, M), dtype=np.int32)
        self._rays = np.asarray(intrinsics.rays, dtype=np.float32).reshape(-1, 3)
        self.steps = 0
        # class index -> (frame, row, col) of each instance mask's mean cell (MIN_SIGHTING_PIXELS)
        self.sightings: dict[int, deque[tuple[int, float, float]]] = {}

    def update(
        self,
        depth: np.ndarray,
        instance_ids: np.ndarray,
        classes: dict[int, str],
        pose: tuple[float, float, float, float, float],
    ) -> None:
        """Add one frame: z-depth (metres), instance ids, id -> class, and the agent's pose
        (x, y, z, rotation, horizon) with y the agent's height (the camera sits above it)."""
        x, y, z, rot, hor = pose
        eye = np.array([x, y + CAMERA_HEIGHT_ABOVE_AGENT_M, z], dtype=np.float32)
        axes = np.asarray(camera_axes(rot, hor), dtype=np.float32)
        d = np.asarray(depth, dtype=np.float32)
        # (H*W, 3) world points: one matrix product for the frame
        pts = eye + (self._rays * d.reshape(-1, 1)) @ axes
        d = d.reshape(-1)
        M, cell = self.spec.size, self.spec.cell_m
        ix = np.floor((pts[:, 0] - np.float32(self.origin[0])) / np.float32(cell)).astype(np.int64)
        iz = np.floor((pts[:, 2] - np.float32(self.origin[1])) / np.float32(cell)).astype(np.int64)
        valid = (d > MIN_DEPTH_M) & (d < MAX_RANGE_M) & (ix >= 0) & (ix < M) & (iz >= 0) & (iz < M)
        # every pixel that lands on the map, once, in row-major order: a flat cell index each
        cells = (iz * M + ix)[valid]
        h = pts[:, 1][valid]
        C = len(self.classes)
        np.put(self.grid[C + 1], cells, 1)
        blocks = (h > OBSTACLE_BAND_M[0]) & (h < OBSTACLE_BAND_M[1])
        floor = h <= OBSTACLE_BAND_M[0]
        for counts, where in ((self.obstacle_n, blocks), (self.floor_n, floor)):  # counts: bincount is exact
            counts += np.bincount(cells[where], minlength=M * M).reshape(M, M).astype(counts.dtype)
        votes = self.obstacle_n
        share = np.float32(OBSTACLE_MIN_SHARE) * (votes + self.floor_n).astype(np.float32)
        self.grid[C] = ((votes >= OBSTACLE_MIN_POINTS) & (votes >= share)).astype(np.uint8)
        ids = np.asarray(instance_ids).reshape(-1)[valid].astype(np.int64)
        top = int(ids.max()) if ids.size else 0
        lut = np.full(max(top, 0) + 1, -1, dtype=np.int64)
        for inst, cls in classes.items():
            if cls in self.index and 0 <= inst < lut.size:
                lut[inst] = self.index[cls]
        ch = np.where(ids >= 0, lut[np.clip(ids, 0, None)], -1)  # a negative id is no instance
        seen = ch >= 0  # a pixel of a mapped class
        at = ch[seen] * (M * M) + cells[seen]  # flat index into (class, row, col)
        np.put(self.grid, at, 1)
        # unbuffered adds: a cell hit by many pixels of a frame counts each of them
        np.add.at(self.height_sum.reshape(-1), at, h[seen])
        np.add.at(self.height_n.reshape(-1), at, np.float32(1))
        self._sight(ids[seen], ch[seen], cells[seen])
        self.steps += 1

    def _sight(self, ids: np.ndarray, ch: np.ndarray, cells: np.ndarray) -> None:
        """Each instance mask of the frame, as its class and the mean cell of its pixels."""
        if not ids.size:
            return
        inst, inverse, n = np.unique(ids, return_inverse=True, return_counts=True)
        M = self.spec.size
        r = np.bincount(inverse, weights=(cells // M).astype(np.float64), minlength=len(inst))
        q = np.bincount(inverse, weights=(cells % M).astype(np.float64), minlength=len(inst))
        cls = np.zeros(len(inst), dtype=np.int64)
        cls[inverse] = ch
        for k in np.flatnonzero(n >= MIN_SIGHTING_PIXELS).tolist():
            c, count = int(cls[k]), float(n[k])
            kept = self.sightings.setdefault(c, deque(maxlen=SIGHTINGS_KEPT))
            kept.append((self.steps, float(r[k]) / count, float(q[k]) / count))

    def cell_to_world(self, r: float, q: float) -> tuple[float, float]:
        return self.origin[0] + (q + 0.5) * self.spec.cell_m, self.origin[1] + (r + 0.5) * self.spec.cell_m

    def array(self) -> np.ndarray:
        return self.grid

    def objects(
        self, receptacles: frozenset[str], placeable: frozenset[str], on_threshold_m: float = 0.25
    ) -> list[MappedObject]:
        """Instances as connected regions of each class channel, and for what can be placed
        (placeable), the receptacle it lies in or on: the nearest receptacle region within
        on_threshold_m of it (the dissertation's rule). Furniture has no receptacle."""
        grid = self.array()
        hs, hn = self.height_sum, self.height_n
        found: list[tuple[MappedObject, np.ndarray]] = []
        for c, cls in enumerate(self.classes):
            if not grid[c].any():
                continue
            rivals = [self.index[a] for a in sorted(alike(cls)) if a in self.index]
            n, labels, stats, _ = cv2.connectedComponentsWithStats(grid[c], connectivity=8)
            sighted = self._sightings_by_region(c, labels) if cls in placeable else None
            for k in range(1, n):
                q0, r0, w, h = stats[k, :4]  # the region's bounding box: its cells, found in it
                rr, qq = np.nonzero(labels[r0 : r0 + h, q0 : q0 + w] == k)
                rr, qq = rr + r0, qq + q0
                if hn[c, rr, qq].sum() < MIN_INSTANCE_POINTS:
                    continue  # speckle
                if rivals and _outvoted(hn, c, rivals, rr, qq):
                    continue  # seen as an alike class far more often: the detector's confusion, not an object
                parts = self._split(sighted, k, rr, qq) if sighted is not None else [(rr, qq)]
                for rr, qq in parts:
                    wx, wz = self.cell_to_world(rr.mean(), qq.mean())
                    wy = float(hs[c, rr, qq].sum() / max(hn[c, rr, qq].sum(), 1.0))
                    obj = MappedObject(f"{cls}_{len(found)}", cls, wx, wy, wz, len(rr))
                    found.append((obj, np.stack([rr, qq], 1)))
        recs = [(o, cells) for o, cells in found if o.object_class in receptacles]
        out = []
        for o, cells in found:
            if o.object_class not in placeable:
                out.append(o)
                continue
            best, dist = "", on_threshold_m
            lo, hi = cells.min(axis=0), cells.max(axis=0)
            for r, rcells in recs:
                if r.id == o.id:
                    continue
                if len(rcells) * len(cells) < 400_000:
                    # only cells within the nearest distance so far of the other's bounding box
                    # can be a nearer pair: the rest are left out (exact, and most pairs end here)
                    reach = math.ceil(dist / self.spec.cell_m)
                    near_r = rcells[((rcells >= lo - reach) & (rcells <= hi + reach)).all(axis=1)]
                    if not len(near_r):
                        continue
                    rlo, rhi = near_r.min(axis=0), near_r.max(axis=0)
                    near_o = cells[((cells >= rlo - reach) & (cells <= rhi + reach)).all(axis=1)]
                    if not len(near_o):
                        continue
                    gap = np.min(np.linalg.norm((near_r[:, None, :] - near_o[None, :, :]).reshape(-1, 2), axis=1))
                    gap *= self.spec.cell_m
                else:
                    gap = np.hypot(r.x - o.x, r.z - o.z)
                if gap <= dist:
                    best, dist = r.id, gap
            out.append(MappedObject(o.id, o.object_class, o.x, o.y, o.z, o.cells, best))
        return out

    def _sightings_by_region(self, c: int, labels: np.ndarray) -> tuple[list, np.ndarray]:
        """Class c's sightings, in order, and for each the region labels of its mean cell's 3 x 3
        neighbourhood (a mask's mean cell may miss its own region's cells by one): looked up once
        per class, not once per region."""
        kept = list(self.sightings.get(c, ()))
        if not kept:
            return kept, np.zeros((0, 9), dtype=labels.dtype)
        M = labels.shape[0]
        at = np.rint(np.asarray([(r, q) for _, r, q in kept])).astype(np.int64)
        r0, q0 = np.clip(at[:, 0], 1, M - 2), np.clip(at[:, 1], 1, M - 2)
        hits = np.stack([labels[r0 + dr, q0 + dq] for dr in (-1, 0, 1) for dq in (-1, 0, 1)], axis=1)
        return kept, hits

    def _split(self, sighted: tuple[list, np.ndarray], k: int, rr: np.ndarray, qq: np.ndarray) -> list:
        """The region's (label k) cells as the instances the frames saw in it: the most instances
        that at least SPLIT_SHARE of the frames seeing the region showed inside it, each cell to
        the nearest mask centre of the latest frame that showed that many. One part when no such
        count is above one. Why the share: a segmenter that halves one mask now and then (a long
        knife, once in 30 views) must not make two knives of it."""
        kept, hits = sighted
        by_frame: dict[int, list[tuple[float, float]]] = {}
        apart = MIN_SPLIT_M / self.spec.cell_m
        for i in np.flatnonzero((hits == k).any(axis=1)).tolist():
            frame, r, q = kept[i]
            seeds = by_frame.setdefault(frame, [])
            if len(seeds) < MAX_SPLIT and all(math.hypot(r - a, q - b) >= apart for a, b in seeds):
                seeds.append((r, q))
        counts = sorted((len(s) for s in by_frame.values()), reverse=True)
        shown = lambda n: sum(x >= n for x in counts)  # noqa: E731 - frames that showed n apart
        n = next((n for n in range(MAX_SPLIT, 1, -1) if shown(n) and shown(n) >= SPLIT_SHARE * len(counts)), 1)
        if n < 2:
            return [(rr, qq)]
        frame = max(f for f, s in by_frame.items() if len(s) >= n)
        seeds = np.asarray(by_frame[frame][:n])
        nearest = np.argmin((rr[:, None] - seeds[None, :, 0]) ** 2 + (qq[:, None] - seeds[None, :, 1]) ** 2, axis=1)
        return [(rr[nearest == i], qq[nearest == i]) for i in range(n) if (nearest == i).any()]

    def confirmed(self, cls: str) -> np.ndarray:
        """(M, M) bool: the cells where cls is not outvoted by an alike class (its sightings
        there, and in the 8 cells around, are at least MIN_CLASS_SHARE of its and the likeliest
        alike class's); every cell for a class with no alike class mapped, or no channel. What
        one frame labels a cup is a mug where the map saw a mug far more often."""
        M = self.spec.size
        c = self.index.get(cls)
        rivals = [self.index[a] for a in sorted(alike(cls)) if a in self.index] if c is not None else []
        if not rivals:
            return np.ones((M, M), dtype=bool)

        def near(k: int) -> np.ndarray:  # sightings in each cell's 3 x 3 neighbourhood
            votes = self.height_n[k]
            return cv2.boxFilter(votes, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)

        own = near(c)
        rival = np.max([near(r) for r in rivals], axis=0)
        return own >= MIN_CLASS_SHARE * (own + rival)


def _outvoted(hn: np.ndarray, c: int, rivals: list[int], rr: np.ndarray, qq: np.ndarray) -> bool:
    """The region's sightings as class c are under MIN_CLASS_SHARE of its sightings as c or as
    the likeliest alike class."""
    own = float(hn[c, rr, qq].sum())
    rival = max(float(hn[r, rr, qq].sum()) for r in rivals)
    return own < MIN_CLASS_SHARE * (own + rival)


class MapFeed:
    """A SemanticMap fed with observations (depth, segmentation, pose) through a segmentation
    source: the in-process MapView of exploration and of the controller."""

    def __init__(
        self,
        semantic_map: SemanticMap,
        segmenter=None,
        receptacles: frozenset[str] = frozenset(),
        placeable: frozenset[str] = frozenset(),
    ) -> None:
        from .segmentation import GroundTruth

        self.map = semantic_map
        self.receptacles, self.placeable = receptacles, placeable
        self.segmenter = segmenter or GroundTruth()
        self.frame = GridFrame(
            semantic_map.origin[0], semantic_map.origin[1], semantic_map.spec.cell_m, semantic_map.spec.size
        )
        self.update_ms: list[float] = []

    def update(self, obs) -> None:
        import time

        if obs.depth is None:
            return
        t0 = time.perf_counter()
        ids, classes = self.segmenter.segment(None, obs.instance_ids, obs.classes)
        p = obs.pose
        # the depth the vision service reads off the bus: an episode maps the same in-process
        depth = clean_depth(depth_to_wire(obs.depth, obs.depth_unit_m), obs.depth_unit_m)
        self.map.update(depth, ids, classes, (p.x, p.y, p.z, p.rotation, p.horizon))
        self.update_ms.append((time.perf_counter() - t0) * 1000)

    def layers(self) -> tuple[np.ndarray, np.ndarray]:
        C = len(self.map.classes)
        g = self.map.grid
        return g[C] > 0, g[C + 1] > 0

    def class_layer(self, cls: str) -> np.ndarray:
        i = self.map.index.get(cls)
        return np.zeros((self.map.spec.size,) * 2, dtype=bool) if i is None else self.map.grid[i] > 0

    def confirmed_layer(self, cls: str) -> np.ndarray:
        return self.map.confirmed(cls)

    def inventory(self, on_threshold_m: float = 0.25) -> list[SceneObject]:
        return [o.scene_object() for o in self.map.objects(self.receptacles, self.placeable, on_threshold_m)]


CLASS_COLOURS_SEED = 7


def render_png(
    semantic_map: SemanticMap, path, path_xz: list[tuple[float, float]] | None = None, scale: int = 3
) -> None:
    """The map for people: explored floor light, obstacles dark, each class its own colour,
    the agent's path in red."""
    from pathlib import Path

    grid = semantic_map.array()
    C = len(semantic_map.classes)
    img = np.full(grid.shape[1:] + (3,), 255, dtype=np.uint8)
    img[grid[C + 1] > 0] = (235, 235, 235)
    img[grid[C] > 0] = (90, 90, 90)
    rng = np.random.default_rng(CLASS_COLOURS_SEED)
    colours = rng.integers(40, 230, size=(C, 3))
    for c in range(C):
        img[grid[c] > 0] = colours[c]
    if path_xz:
        cell = semantic_map.spec.cell_m
        pts = np.array([[(x - semantic_map.origin[0]) / cell, (z - semantic_map.origin[1]) / cell] for x, z in path_xz])
        cv2.polylines(img, [pts.astype(np.int32).reshape(-1, 1, 2)], False, (220, 0, 0), 1)
    img = cv2.resize(img[::-1], None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)  # north up
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), img[:, :, ::-1])
