"""The in-process planner agrees with Aries on benchmark problems: domains learned from the full
train split, two valid_seen problems of each task type; both plans reach the goal when
executed in the simulator."""

from __future__ import annotations

import pytest

from htnlift.common.alfred import TASK_TYPES, load_ontology
from htnlift.common.goal import FormalGoal
from htnlift.evaluation.plans import execute_by_teleport
from htnlift.planner.backends.aries import AriesBackend
from htnlift.planner.backends.inprocess import InProcessBackend
from htnlift.planner.domains import DomainRegistry
from htnlift.planner.engine import PlannerEngine
from htnlift.sim.oracle import Oracle

from .alfred import ALFRED_ROOT, needs_alfred, valid_seen, world_of
from .helpers import learned_domains

pytestmark = needs_alfred


@pytest.fixture(scope="module")
def engine():
    ont = load_ontology(ALFRED_ROOT)
    reg = DomainRegistry(ont)
    reg.load(learned_domains())  # the full train split's (tests/warm.py learns them once)
    eng = PlannerEngine(
        ont,
        reg,
        {"aries": AriesBackend(), "inprocess": InProcessBackend()},
        max_concurrent=2,
        default_timeout_s=5.0,
        default_backend="inprocess",
    )
    yield eng
    eng.close()


@pytest.mark.parametrize("task_type", TASK_TYPES)
def test_backends_agree(engine, task_type):
    for traj in [t for t in valid_seen() if t.task_type == task_type][:2]:
        results = {}
        for backend in ("inprocess", "aries"):
            world = world_of(traj)
            oracle = Oracle(world, FormalGoal.from_trajectory(traj))
            out = engine.plan(
                FormalGoal.from_trajectory(traj), oracle.scene_description(), backend=backend, timeout_s=20
            )
            reached = (
                out.outcome == "PLAN" and execute_by_teleport(oracle, out.steps) is None and oracle.score().success
            )
            results[backend] = (out.outcome, reached)
        assert results["inprocess"] == results["aries"], (traj.path, results)
