"""What a floor plan holds, built from a data directory.

A floor plan's static objects (counters, cabinets, sinks, lamps, ...) keep their ids across
trajectories, but the layouts list only some of them; every trajectory of the floor plan in the
data directory that names one adds it. Where each movable object starts (in or on which
receptacle) is inferred from geometry alone: a receptacle class's prior (how far from its id's
pivot, and at which height, objects on it lie) is learned from the train split's expert plans;
instance boxes are then fitted to the objects the floor plan's trajectories put on each
receptacle. The expert plans of the data being evaluated are never read for this; they only
serve to report how often the inference agrees with them (`inference_agreement`).
"""

from __future__ import annotations

import logging
import math
import threading
from collections import defaultdict
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..common.alfred import Ontology, Trajectory, class_of, load_layout, pivot_of
from ..common.alfred.ids import format_id, same_object
from ..common.alfred.loader import find_trajectories, load_trajectory
from ..common.alfred.ontology import puts_beyond_lists
from ..common.alfred.training import TrainingSplit
from ..common.json_cache import read_json_cache, write_json_cache
from .shapes import MIN_FOOTPRINT, MIN_HEIGHT, RECEPTACLE_KIND, size_of

GRID_M = 0.25
PRIOR_VERSION = 2
# THOR lists a position as reachable only where the agent's capsule touches no collider, so
# nothing the agent would walk into lies nearer a reachable position than this (an assumption:
# the capsule's radius is not in the data; 0.2 m keeps the navigator's 0.15 m berth clear).
AGENT_CLEARANCE_M = 0.2
BODY_HEIGHT_M = 1.9  # boxes wholly above this are over the agent's head
MIN_CLIPPED_SIDE_M = 0.1


@dataclass(frozen=True)
class Box:
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    @property
    def center(self) -> np.ndarray:
        return (np.array(self.lo) + np.array(self.hi)) / 2

    @property
    def half(self) -> np.ndarray:
        return (np.array(self.hi) - np.array(self.lo)) / 2

    @staticmethod
    def around(center, size) -> Box:
        c, h = np.asarray(center, float), np.asarray(size, float) / 2
        return Box(tuple(c - h), tuple(c + h))

    def excess(self, p: np.ndarray) -> tuple[float, float]:
        """(horizontal, vertical) distance of p outside the box."""
        lo, hi = np.array(self.lo), np.array(self.hi)
        out = np.maximum(lo - p, 0) + np.maximum(p - hi, 0)
        return float(out[0] + out[2]), float(out[1])


@dataclass(frozen=True)
class ReceptaclePrior:
    half_xz: float  # objects on it lie within this of the pivot, horizontally (p90)
    dy_lo: float  # and between these heights relative to the pivot (p3, p97)
    dy_hi: float
    dy_med: float
    samples: int


DEFAULT_PRIOR = ReceptaclePrior(0.3, -0.6, 1.2, 0.3, 0)
MOVABLE_PRIOR = ReceptaclePrior(0.14, -0.06, 0.2, 0.03, 0)


@dataclass
class TrainKnowledge:
    """What the world takes from the train split's expert demonstrations (class level only)."""

    priors: dict[str, ReceptaclePrior]
    # (object class, receptacle class) pairs experts put that the ontology's lists leave out:
    # the lists are for sampling goals, and miss where a knife is put down after slicing.
    extra_accepts: frozenset[tuple[str, str]]


def learn_train_knowledge(trajectories, ontology: Ontology) -> TrainKnowledge:
    """Priors from expert plans: where picked objects lay relative to the pivot of the
    receptacle the plan picked them from; and the put pairs the ontology misses."""
    offsets: dict[str, list[np.ndarray]] = defaultdict(list)
    extra: set[tuple[str, str]] = set()
    for traj in trajectories:
        extra |= puts_beyond_lists(traj, ontology)
        for step in traj.high_pddl:
            pa = step.planner_action
            if pa.get("action") != "PickupObject" or "coordinateReceptacleObjectId" not in pa:
                continue
            rcls, coords = pa["coordinateReceptacleObjectId"]
            oid = pa.get("objectId", "")
            if len(oid.split("|")) != 4:
                continue
            pivot = np.array([coords[0], coords[4], coords[2]]) / 4
            offsets[rcls].append(np.array(pivot_of(oid)) - pivot)
    priors = {}
    for rcls, offs in offsets.items():
        a = np.array(offs)
        if len(a) < 5:
            continue
        priors[rcls] = ReceptaclePrior(
            half_xz=float(max(np.percentile(np.abs(a[:, [0, 2]]), 90), 0.1)),
            dy_lo=float(np.percentile(a[:, 1], 3)) - 0.05,
            dy_hi=float(np.percentile(a[:, 1], 97)) + 0.05,
            dy_med=float(np.median(a[:, 1])),
            samples=len(a),
        )
    return TrainKnowledge(priors, frozenset(extra))


