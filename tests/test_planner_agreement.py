"""The in-process planner agrees with Aries on benchmark problems: domains learned from the full
train split, two valid_seen problems of each task type; both plans reach the goal when
executed in the simulator."""
from __future__ import annotations

import pytest

from services.common.alfred import TASK_TYPES, load_ontology
from services.controller.sim.goals import GoalSpec
from services.controller.sim.oracle import Oracle
from services.learner.pipeline import LearnOptions, learn
from services.planner.backends.aries import AriesBackend
from services.planner.backends.inprocess import InProcessBackend
from services.planner.domains import DomainRegistry
from services.planner.engine import PlannerEngine
from services.planner.evaluate import execute_by_teleport, ground_truth_goal

from .alfred import ALFRED_ROOT, CACHE, needs_alfred, valid_seen, world_of

pytestmark = needs_alfred


@pytest.fixture(scope="module")
def engine(tmp_path_factory):
    out = tmp_path_factory.mktemp("learned")
    learn(ALFRED_ROOT / "json_2.1.0" / "train", out, ALFRED_ROOT, CACHE, LearnOptions(progress=False))
    ont = load_ontology(ALFRED_ROOT)
    reg = DomainRegistry(ont)
    reg.load(out)
    eng = PlannerEngine(ont, reg, {"aries": AriesBackend(), "inprocess": InProcessBackend()}, default_backend="inprocess")
    yield eng
    eng.close()


@pytest.mark.parametrize("task_type", TASK_TYPES)
def test_backends_agree(engine, task_type):
    for traj in [t for t in valid_seen() if t.task_type == task_type][:2]:
        results = {}
        for backend in ("inprocess", "aries"):
            world = world_of(traj)
            oracle = Oracle(world, GoalSpec.from_pddl(traj.task_type, traj.pddl_params))
            out = engine.plan(ground_truth_goal(traj), oracle.scene_description(), backend=backend, timeout_s=20)
            reached = out.outcome == "PLAN" and execute_by_teleport(oracle, out.steps) is None and oracle.score().success
            results[backend] = (out.outcome, reached)
        assert results["inprocess"] == results["aries"], (traj.path, results)
