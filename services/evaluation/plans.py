"""`htnlift plan-eval`: for each trajectory, the oracle's scene and the ground-truth goal make a
problem; the plan is executed in the simulator (navigation by teleport to the target) and the
episode scored with ALFRED's goal conditions."""

from __future__ import annotations

import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..common.alfred import Trajectory
from ..common.goal import FormalGoal
from ..planner.backends import PLAN, TIMEOUT
from ..planner.engine import PlannerEngine, PlanOutcome
from ..planner.problem import SLICED_SUFFIX
from ..sim.knowledge import KnowledgeBase, load_split
from ..sim.oracle import Oracle
from ..sim.world import World


@dataclass
class StepFailure:
    step: int
    action: str
    target: str
    reason: str


def execute_by_teleport(oracle: Oracle, steps) -> StepFailure | None:
    """Run a plan's (action, scene ids) steps in the world; None when every step succeeded."""
    world = oracle.world
    assigned: dict[str, str] = {}  # slice placeholder -> the piece it stands for, once chosen

    def concrete(target: str) -> str:
        """A slice placeholder `<whole id>|<Class>Sliced` names one piece of that whole."""
        if target in assigned:
            return assigned[target]
        if target in world.state.objects or SLICED_SUFFIX not in target.rsplit("|", 1)[-1]:
            return target
        taken = set(assigned.values())
        pieces = sorted(oid for oid in world.state.objects if oid.startswith(target + "_") and oid not in taken)
        if not pieces:
            return target
        assigned[target] = pieces[0]
        return pieces[0]

    for i, (action, args) in enumerate(steps):
        target = concrete(args[0]) if args else ""
        if action == "GotoLocation":
            place = target
            while (
                place in world.state.objects
                and world.hidden(world.state.objects[place])
                and world.state.objects[place].parent
            ):  # inside a closed receptacle: go to the receptacle
                place = world.state.objects[place].parent
            if place and not oracle.teleport_to_view(place):
                return StepFailure(i, action, target, "no reachable place from which it is visible")
            continue
        if action == "PickupObject" and target not in world.state.objects:
            return StepFailure(i, action, target, "nothing to pick up")
        acted_on = concrete(args[1]) if action == "PutObject" else target
        obj = world.state.objects.get(acted_on)
        if obj is not None and not world.visible(obj):
            oracle.teleport_to_view(acted_on)  # the last GotoLocation may have faced a neighbour
        r = world.step(action, object_id=target, receptacle_id=acted_on if action == "PutObject" else "")
        if not r.success:
            return StepFailure(i, action, acted_on, r.reason)
    return None


@dataclass
class EpisodeResult:
    episode: str
    task_type: str
    outcome: str
    reason: str
    success: bool
    search_seconds: float
    domain: str
    steps: int
    failure: dict | None = field(default=None)


def evaluate_trajectory(
    traj: Trajectory, kb: KnowledgeBase, engine: PlannerEngine, backend: str, timeout_s: float
) -> EpisodeResult:
    world = World(traj, kb)
    oracle = Oracle(world, FormalGoal.from_trajectory(traj))
    out: PlanOutcome = engine.plan(
        FormalGoal.from_trajectory(traj), oracle.scene_description(), backend=backend, timeout_s=timeout_s
    )
    failure = None
    success = False
    if out.outcome == PLAN:
        fail = execute_by_teleport(oracle, out.steps)
        failure = vars(fail) if fail else None
        success = oracle.score().success
    return EpisodeResult(
        traj.path,
        traj.task_type,
        out.outcome,
        out.reason,
        success,
        out.search_seconds,
        out.domain,
        len(out.steps),
        failure,
    )


def plan_eval(
    engine: PlannerEngine,
    data_dir: Path,
    alfred_root: Path,
    cache_dir: Path | None,
    backend: str,
    timeout_s: float,
    limit: int | None = None,
    progress: bool = True,
) -> dict:
    trajs, kb = load_split(data_dir, alfred_root, cache_dir)
    chosen = trajs[:limit] if limit else trajs
    results = []
    t0 = time.perf_counter()
    for traj in tqdm(chosen, desc="plan-eval", unit="ep", disable=not progress):
        results.append(evaluate_trajectory(traj, kb, engine, backend, timeout_s))
    return summarize(results, timeout_s, backend, engine, time.perf_counter() - t0)


def summarize(
    results: list[EpisodeResult], timeout_s: float, backend: str, engine: PlannerEngine, elapsed: float
) -> dict:
    by_type: dict[str, list[EpisodeResult]] = defaultdict(list)
    for r in results:
        by_type[r.task_type].append(r)
    secs = np.array([r.search_seconds for r in results]) if results else np.zeros(1)
    n = len(results)
    return {
        "episodes": n,
        "backend": backend or getattr(engine, "default_backend", ""),
        "domains_version": engine.registry.version.version if engine.registry.version else "",
        "timeout_s": timeout_s,
        "success_rate": sum(r.success for r in results) / n if n else 0.0,
        "by_task_type": {
            t: {
                "episodes": len(rs),
                "success_rate": sum(r.success for r in rs) / len(rs),
                "outcomes": dict(Counter(r.outcome for r in rs)),
            }
            for t, rs in sorted(by_type.items())
        },
        "outcomes": dict(Counter(r.outcome for r in results)),
        "search_seconds": {
            "p50": float(np.percentile(secs, 50)),
            "p95": float(np.percentile(secs, 95)),
            "p99": float(np.percentile(secs, 99)),
            "max": float(secs.max()),
        },
        "overruns": sum(r.search_seconds > timeout_s + 1.0 for r in results),
        "timeouts": sum(r.outcome == TIMEOUT for r in results),
        "failures": [
            {"episode": r.episode, "outcome": r.outcome, "reason": r.reason, "execution": r.failure}
            for r in results
            if not r.success
        ][:200],
        "seconds": round(elapsed, 1),
    }