def load_train_knowledge(split: TrainingSplit, ontology: Ontology, cache_dir: Path | None) -> TrainKnowledge:
    """Learned from the training split, cached under cache_dir by its key."""
    cache = cache_dir / f"world-train-knowledge-v{PRIOR_VERSION}-{split.key()}.json" if cache_dir else None
    data = read_json_cache(cache)
    if data is not None:
        try:
            return TrainKnowledge(
                {k: ReceptaclePrior(**v) for k, v in data["priors"].items()},
                frozenset(tuple(p) for p in data["extra_accepts"]),
            )
        except (KeyError, TypeError, AttributeError) as exc:
            logging.getLogger(__name__).warning("cache %s is malformed; learning it again: %s", cache, exc)
    tk = learn_train_knowledge(split.trajectories(), ontology)
    if cache:
        write_json_cache(
            cache, {"priors": {k: vars(v) for k, v in tk.priors.items()}, "extra_accepts": sorted(tk.extra_accepts)}, 1
        )
    return tk


@dataclass
class StaticObject:
    id: str
    cls: str
    pivot: np.ndarray  # where it is: its id's position, or for a compound id the part's own
    box: Box | None = None
    id_pivot: np.ndarray = None  # the position its id encodes

    def __post_init__(self) -> None:
        if self.id_pivot is None:
            self.id_pivot = self.pivot


def _named_ids(traj: Trajectory) -> set[str]:
    ids = set()
    for a in traj.low_actions:
        ids.update(i for i in (a.object_id, a.receptacle_object_id) if i)
    for step in traj.high_pddl:
        pa = step.planner_action
        for k in ("objectId", "receptacleObjectId"):
            if isinstance(pa.get(k), str) and pa[k].count("|") >= 3:
                ids.add(pa[k])
    return ids


def agent_path(traj: Trajectory) -> list[tuple[float, float]]:
    """The positions the expert stood on: the start, then every MoveAhead."""
    s = traj.scene.agent_start
    x, z, rot = s.x, s.z, s.rotation
    out = [(x, z)]
    for a in traj.low_actions:
        if a.action == "MoveAhead":
            r = math.radians(rot)
            x, z = x + GRID_M * math.sin(r), z + GRID_M * math.cos(r)
            out.append((x, z))
        elif a.action == "RotateLeft":
            rot = (rot - 90) % 360
        elif a.action == "RotateRight":
            rot = (rot + 90) % 360
    return out


def grid_cell(x: float, z: float) -> tuple[int, int]:
    return round(x / GRID_M), round(z / GRID_M)


def receptacle_cost(
    obj_cls: str,
    p: np.ndarray,
    rcls: str,
    pivot: np.ndarray,
    box: Box | None,
    prior: ReceptaclePrior,
    ontology: Ontology,
) -> float:
    """How unlikely it is that an object at p starts in or on this receptacle (inf: cannot)."""
    if not ontology.accepts(rcls, obj_cls):
        return math.inf
    d = p - pivot
    if box is not None:
        eh, ev = box.excess(p)
    else:
        eh = max(0.0, abs(d[0]) - prior.half_xz) + max(0.0, abs(d[2]) - prior.half_xz)
        ev = max(0.0, prior.dy_lo - d[1]) + max(0.0, d[1] - prior.dy_hi)
    return eh + 2 * ev + 0.02 * math.hypot(d[0], d[2])


