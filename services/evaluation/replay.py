"""Replay the expert's low-level actions of every trajectory in the simulator and score them
(`htnlift replay`). Also measures how often the world's inferred starting receptacle of each
object agrees with the receptacle the expert plan picks it from."""

from __future__ import annotations

import random
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..common.alfred import Trajectory
from ..common.goal import FormalGoal
from ..sim.goals import goal_conditions
from ..sim.knowledge import KnowledgeBase, load_split, named_receptacle
from ..sim.world import World


@dataclass
class EpisodeReplay:
    episode: str
    task_type: str
    success: bool
    goal_conditions_met: int
    goal_conditions_total: int
    steps: int
    failures: list[dict] = field(default_factory=list)  # first failures: step, action, reason, object
    inference_checked: int = 0
    inference_agreed: int = 0
    inference_misses: list[dict] = field(default_factory=list)


def inference_agreement(world: World, traj: Trajectory) -> tuple[int, int, list[dict]]:
    """(checked, agreed, misses) over the plan's first pickups of whole objects."""
    checked = agreed = 0
    misses = []
    touched: set[str] = set()
    for step in traj.high_pddl:
        pa = step.planner_action
        if pa.get("action") != "PickupObject":
            continue
        oid = world.resolve(pa.get("objectId", "")) if pa.get("objectId", "").count("|") == 3 else None
        named = named_receptacle(pa)
        if oid is None or named is None or oid in touched:
            continue
        touched.add(oid)
        checked += 1
        parent_id = world.initial_parents.get(oid)
        parent = world.state.objects.get(parent_id) if parent_id else None
        cls, pivot = named
        # a movable receptacle may have moved before its contents are picked: compare the class then
        ok = (
            parent is not None
            and parent.cls == cls
            and (not parent.static or float(np.max(np.abs(parent.pivot - pivot))) <= 0.06)
        )
        agreed += ok
        if not ok:
            misses.append({"object": oid, "inferred": parent_id or "", "named": f"{cls}@{np.round(pivot, 2).tolist()}"})
    return checked, agreed, misses


def replay_trajectory(traj: Trajectory, kb: KnowledgeBase, render: bool = False) -> EpisodeReplay:
    world = World(traj, kb)
    renderer = None
    if render:
        from ..sim.render import Renderer

        renderer = Renderer(world)
    checked, agreed, misses = inference_agreement(world, traj)
    failures = []
    for i, a in enumerate(traj.low_actions):
        r = world.step(a.action, a.object_id, a.receptacle_object_id)
        if renderer is not None:
            renderer.render()
        if not r.success and len(failures) < 3:
            failures.append(
                {"step": i, "action": a.action, "reason": r.reason, "object": a.receptacle_object_id or a.object_id}
            )
    score = goal_conditions(FormalGoal.from_trajectory(traj), world)
    return EpisodeReplay(
        traj.path,
        traj.task_type,
        score.success,
        score.met,
        score.total,
        len(traj.low_actions),
        failures,
        checked,
        agreed,
        misses,
    )


def replay(
    data_dir: Path,
    alfred_root: Path,
    cache_dir: Path | None,
    limit: int | None = None,
    sample: int | None = None,
    seed: int = 0,
    render: bool = False,
    progress: bool = True,
) -> dict:
    t0 = time.perf_counter()
    trajs, kb = load_split(data_dir, alfred_root, cache_dir, progress)
    chosen = trajs
    if sample is not None and sample < len(trajs):
        chosen = random.Random(seed).sample(trajs, sample)
    if limit is not None:
        chosen = chosen[:limit]
    for floor_plan in sorted({t.floor_plan for t in chosen}):
        kb.floor_plans[floor_plan]  # built when first asked for: in the setup, not in the steps timed
    setup_s = time.perf_counter() - t0
    episodes = []
    t0 = time.perf_counter()
    for traj in tqdm(chosen, desc="replay", unit="ep", disable=not progress):
        episodes.append(replay_trajectory(traj, kb, render=render))
    elapsed = time.perf_counter() - t0
    return summarize(episodes, elapsed, setup_s, render)


def summarize(episodes: list[EpisodeReplay], elapsed_s: float, setup_s: float, render: bool) -> dict:
    by_type: dict[str, list[EpisodeReplay]] = defaultdict(list)
    for e in episodes:
        by_type[e.task_type].append(e)
    steps = sum(e.steps for e in episodes)
    failed = [e for e in episodes if not e.success]
    causes = Counter(
        (f["action"], f["reason"]) if e.failures else ("goal", "conditions-unmet")
        for e in failed
        for f in (e.failures[:1] or [{}])
    )
    checked = sum(e.inference_checked for e in episodes)
    agreed = sum(e.inference_agreed for e in episodes)
    n = len(episodes)
    return {
        "episodes": n,
        "success_rate": sum(e.success for e in episodes) / n if n else 0.0,
        "goal_condition_rate": (sum(e.goal_conditions_met / e.goal_conditions_total for e in episodes) / n)
        if n
        else 0.0,
        "by_task_type": {
            t: {"episodes": len(es), "success_rate": sum(e.success for e in es) / len(es)}
            for t, es in sorted(by_type.items())
        },
        "failures": [
            {
                "episode": e.episode,
                **(
                    e.failures[0]
                    if e.failures
                    else {
                        "step": e.steps,
                        "action": "End",
                        "reason": f"goal conditions {e.goal_conditions_met}/{e.goal_conditions_total}",
                    }
                ),
            }
            for e in failed
        ],
        "failure_causes": {f"{a}: {r}": c for (a, r), c in causes.most_common()},
        "steps_per_second": steps / elapsed_s if elapsed_s else 0.0,
        "rendered": render,
        "primitive_steps": steps,
        "seconds": round(elapsed_s, 2),
        "setup_seconds": round(setup_s, 2),
        "receptacle_inference": {
            "checked": checked,
            "agreed": agreed,
            "agreement": agreed / checked if checked else 0.0,
            "misses": [m | {"episode": e.episode} for e in episodes for m in e.inference_misses][:50],
        },
    }
