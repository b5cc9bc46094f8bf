"""The ALFRED data model on the real data: walking at any depth, typed records, clear errors."""

from __future__ import annotations

import json
import shutil

import pytest

from htnlift.common.alfred import (
    TASK_TYPES,
    AlfredFormatError,
    class_of,
    data_hash,
    find_trajectories,
    format_id,
    load_layout,
    load_ontology,
    load_trajectory,
    pivot_of,
)

from .alfred import ALFRED_ROOT, VALID_SEEN, needs_alfred, valid_seen

pytestmark = needs_alfred


def test_valid_seen_counts_and_types():
    trajs = valid_seen()
    assert len(trajs) == 251 and sum(len(t.annotations) for t in trajs) == 820
    assert {t.task_type for t in trajs} == set(TASK_TYPES)
    t = trajs[0]
    assert t.high_pddl[-1].action == "NoOp" and t.low_actions and t.scene.object_poses
    assert all(a.high_idx < len(t.high_pddl) for a in t.low_actions)


def test_walks_any_depth_with_opaque_names(tmp_path):
    src = find_trajectories(VALID_SEEN)[:3]
    for i, p in enumerate(src):
        d = tmp_path / "x" / ("deep/" * i) / f"opaque{i:03d}"
        d.mkdir(parents=True)
        shutil.copy(p, d / "traj_data.json")
    found = find_trajectories(tmp_path)
    assert len(found) == 3
    assert {load_trajectory(f).task_id for f in found} == {load_trajectory(p).task_id for p in src}
    assert load_trajectory(found[0].parent).task_id  # a trajectory directory works too


def test_malformed_files_name_file_and_field(tmp_path):
    good = json.loads(find_trajectories(VALID_SEEN)[0].read_text())
    bad = tmp_path / "a" / "traj_data.json"
    bad.parent.mkdir()
    bad.write_text("{not json")
    with pytest.raises(AlfredFormatError, match=r"a/traj_data.json: not valid JSON"):
        load_trajectory(bad)
    broken = json.loads(json.dumps(good))
    del broken["plan"]["low_actions"][2]["api_action"]["action"]
    bad.write_text(json.dumps(broken))
    with pytest.raises(AlfredFormatError, match=r"plan.low_actions\[2\].api_action.action: missing") as err:
        load_trajectory(bad)
    assert err.value.field == "plan.low_actions[2].api_action.action" and str(bad) in str(err.value)
    broken = json.loads(json.dumps(good))
    broken["scene"]["object_poses"][0]["position"]["x"] = "left"
    bad.write_text(json.dumps(broken))
    with pytest.raises(AlfredFormatError, match=r"scene.object_poses\[0\].position.x: expected float"):
        load_trajectory(bad)
    broken["task_type"] = "juggle"
    bad.write_text(json.dumps(broken))
    with pytest.raises(AlfredFormatError, match="unknown task type 'juggle'"):
        load_trajectory(bad)


def test_ontology_and_layout():
    o = load_ontology(ALFRED_ROOT)
    assert o.accepts("Fridge", "Apple") and not o.accepts("Fridge", "Laptop")
    assert o.can("Sliceable", "Bread") and "Cabinet" in o.openable and o.visibility_m == 1.5
    lay = load_layout(ALFRED_ROOT, "FloorPlan1")
    assert lay.reachable.shape[1] == 2 and "CounterTop" in lay.object_classes
    assert all(class_of(k) in o.receptacles for k in lay.receptacle_poses)  # Sink|..|SinkBasin counts as SinkBasin
    with pytest.raises(FileNotFoundError, match="FloorPlan9999"):
        load_layout(ALFRED_ROOT, "FloorPlan9999")


def test_ids():
    assert format_id("Apple", 0.001, 0.9805, -1.2) == "Apple|+00.00|+00.98|-01.20"
    assert class_of("Sink|+00.00|+00.89|-01.44|SinkBasin") == "SinkBasin"
    assert class_of("Apple|+00.00|+00.98|+00.51|AppleSliced_2") == "AppleSliced"
    assert pivot_of("Apple|+00.00|+00.98|+00.51|AppleSliced_2") == (0.0, 0.98, 0.51)


def test_data_hash_changes_with_content(tmp_path):
    p = find_trajectories(VALID_SEEN)[0]
    (tmp_path / "t").mkdir()
    shutil.copy(p, tmp_path / "t" / "traj_data.json")
    h1 = data_hash(tmp_path)
    (tmp_path / "t" / "traj_data.json").write_text(p.read_text().replace("Pick", "Take", 1))
    assert data_hash(tmp_path) != h1


def test_a_floor_plan_is_read_alone_and_follows_the_file(tmp_path):
    from htnlift.common.alfred.loader import floor_plan_of

    paths = find_trajectories(VALID_SEEN)[:20]
    assert [floor_plan_of(p) for p in paths] == [load_trajectory(p).floor_plan for p in paths]
    copy = tmp_path / "t" / "traj_data.json"
    copy.parent.mkdir()
    data = json.loads(paths[0].read_text())
    copy.write_text(json.dumps(data))
    assert floor_plan_of(copy.parent) == data["scene"]["floor_plan"]
    data["scene"]["floor_plan"] = "FloorPlan999"
    copy.write_text(json.dumps(data) + " ")  # rewritten in place: a new size, a new answer
    assert floor_plan_of(copy) == "FloorPlan999"
    del data["scene"]["floor_plan"]
    copy.write_text(json.dumps(data))
    with pytest.raises(AlfredFormatError, match=r"traj_data.json: field scene.floor_plan"):
        floor_plan_of(copy)
    copy.write_text("{")
    with pytest.raises(AlfredFormatError, match="not valid JSON"):
        floor_plan_of(copy)
    with pytest.raises(AlfredFormatError, match="file not found"):
        floor_plan_of(tmp_path / "nowhere.json")