def _fit_box(rec: StaticObject, contents: list[tuple[str, np.ndarray]], prior: ReceptaclePrior) -> Box:
    kind = RECEPTACLE_KIND.get(rec.cls, "surface")
    px, py, pz = rec.pivot
    foot = MIN_FOOTPRINT[kind] / 2
    xs, zs = [px - foot, px + foot], [pz - foot, pz + foot]
    bottoms, tops = [], []
    for cls, p in contents:
        w, h, d = size_of(cls)
        r = max(w, d) / 2
        xs += [p[0] - r, p[0] + r]
        zs += [p[2] - r, p[2] + r]
        bottoms.append(p[1] - h / 2)
        tops.append(p[1] + h / 2)
    x0, x1, z0, z1 = min(xs) - 0.03, max(xs) + 0.03, min(zs) - 0.03, max(zs) + 0.03
    if kind == "surface":
        top = float(np.median(bottoms)) if bottoms else py + max(prior.dy_med, 0.0) - 0.03
        return Box((x0, 0.0, z0), (x1, max(top, 0.05), z1))
    if kind == "shelf":
        top = float(np.median(bottoms)) if bottoms else py
        return Box((x0, top - 0.04, z0), (x1, top, z1))
    if kind == "hanger":
        return Box((x0, py - 0.15, z0), (x1, py + 0.1, z1))
    lo = min([py - 0.05] + [b - 0.04 for b in bottoms])
    hi = max([py + 0.05] + [t + 0.04 for t in tops])
    lo = max(lo, 0.0)
    hi = max(hi, lo + MIN_HEIGHT.get(rec.cls, 0.25))
    return Box((x0, lo, z0), (x1, hi, z1))


def clear_of_cells(box: Box, cells: list[tuple[float, float]], clearance: float = AGENT_CLEARANCE_M) -> Box:
    """The box with its footprint cut back, one side at a time and the cheapest side first,
    until no cell centre (x, z) outside it lies within clearance of it horizontally. A fitted
    box is a guess at the furniture's extent; reachable positions say where it cannot be. So a
    side moves at most the clearance. A cell inside the footprint is left alone (the inner
    corner of an L-shaped counter, which one box cannot mend), and so is one that could only
    be cleared by shrinking a side below MIN_CLIPPED_SIDE_M."""
    if box.lo[1] >= BODY_HEIGHT_M:
        return box
    x0, y0, z0 = box.lo
    x1, y1, z1 = box.hi
    cells = [(x, z) for x, z in cells if x0 - clearance < x < x1 + clearance and z0 - clearance < z < z1 + clearance]
    for _ in range(len(cells)):
        worst = None
        for x, z in cells:
            dx, dz = max(x0 - x, 0.0, x - x1), max(z0 - z, 0.0, z - z1)
            if 0 < dx * dx + dz * dz < clearance * clearance:
                worst = (x, z)
                break
        if worst is None:
            break
        x, z = worst
        # the four cuts that free the cell, (share of the footprint removed, side, new value);
        # sides index (x0, x1, z0, z1)
        foot = (x0, x1, z0, z1)
        cuts = [
            ((x + clearance - x0) / (x1 - x0), 0, x + clearance),
            ((x1 - (x - clearance)) / (x1 - x0), 1, x - clearance),
            ((z + clearance - z0) / (z1 - z0), 2, z + clearance),
            ((z1 - (z - clearance)) / (z1 - z0), 3, z - clearance),
        ]
        done = False
        for _share, side, v in sorted(cuts):
            cut = foot[:side] + (v,) + foot[side + 1 :]
            if cut[1] - cut[0] >= MIN_CLIPPED_SIDE_M and cut[3] - cut[2] >= MIN_CLIPPED_SIDE_M:
                x0, x1, z0, z1 = cut
                done = True
                break
        if not done:
            cells = [c for c in cells if c != worst]
    return Box((x0, y0, z0), (x1, y1, z1))


@dataclass
class FloorPlanKnowledge:
    floor_plan: str
    statics: dict[str, StaticObject]
    reachable: set[tuple[int, int]]  # grid cells (x/0.25, z/0.25)
    doorless: set[str] = field(default_factory=set)  # openable class, but used unopened: no door
    interaction_poses: dict[str, tuple[float, float, int, int]] = field(default_factory=dict)


class FloorPlans(Mapping[str, FloorPlanKnowledge]):
    """Each floor plan's knowledge, built from its trajectories the first time it is asked for and
    kept: an eval of a few episodes, or one episode the controller runs, needs a few floor plans
    of a split, and building all of a train holdout's (100 of them) took 34 s."""

    def __init__(self, trajectories: dict[str, list[Trajectory]], build: Callable[[str, list], FloorPlanKnowledge]):
        self._trajectories, self._build = trajectories, build
        self._built: dict[str, FloorPlanKnowledge] = {}
        self._lock = threading.Lock()  # a controller's episodes may ask from more than one thread

    def __getitem__(self, floor_plan: str) -> FloorPlanKnowledge:
        with self._lock:
            if floor_plan not in self._built:
                self._built[floor_plan] = self._build(floor_plan, self._trajectories[floor_plan])
            return self._built[floor_plan]

    def __iter__(self) -> Iterator[str]:
        return iter(self._trajectories)

    def __len__(self) -> int:
        return len(self._trajectories)


