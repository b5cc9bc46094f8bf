"""The robot's perception: the noisy model of a learned segmenter and depth estimator (what it
gets wrong, drawn reproducibly), and episodes run with it in-process and through the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from htnlift.common.alfred import load_ontology
from htnlift.common.alfred.confusable import CONFUSABLE
from htnlift.sim.agent import AgentInterface
from htnlift.sim.perception import SPLIT_ID_OFFSET, NoisyPerception, perception_of

from .alfred import ALFRED_ROOT, VALID_SEEN, first_of, needs_alfred, world_of
from .helpers import run_cli


def frame(sizes: list[int], classes: list[str], depth_m: float = 2.0):
    """Square instances of the given side lengths in a row on a 300x300 frame."""
    ids = np.zeros((300, 300), np.int32)
    col = 2
    for k, side in enumerate(sizes, start=1):
        ids[10 : 10 + side, col : col + side] = k
        col += side + 4
    return np.full((300, 300), depth_m, np.float32), ids, {k: c for k, c in enumerate(classes, start=1)}


def test_the_same_step_and_seed_see_the_same_and_another_step_does_not():
    depth, ids, classes = frame([20, 30, 40], ["Mug", "Knife", "Bowl"])
    p = NoisyPerception(seed=3)
    a, b, c = p.sense(7, depth, ids, classes), p.sense(7, depth, ids, classes), p.sense(8, depth, ids, classes)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]
    assert not np.array_equal(a[0], c[0])


def test_small_things_are_missed_more_often_than_large_ones():
    depth, ids, classes = frame([4, 40], ["Pen", "Laptop"])
    p = NoisyPerception(confusion=0.0, merge=0.0, split=0.0, boundary_px=0)
    found = {"Pen": 0, "Laptop": 0}
    for step in range(300):
        _, _, seen = p.sense(step, depth, ids, classes)
        for cls in set(seen.values()):
            found[cls] += 1
    assert found["Pen"] / 300 < 0.3 < 0.85 < found["Laptop"] / 300  # 16 px: about 18%; 1600 px: 95%
    assert abs(found["Pen"] / 300 - p.recall(16)) < 0.08


def test_confusions_stay_within_a_group_of_alike_classes():
    depth, ids, classes = frame([30, 30, 30], ["ButterKnife", "Cup", "Fridge"])
    p = NoisyPerception(max_recall=1.0, size_px=1.0, confusion=0.5, merge=0.0, split=0.0, boundary_px=0)
    labels = {c: set() for c in classes.values()}
    for step in range(200):
        _, out_ids, seen = p.sense(step, depth, ids, classes)
        for inst, cls in seen.items():
            labels[classes[inst]].add(cls)
    assert labels["ButterKnife"] == {"ButterKnife", "Knife"}
    assert labels["Cup"] == {"Cup", "Mug"}
    assert labels["Fridge"] == {"Fridge"}  # in no group: never confused
    assert all(len(g) >= 2 for g in CONFUSABLE)


@needs_alfred
def test_every_alike_class_is_an_alfred_class():
    classes = load_ontology(ALFRED_ROOT).world_classes
    assert not [c for g in CONFUSABLE for c in g if c not in classes]


def test_split_instances_get_new_ids_of_the_same_class_and_merged_ones_a_neighbours():
    ids = np.zeros((300, 300), np.int32)
    ids[10:50, 10:50], ids[10:50, 50:90] = 1, 2  # touching
    depth, classes = np.full((300, 300), 2.0, np.float32), {1: "Apple", 2: "Bread"}
    split = NoisyPerception(max_recall=1.0, size_px=1.0, confusion=0.0, merge=0.0, split=1.0, boundary_px=0)
    _, out, seen = split.sense(0, depth, ids, classes)
    assert seen[1 + SPLIT_ID_OFFSET] == "Apple" and seen[2 + SPLIT_ID_OFFSET] == "Bread"
    assert (out == 1).sum() + (out == 1 + SPLIT_ID_OFFSET).sum() == (ids == 1).sum()
    merge = NoisyPerception(max_recall=1.0, size_px=1.0, confusion=0.0, merge=1.0, split=0.0, boundary_px=0)
    _, out, seen = merge.sense(0, depth, ids, classes)
    assert len(set(np.unique(out)) - {0}) == 1  # each took the other's label: one instance is left


def test_depth_errs_more_and_is_missing_more_far_away():
    p = NoisyPerception()
    ids, classes = np.zeros((300, 300), np.int32), {}
    spread, missing = [], []
    for d in (1.0, 4.0):
        noisy, _, _ = p.sense(0, np.full((300, 300), d, np.float32), ids, classes)
        ok = noisy > 0
        spread.append(float(np.std(noisy[ok] - d)))
        missing.append(float(1 - ok.mean()))
    assert spread[0] < spread[1] and missing[0] < missing[1]
    assert abs(spread[1] - (p.depth_sigma_m + p.depth_sigma_per_m * 4.0)) < 0.02


@pytest.mark.parametrize(
    "bad", [{"max_recall": 1.5}, {"confusion": -0.1}, {"boundary_px": 99}, {"size_px": float("nan")}]
)
def test_out_of_range_parameters_are_refused(bad):
    with pytest.raises(ValueError, match="out of range"):
        NoisyPerception(**bad)


def test_unknown_perception_is_a_clear_error():
    assert perception_of("gt") is None
    with pytest.raises(ValueError, match="perceptions are gt, noisy"):
        perception_of("maskrcnn")


@needs_alfred
def test_the_agent_sees_through_its_perception():
    traj = first_of("pick_and_place_simple")
    gt = AgentInterface(world_of(traj), render=True)
    noisy = AgentInterface(world_of(traj), render=True, perception=perception_of("noisy"))
    assert gt.last.pose == noisy.last.pose
    assert not np.array_equal(gt.last.depth, noisy.last.depth)
    assert set(noisy.last.classes) - {i for i in gt.last.classes} <= {
        i + SPLIT_ID_OFFSET for i in gt.last.classes
    }  # no instance from nowhere: only the halves of split ones


@needs_alfred
@pytest.mark.timeout(900)
def test_eval_with_noisy_perception_reports_it(tmp_path):
    from .helpers import learned_domains

    out = tmp_path / "summary.json"
    p = run_cli(
        ["eval", "--data", str(VALID_SEEN), "--limit", "1"]
        + ["--perception", "noisy", "gt", "--domains", str(learned_domains()), "--json", str(out)],
        850,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    summary = json.loads(out.read_text())
    assert summary["perception"] == "noisy" and summary["episodes"] == 1
    assert list(summary["by_perception"]) == ["noisy", "gt"]  # the same episode under each, a row each
    detail = summary["episodes_detail"]
    assert [e["perception"] for e in detail] == ["noisy", "gt"] and detail[0]["episode"] == detail[1]["episode"]
