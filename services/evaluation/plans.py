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
from .start_states import RECORDED, START_STATES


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
            if target and target == world.state.holding:
                continue  # going to what is in hand goes nowhere (a recipe for a start holding it)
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
    start_state: str = RECORDED


def evaluate_trajectory(
    traj: Trajectory,
    kb: KnowledgeBase,
    engine: PlannerEngine,
    backend: str,
    timeout_s: float,
    start_state: str = RECORDED,
) -> EpisodeResult | None:
    """Plan the trajectory's goal from its start (or from one of START_STATES made from it),
    execute and score; None when the scene cannot have that start state."""
    world = World(traj, kb)
    goal = FormalGoal.from_trajectory(traj)
    oracle = Oracle(world, goal)
    if start_state != RECORDED and not START_STATES[start_state](oracle, goal):
        return None
    out: PlanOutcome = engine.plan(goal, oracle.scene_description(), backend=backend, timeout_s=timeout_s)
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
        start_state,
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
    start_states: bool = False,
    held_out: frozenset[str] = frozenset(),
) -> dict:
    """Every trajectory under data_dir (with held_out, those of the held-out floor plans of the
    train split), planned from its start; with start_states, also from each start state of
    START_STATES its scene can have (the summary's `start_states` gives success by each)."""
    trajs, kb = load_split(data_dir, alfred_root, cache_dir, held_out=held_out)
    chosen = trajs[:limit] if limit else trajs
    states = [RECORDED] + (list(START_STATES) if start_states else [])
    results, varied = [], []
    t0 = time.perf_counter()
    for traj in tqdm(chosen, desc="plan-eval", unit="ep", disable=not progress):
        for state in states:
            r = evaluate_trajectory(traj, kb, engine, backend, timeout_s, state)
            if r is not None:
                (results if state == RECORDED else varied).append(r)
    summary = summarize(results, timeout_s, backend, engine, time.perf_counter() - t0)
    if start_states:
        summary["start_states"] = by_start_state(results + varied)
        summary["failures"] += [failure_of(r) for r in varied if not r.success][:200]
    return summary


def failure_of(r: EpisodeResult) -> dict:
    return {
        "episode": r.episode,
        "start_state": r.start_state,
        "outcome": r.outcome,
        "reason": r.reason,
        "execution": r.failure,
    }


def failure_cause(r: EpisodeResult) -> str:
    """Why a plan did not meet the goal, in a line: the planner's outcome, the step that failed
    in execution, or a plan that ran to its end short of the goal."""
    if r.outcome != PLAN:
        return f"{r.outcome}: {r.reason}"[:100]
    if r.failure:
        return f"plan ran, {r.failure['action']} failed: {r.failure['reason']}"
    return "plan ran and missed the goal"


def by_start_state(results: list[EpisodeResult]) -> dict:
    """Success by start state, by task type within each (the scenes that can have it), and the
    causes of failure with their counts."""
    out = {}
    for state in [RECORDED, *START_STATES]:
        rs = [r for r in results if r.start_state == state]
        if not rs:
            continue
        types: dict[str, list[EpisodeResult]] = defaultdict(list)
        for r in rs:
            types[r.task_type].append(r)
        out[state] = {
            "episodes": len(rs),
            "success_rate": sum(r.success for r in rs) / len(rs),
            "outcomes": dict(Counter(r.outcome for r in rs)),
            "by_task_type": {t: round(sum(r.success for r in v) / len(v), 4) for t, v in sorted(types.items())},
            "causes": dict(Counter(failure_cause(r) for r in rs if not r.success).most_common()),
        }
    return out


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
        "failures": [failure_of(r) for r in results if not r.success][:200],
        "seconds": round(elapsed, 1),
    }


def plan_eval_holdout(config, holdout: dict, timeout_s: float | None = None, start_states: bool = False) -> dict:
    """plan-eval of a prepared floor-plan holdout (`prepare_holdout`): its held-out trajectories,
    planned in-process with the domains learned without them (config.planner.domains set to them)."""
    from ..planner.client import local_planner

    config.planner.domains = str(Path(holdout["domains"]).resolve())
    engine = local_planner(config, strict=True)
    try:
        return plan_eval(
            engine,
            config.training_split.directory,
            config.alfred_path,
            config.cache_path,
            "",
            timeout_s or config.planner.timeout_s,
            start_states=start_states,
            held_out=frozenset(holdout["floor_plans"]),
        )
    finally:
        engine.close()