class KnowledgeBase:
    """Floor-plan knowledge for every floor plan of a data directory, each built once, when first
    needed (FloorPlans)."""

    def __init__(
        self,
        data_dir: Path,
        alfred_root: Path,
        ontology: Ontology,
        cache_dir: Path | None = None,
        train: TrainKnowledge | None = None,
        trajectories: list[Trajectory] | None = None,
    ):
        self.ontology = ontology
        self.train = (
            train if train is not None else load_train_knowledge(TrainingSplit.of(alfred_root), ontology, cache_dir)
        )
        self.priors = self.train.priors
        self.alfred_root = Path(alfred_root)
        trajs = trajectories if trajectories is not None else [load_trajectory(p) for p in find_trajectories(data_dir)]
        by_fp: dict[str, list[Trajectory]] = defaultdict(list)
        for t in trajs:
            by_fp[t.floor_plan].append(t)
        self.floor_plans = FloorPlans(dict(sorted(by_fp.items())), self._build)

    def prior(self, cls: str) -> ReceptaclePrior:
        if cls in self.ontology.movable_receptacles:
            return MOVABLE_PRIOR
        return self.priors.get(cls, DEFAULT_PRIOR)

    def max_cost(self, receptacle_cls: str) -> float:
        """The least likely placement still believed. Inside a closed receptacle hides an
        object, so that takes a confident match; on a surface is cheap to get wrong."""
        return 0.15 if receptacle_cls in self.ontology.openable else 0.5

    def accepts(self, receptacle_cls: str, object_cls: str) -> bool:
        """Whether the world lets an object be put in a receptacle."""
        return (
            self.ontology.accepts(receptacle_cls, object_cls)
            or (object_cls, receptacle_cls) in self.train.extra_accepts
        )

    def is_static(self, cls: str) -> bool:
        return cls not in self.ontology.pickupable and cls not in self.ontology.movable_receptacles

    def _build(self, fp: str, trajs: list[Trajectory]) -> FloorPlanKnowledge:
        layout = load_layout(self.alfred_root, fp)
        statics: dict[str, StaticObject] = {}

        def add(oid: str) -> None:
            cls = class_of(oid)
            if not self.is_static(cls) or any(same_object(s.id, oid) for s in statics.values()):
                return  # known, perhaps under other rounding
            statics[oid] = StaticObject(oid, cls, np.array(pivot_of(oid)))

        def add_named(cls: str, pivot: np.ndarray) -> None:
            """A receptacle a plan names by class and position only."""
            if not self.is_static(cls):
                return
            for s in statics.values():
                if s.cls != cls:
                    continue
                if np.max(np.abs(s.pivot - pivot)) <= 0.011:
                    return
                # a basin named by its own position, known by its sink's compound id
                if s.id.count("|") > 3 and s.pivot is s.id_pivot and math.hypot(*(s.pivot - pivot)[[0, 2]]) <= 0.75:
                    s.pivot = pivot
                    return
            oid = format_id(cls, *pivot)
            statics[oid] = StaticObject(oid, cls, pivot)

        for oid in sorted(layout.receptacle_poses):
            add(oid)
        reachable = {grid_cell(x, z) for x, z in layout.reachable}
        reachable |= {grid_cell(x, z) for x, z, _r, _h in layout.receptacle_poses.values()}
        for t in trajs:
            for oid in sorted(_named_ids(t)):
                add(oid)
            for step in t.high_pddl:
                named = named_receptacle(step.planner_action)
                if named:
                    add_named(*named)
            reachable |= {grid_cell(x, z) for x, z in agent_path(t)}
        know = FloorPlanKnowledge(fp, statics, reachable, interaction_poses=dict(layout.receptacle_poses))
        know.doorless = self._doorless(know, trajs)
        self._fit_boxes(know, trajs)
        return know

    def _static_at(self, know: FloorPlanKnowledge, cls: str, pivot: np.ndarray) -> StaticObject | None:
        for s in know.statics.values():
            if s.cls == cls and np.max(np.abs(s.pivot - pivot)) <= 0.011:
                return s
        return None

    def _doorless(self, know: FloorPlanKnowledge, trajs: list[Trajectory]) -> set[str]:
        """Openable-class receptacles that a demonstration used without opening: THOR has
        doorless cabinets the class list cannot tell apart."""
        out: set[str] = set()
        openable = self.ontology.openable
        for t in trajs:
            opened: set[str] = set()
            for a in t.low_actions:
                if a.action == "OpenObject":
                    opened.add(a.object_id)
                elif a.action == "PutObject" and class_of(a.receptacle_object_id) in openable:
                    s = self._static_at(
                        know, class_of(a.receptacle_object_id), np.array(pivot_of(a.receptacle_object_id))
                    )
                    if s and a.receptacle_object_id not in opened and s.id not in opened:
                        out.add(s.id)
            opened.clear()
            for step in t.high_pddl:
                pa = step.planner_action
                if pa.get("action") == "OpenObject":
                    opened.add(pa.get("objectId", ""))
                named = named_receptacle(pa) if pa.get("action") == "PickupObject" else None
                if named and named[0] in openable:
                    s = self._static_at(know, *named)
                    if s and s.id not in opened and not self._opened_before(t, step.high_idx, s):
                        out.add(s.id)
        return out

    @staticmethod
    def _opened_before(t: Trajectory, high_idx: int, s: StaticObject) -> bool:
        for a in t.low_actions:
            if a.high_idx > high_idx:
                break
            if (
                a.action == "OpenObject"
                and class_of(a.object_id) == s.cls
                and np.max(np.abs(np.array(pivot_of(a.object_id)) - s.pivot)) <= 0.011
            ):
                return True
        return False

    def _fit_boxes(self, know: FloorPlanKnowledge, trajs: list[Trajectory]) -> None:
        receptacles = [s for s in know.statics.values() if s.cls in self.ontology.receptacles]
        contents: dict[str, list[tuple[str, np.ndarray]]] = defaultdict(list)
        for t in trajs:
            for pose in t.scene.object_poses:
                p = np.array([pose.x, pose.y, pose.z])
                best, cost = None, math.inf
                for r in receptacles:
                    c = receptacle_cost(pose.object_class, p, r.cls, r.pivot, None, self.prior(r.cls), self.ontology)
                    if c < cost:
                        best, cost = r, c
                if best is not None and cost < self.max_cost(best.cls):
                    contents[best.id].append((pose.object_class, p))
        for s in know.statics.values():
            if s.cls in self.ontology.receptacles:
                s.box = _fit_box(s, contents[s.id], self.prior(s.cls))
            else:
                w, h, d = size_of(s.cls)
                lift = h / 2 if s.cls in ("DeskLamp", "FloorLamp") else 0.0
                s.box = Box.around(s.pivot + np.array([0, lift, 0]), (w, h, d))
        centres = [(cx * GRID_M, cz * GRID_M) for cx, cz in sorted(know.reachable)]
        for s in know.statics.values():
            s.box = clear_of_cells(s.box, centres)


