"""Building one episode's world from a trajectory directory: the knowledge of its floor plan
comes from the data directory the trajectory lies in (its split)."""

from __future__ import annotations

from pathlib import Path

import cv2

from ..common.alfred import load_ontology
from ..common.alfred.loader import TRAJ_FILE, find_trajectories, load_trajectory
from ..common.config import Config
from .knowledge import KnowledgeBase, agent_path
from .render import topdown
from .world import World


def split_dir_of(traj_path: Path) -> Path:
    """The data directory a trajectory belongs to: the nearest ancestor holding others of
    the same floor plan, else its own directory. (Released layout: <split>/<task>/<trial>.)"""
    traj_path = traj_path if traj_path.name == TRAJ_FILE else traj_path / TRAJ_FILE
    parents = list(traj_path.parents)
    return parents[2] if len(parents) > 2 and len(find_trajectories(parents[2])) > 1 else traj_path.parent


def world_for(traj_path: Path, config: Config) -> World:
    traj = load_trajectory(traj_path)
    data_dir = split_dir_of(Path(traj.path))
    peers = [load_trajectory(p) for p in find_trajectories(data_dir)]
    same_plan = [t for t in peers if t.floor_plan == traj.floor_plan]
    kb = KnowledgeBase(
        data_dir,
        config.alfred_path,
        load_ontology(config.alfred_path),
        cache_dir=config.cache_path,
        trajectories=same_plan,
    )
    return World(traj, kb)


def draw_scene(traj_path: Path, config: Config, out: Path, after_expert: bool = False) -> None:
    world = world_for(traj_path, config)
    path = None
    if after_expert:
        for a in world.traj.low_actions:
            world.step(a.action, a.object_id, a.receptacle_object_id)
        path = agent_path(world.traj)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), topdown(world, path=path)):
        raise ValueError(f"cannot write {out}")
