"""Shared access to the real ALFRED data in ../shared for tests."""
from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from services.common.alfred import TASK_TYPES, find_trajectories, load_ontology, load_trajectory
from services.common.config import load_config

ALFRED_ROOT = load_config(None).alfred_path
VALID_SEEN = ALFRED_ROOT / "json_2.1.0" / "valid_seen"
CACHE = Path(__file__).resolve().parents[1] / ".htnlift" / "cache"

needs_alfred = pytest.mark.skipif(not VALID_SEEN.is_dir(), reason=f"ALFRED data not found at {ALFRED_ROOT}")


@lru_cache(maxsize=1)
def valid_seen():
    return [load_trajectory(p) for p in find_trajectories(VALID_SEEN)]


@lru_cache(maxsize=1)
def knowledge():
    from services.controller.sim.knowledge import KnowledgeBase
    return KnowledgeBase(VALID_SEEN, ALFRED_ROOT, load_ontology(ALFRED_ROOT), cache_dir=CACHE, trajectories=valid_seen())


def first_of(task_type: str, pred=lambda t: True):
    return next(t for t in valid_seen() if t.task_type == task_type and pred(t))


def world_of(traj):
    from services.controller.sim.world import World
    return World(traj, knowledge())


def face(world, obj, max_range: float = 1.2) -> bool:
    """Teleport the agent (a test's privilege) to a reachable cell from which obj is visible."""
    from services.controller.sim.knowledge import GRID_M
    a = world.state.agent
    cells = sorted(world.know.reachable, key=lambda c: math.hypot(c[0] * GRID_M - obj.pos[0], c[1] * GRID_M - obj.pos[2]))
    for cx, cz in cells[:12]:
        a.x, a.z = cx * GRID_M, cz * GRID_M
        yaw = math.degrees(math.atan2(obj.pos[0] - a.x, obj.pos[2] - a.z))
        a.rotation = (round(yaw / 90) * 90) % 360
        for h in (30, 45, 60, 15, 0, -15, -30):
            a.horizon = h
            if world.visible(obj) and world.distance(obj) <= max_range:
                return True
    return False


def by_class(world, cls):
    return [o for o in world.state.objects.values() if o.cls == cls]
