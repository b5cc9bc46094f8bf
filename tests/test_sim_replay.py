"""Replay of real expert demonstrations of every task type, and the `htnlift replay` tool."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from htnlift.common.alfred import TASK_TYPES
from htnlift.evaluation.replay import replay_trajectory

from .alfred import VALID_SEEN, knowledge, needs_alfred, valid_seen
from .helpers import PROJECT_ROOT

pytestmark = needs_alfred


def _some(task_type, n=3):
    plain = [t for t in valid_seen() if t.task_type == task_type and not t.pddl_params.object_sliced][:n]
    sliced = [t for t in valid_seen() if t.task_type == task_type and t.pddl_params.object_sliced][:1]
    return plain + sliced


@pytest.mark.parametrize("task_type", TASK_TYPES)
def test_expert_replay_succeeds(task_type):
    for traj in _some(task_type):
        ep = replay_trajectory(traj, knowledge())
        assert ep.success, (traj.path, ep.failures, ep.goal_conditions_met, ep.goal_conditions_total)
        assert not ep.failures


def test_replay_with_rendering_matches_without():
    traj = _some("pick_heat_then_place_in_recep", 1)[0]
    assert replay_trajectory(traj, knowledge(), render=True).success


def test_replay_command(tmp_path):
    out = tmp_path / "r.json"
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "htnlift.cli",
            "replay",
            "--data",
            str(VALID_SEEN),
            "--sample",
            "12",
            "--seed",
            "3",
            "--json",
            str(out),
        ],
        cwd=PROJECT_ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    report = json.loads(out.read_text())
    assert report["episodes"] == 12 and 0.9 <= report["success_rate"] <= 1.0
    for key in ("goal_condition_rate", "by_task_type", "failures", "steps_per_second", "receptacle_inference"):
        assert key in report
    assert all({"episodes", "success_rate"} <= set(v) for v in report["by_task_type"].values())
    assert "replay" in p.stderr  # the progress bar
    bad = subprocess.run(
        [sys.executable, "-m", "htnlift.cli", "replay", "--data", str(tmp_path / "none")],
        cwd=PROJECT_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "not found" in bad.stderr