def named_receptacle(step_planner_action: dict) -> tuple[str, np.ndarray] | None:
    """The receptacle an expert PickupObject step picked from: (class, pivot)."""
    rc = step_planner_action.get("coordinateReceptacleObjectId")
    if not rc:
        return None
    cls, coords = rc
    return cls, np.array([coords[0], coords[4], coords[2]]) / 4


def load_split(
    data_dir: Path,
    alfred_root: Path,
    cache_dir: Path | None,
    progress: bool = False,
    held_out: frozenset[str] = frozenset(),
):
    """Every trajectory under data_dir and the knowledge of its floor plans, read once.

    held_out is the floor-plan holdout (data_dir is then the train split): only the trajectories
    of those floor plans are the split's, and the receptacle priors are learned without them,
    so the world of a held-out floor plan is inferred as an unseen one's is."""
    from tqdm import tqdm

    from ..common.alfred import load_ontology

    paths = find_trajectories(data_dir)
    if not paths:
        raise FileNotFoundError(f"no traj_data.json under {data_dir}")
    trajs = [load_trajectory(p) for p in tqdm(paths, desc="load", unit="traj", disable=not progress)]
    if held_out:
        trajs = [t for t in trajs if t.floor_plan in held_out]
        if not trajs:
            raise ValueError(f"no trajectory under {data_dir} is in the floor plans held out")
    ontology = load_ontology(alfred_root)
    train = load_train_knowledge(TrainingSplit.of(alfred_root, held_out), ontology, cache_dir)
    kb = KnowledgeBase(data_dir, alfred_root, ontology, cache_dir=cache_dir, train=train, trajectories=trajs)
    return trajs, kb
