"""Shared access to the real ALFRED data in ../shared for tests."""

from __future__ import annotations

import shutil
from collections import defaultdict
from functools import lru_cache
from pathlib import Path

import pytest

from htnlift.common.alfred import find_trajectories, load_ontology, load_trajectory
from htnlift.common.config import load_config

ALFRED_ROOT = load_config(None).alfred_path
VALID_SEEN = ALFRED_ROOT / "json_2.1.0" / "valid_seen"
CACHE = Path(__file__).resolve().parents[1] / ".htnlift" / "cache"

needs_alfred = pytest.mark.skipif(not VALID_SEEN.is_dir(), reason=f"ALFRED data not found at {ALFRED_ROOT}")


@lru_cache(maxsize=1)
def valid_seen():
    return [load_trajectory(p) for p in find_trajectories(VALID_SEEN)]


@lru_cache(maxsize=1)
def knowledge():
    from htnlift.sim.knowledge import KnowledgeBase

    return KnowledgeBase(
        VALID_SEEN, ALFRED_ROOT, load_ontology(ALFRED_ROOT), cache_dir=CACHE, trajectories=valid_seen()
    )


def first_of(task_type: str, pred=lambda t: True):
    return next(t for t in valid_seen() if t.task_type == task_type and pred(t))


def world_of(traj):
    from htnlift.sim.world import World

    return World(traj, knowledge())


def face(world, obj, max_range: float = 1.2) -> bool:
    """Teleport the agent (a test's privilege) to a reachable cell from which obj is visible."""
    from htnlift.common.goal import FormalGoal
    from htnlift.sim.oracle import Oracle

    return Oracle(world, FormalGoal("pick_and_place_simple", obj.cls)).teleport_to_view(obj.id, max_range)


def by_class(world, cls):
    return [o for o in world.state.objects.values() if o.cls == cls]


def copy_train_sample(root: Path, per_type: int) -> Path:
    """The first `per_type` train demonstrations of each task type, copied under opaque names
    (d001/traj_data.json, ...) into root."""
    counts: dict[str, int] = defaultdict(int)
    for p in find_trajectories(ALFRED_ROOT / "json_2.1.0" / "train"):
        t = p.parent.parent.name.split("-")[0]
        if counts[t] < per_type:
            counts[t] += 1
            d = root / f"d{sum(counts.values()):03d}"
            d.mkdir()
            shutil.copy(p, d / "traj_data.json")
        if len(counts) == 7 and all(v >= per_type for v in counts.values()):
            break
    return root
