"""Scene layouts: reachable agent positions, object classes present, receptacles with an
agent pose from which each can be reached."""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class FloorPlanLayout:
    floor_plan: str
    reachable: np.ndarray  # (K, 2) x, z metres on the 0.25 m grid
    object_classes: frozenset[str]
    receptacle_poses: dict[str, tuple[float, float, int, int]]  # id -> (x, z, rotation, horizon)


@lru_cache(maxsize=256)
def load_layout(alfred_root: Path, floor_plan: str) -> FloorPlanLayout:
    base = Path(alfred_root) / "layouts"
    npy = base / f"{floor_plan}-layout.npy"
    try:
        reachable = np.load(npy)
        classes = json.loads((base / f"{floor_plan}-objects.json").read_text())
        openable = json.loads((base / f"{floor_plan}-openable.json").read_text())
    except FileNotFoundError as exc:
        raise FileNotFoundError(f"layout of {floor_plan} missing: {exc.filename}") from None
    if reachable.ndim != 2 or reachable.shape[1] != 2:
        raise ValueError(f"{npy}: expected a (K, 2) array, got shape {reachable.shape}")
    poses = {k: (float(v[0]), float(v[1]), int(v[2]), int(v[3])) for k, v in openable.items()}
    return FloorPlanLayout(floor_plan, reachable.astype(np.float64), frozenset(classes), poses)


def scene_classes(traj, alfred_root: Path) -> tuple[str, ...]:
    """What a robot would know of a trajectory's scene after looking around: each object
    instance's class (one entry per instance, so counts matter), and the fixed receptacles of
    the floor plan."""
    instances = [p.object_class for p in traj.scene.object_poses]
    try:
        fixed = sorted(load_layout(Path(alfred_root), traj.floor_plan).object_classes - set(instances))
    except FileNotFoundError:
        fixed = []
    return tuple(instances) + tuple(fixed)
