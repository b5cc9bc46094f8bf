"""`htnlift map-eval`: for each trajectory under a directory, the agent starts where the episode
starts, explores (random or frontier) for N steps through the agent interface, and every
frame goes into a semantic map. Scored after the fact against the simulator's truth: whether
the goal object and the goal receptacle (or lamp, or movable receptacle) are in the map's
inventory (the dissertation's measure), how far each mapped instance is from the nearest true
object of its class, the share of the reachable floor seen, and the time of a map update.
Frames are perceived as in episodes (`--perception`); `--noise` replaces some of the noisy
perception's parameters (sim/perception.py)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..common.alfred import load_ontology
from ..controller.policy.exploration import explore
from ..sim.agent import AgentInterface
from ..sim.knowledge import GRID_M, load_split
from ..sim.perception import NoisyPerception, perception_with
from ..sim.world import World
from ..vision.mapping import MapFeed, SemanticMap, render_png

CHECKPOINT_EVERY = 25
LOCATED_M = 0.5  # a target is located when a mapped instance of its class is this near a true one


def goal_classes(traj) -> list[str]:
    p = traj.pddl_params
    return [c for c in (p.object_target, p.parent_target, p.mrecep_target, p.toggle_target) if c]


def _pct(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 4) if values else None


def map_episode(
    traj,
    kb,
    ontology,
    explore_kind: str,
    steps: int,
    seed: int = 0,
    png: Path | None = None,
    perception: NoisyPerception | None = None,
) -> dict:
    world = World(traj, kb)
    agent = AgentInterface(world, render=True, perception=perception)
    classes = sorted(ontology.world_classes)
    start = agent.last.pose
    smap = SemanticMap(classes, (start.x, start.z))
    feed = MapFeed(smap)  # the ground truth of the frame as perceived: noisy perception's errors are in it
    reachable = np.array(sorted(world.know.reachable), dtype=np.float64) * GRID_M  # (x, z) of the floor grid
    wanted = goal_classes(traj)
    receptacles, placeable = ontology.receptacles, ontology.pickupable | ontology.movable_receptacles
    checkpoints = []

    def coverage() -> float:
        _, explored = feed.layers()
        hits = 0
        for x, z in reachable:
            r, c = feed.frame.cell(x, z)
            hits += feed.frame.inside(r, c) and bool(explored[r, c])
        return hits / max(len(reachable), 1)

    def seen_classes() -> set[str]:
        grid = smap.grid[: len(classes)].reshape(len(classes), -1).max(axis=1)
        return {classes[i] for i in np.nonzero(grid)[0]}

    def on_step(trace) -> None:
        if trace.steps % CHECKPOINT_EVERY == 0:
            have = seen_classes()
            checkpoints.append(
                {
                    "step": trace.steps,
                    "coverage": round(coverage(), 4),
                    "targets_found": all(c in have for c in wanted),
                    "classes_found": len(have),
                }
            )

    trace = explore(explore_kind, agent, feed, steps, seed, on_step)
    final = {
        "coverage": round(coverage(), 4),
        "targets_found": all(c in seen_classes() for c in wanted),
        "classes_found": len(seen_classes()),
    }
    last = checkpoints[-1]["step"] if checkpoints else 0
    for s in range(last + CHECKPOINT_EVERY, steps + 1, CHECKPOINT_EVERY):  # a finished run keeps its map
        checkpoints.append({"step": s, **final})
    inventory = smap.objects(receptacles, placeable)
    have = {o.object_class for o in inventory}
    truth: dict[str, list[tuple[float, float]]] = {}
    for o in world.state.objects.values():
        truth.setdefault(o.cls, []).append((float(o.pos[0]), float(o.pos[2])))
    errors = []
    nearest: dict[str, float] = {}  # class -> the best mapped instance's distance to a true one
    for o in inventory:
        pts = truth.get(o.object_class)
        if pts:
            errors.append(float(min(np.hypot(o.x - x, o.z - z) for x, z in pts)))
            nearest[o.object_class] = min(nearest.get(o.object_class, np.inf), errors[-1])
    located = all(nearest.get(c, np.inf) <= LOCATED_M for c in wanted)
    if png is not None:
        render_png(smap, png, trace.positions)
    return {
        "trajectory": traj.path,
        "task_type": traj.task_type,
        "targets": wanted,
        "targets_found": all(c in have for c in wanted),
        "targets_located": located,
        "missing": [c for c in wanted if c not in have],
        "instances": len(inventory),
        "position_errors_m": errors,
        "coverage": round(coverage(), 4),
        "steps": trace.steps,
        "frame_ms": feed.update_ms,
        "checkpoints": checkpoints,
    }


def map_eval(
    data_dir: Path,
    alfred_root: Path,
    cache_dir: Path | None,
    explore_kind: str = "frontier",
    steps: int = 300,
    noise: str = "",
    limit: int | None = None,
    seed: int = 0,
    png_dir: Path | None = None,
    pngs: int = 5,
    progress: bool = True,
    perception: str = "gt",
) -> dict:
    from tqdm import tqdm

    if (noise or "").strip():
        perception = "noisy"  # --noise overrides the noisy perception's parameters
    sensing = perception_with(perception, noise, seed)  # before loading anything: a bad override fails at once
    ontology = load_ontology(alfred_root)
    trajs, kb = load_split(data_dir, alfred_root, cache_dir)
    if limit is not None and limit < len(trajs):
        stride = len(trajs) / limit
        trajs = [trajs[int(i * stride)] for i in range(limit)]
    t0 = time.perf_counter()
    episodes = []
    for i, traj in enumerate(tqdm(trajs, desc=f"map-eval {explore_kind}", unit="ep", disable=not progress)):
        png = png_dir / f"map-{i:03d}.png" if png_dir is not None and i < pngs else None
        episodes.append(map_episode(traj, kb, ontology, explore_kind, steps, seed + i, png, sensing))
    errors = [e for ep in episodes for e in ep["position_errors_m"]]
    frame_ms = [t for ep in episodes for t in ep["frame_ms"]]
    by_type: dict[str, list[bool]] = {}
    for ep in episodes:
        by_type.setdefault(ep["task_type"], []).append(ep["targets_found"])
    curve = {}
    for ep in episodes:
        for c in ep["checkpoints"]:
            row = curve.setdefault(c["step"], {"coverage": [], "targets_found": []})
            row["coverage"].append(c["coverage"])
            row["targets_found"].append(c["targets_found"])
    missing: dict[str, int] = {}
    for ep in episodes:
        for c in ep["missing"]:
            missing[c] = missing.get(c, 0) + 1
    n = len(episodes)
    return {
        "episodes": n,
        "explore": explore_kind,
        "steps": steps,
        "noise": noise or "none",
        "perception": perception,
        "data": str(data_dir),
        "targets_found_rate": round(sum(ep["targets_found"] for ep in episodes) / n, 4),
        "targets_located_rate": round(sum(ep["targets_located"] for ep in episodes) / n, 4),
        "by_task_type": {
            t: {"episodes": len(v), "targets_found_rate": round(sum(v) / len(v), 4)} for t, v in sorted(by_type.items())
        },
        "position_error_m": {"p50": _pct(errors, 50), "p90": _pct(errors, 90), "instances": len(errors)},
        "coverage": round(float(np.mean([ep["coverage"] for ep in episodes])), 4),
        "frame_ms": {"p50": _pct(frame_ms, 50), "p95": _pct(frame_ms, 95)},
        "by_step": {
            s: {
                "coverage": round(float(np.mean(v["coverage"])), 4),
                "targets_found_rate": round(float(np.mean(v["targets_found"])), 4),
            }
            for s, v in sorted(curve.items())
        },
        "most_missed": dict(sorted(missing.items(), key=lambda kv: -kv[1])[:10]),
        "seconds": round(time.perf_counter() - t0, 1),
        "episodes_detail": [
            {k: v for k, v in ep.items() if k not in ("frame_ms", "position_errors_m", "checkpoints")}
            for ep in episodes
        ],
    }
