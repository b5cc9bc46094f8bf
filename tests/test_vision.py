"""Semantic mapping from rendered frames, the inventory's in/on rule, and frames over the real
bus reaching the vision service."""

from __future__ import annotations

import time

import grpc
import numpy as np
import pytest

from htnlift.common.alfred import load_ontology
from htnlift.common.bus import Bus
from htnlift.common.camera import camera_axes
from htnlift.common.messages import AgentPose, CameraFrame
from htnlift.common.pb import vision_pb2, vision_pb2_grpc
from htnlift.common.rpc import channel
from htnlift.sim.render import Renderer
from htnlift.vision.mapping import SemanticMap
from htnlift.vision.spec import MapSpec

from .alfred import ALFRED_ROOT, by_class, first_of, needs_alfred, valid_seen, world_of
from .helpers import publish_until_mapped, spawn, stop, wait_serving, write_stack_config

pytestmark = needs_alfred
ONT = load_ontology(ALFRED_ROOT)
CLASSES = sorted(ONT.world_classes)
PLACEABLE = ONT.pickupable | ONT.movable_receptacles


def _pose(a):
    return (a.x, a.y, a.z, a.rotation, a.horizon)


def test_a_known_box_lands_in_its_cells():
    w = world_of(first_of("pick_and_place_simple"))
    a = w.state.agent
    a.horizon = 0
    obj = next(o for o in w.state.objects.values() if o.pickupable and not w.hidden(o))
    obj.pos = a.eye + camera_axes(a.rotation, 0)[2] * 1.0
    obj.parent = None
    frame = Renderer(w).render()
    m = SemanticMap(CLASSES, (a.x, a.z))
    m.update(frame.depth, frame.instance_ids, frame.classes, _pose(a))
    grid = m.array()
    rr, qq = np.nonzero(grid[m.index[obj.cls]])
    assert len(rr) > 0
    xs = [m.cell_to_world(r, q)[0] for r, q in zip(rr, qq)]
    zs = [m.cell_to_world(r, q)[1] for r, q in zip(rr, qq)]
    lo, hi = obj.box.lo, obj.box.hi
    tol = m.spec.cell_m  # a cell's centre lies within one cell of the face it saw
    assert min(xs) >= lo[0] - tol and max(xs) <= hi[0] + tol and min(zs) >= lo[2] - tol and max(zs) <= hi[2] + tol
    assert grid[m.channels.index("explored")].sum() > grid[m.index[obj.cls]].sum()


def test_maps_accumulate_over_poses():
    w = world_of(first_of("pick_heat_then_place_in_recep"))
    r = Renderer(w)
    a = w.state.agent
    m = SemanticMap(CLASSES, (a.x, a.z))
    f = r.render()
    m.update(f.depth, f.instance_ids, f.classes, _pose(a))
    first = m.array().copy()
    w.step("RotateLeft")
    w.step("RotateLeft")
    f = r.render()
    m.update(f.depth, f.instance_ids, f.classes, _pose(a))
    second = m.array()
    explored = m.channels.index("explored")
    assert second[explored].sum() > first[explored].sum() * 1.3  # the view behind adds cells
    assert np.all(second >= first)  # nothing seen is forgotten
    assert m.steps == 2


def test_two_things_of_a_class_side_by_side_are_two_instances_not_one_region():
    """Two of a class touching on the map (two candles on a toilet tank) make one connected
    region of their channel; the frame's instance masks tell them apart, so Pick Two finds its
    two. One of them alone stays one instance."""
    import cv2

    traj = first_of("pick_two_obj_and_place", lambda t: len(by_class(world_of(t), t.pddl_params.object_target)) >= 2)
    w = world_of(traj)
    a = w.state.agent
    a.horizon = 0
    first, second = by_class(w, traj.pddl_params.object_target)[:2]
    forward, right = camera_axes(a.rotation, 0)[2], camera_axes(a.rotation, 0)[0]
    for obj, side in ((first, -1), (second, 1)):
        obj.pos = a.eye + forward * 1.0 + right * side * (obj.size[0] / 2 + 0.01)
        obj.parent = None
    frame = Renderer(w).render()
    m = SemanticMap(CLASSES, (a.x, a.z))
    m.update(frame.depth, frame.instance_ids, frame.classes, _pose(a))
    channel = m.array()[m.index[first.cls]]
    assert cv2.connectedComponents(channel, connectivity=8)[0] - 1 == 1  # one region on the map
    found = [o for o in m.objects(ONT.receptacles, PLACEABLE) if o.object_class == first.cls]
    assert len(found) == 2
    for obj in (first, second):  # each mapped instance where one of them stands
        assert min(np.hypot(o.x - obj.pos[0], o.z - obj.pos[2]) for o in found) < 0.06

    # a segmenter that now and then halves a mask: one frame of five shows two where the other
    # four show one (the same pixels under one id) is one instance, not two
    keep, merged = sorted(i for i, c in frame.classes.items() if c == first.cls)
    one_id = np.where(frame.instance_ids == merged, keep, frame.instance_ids)
    m = SemanticMap(CLASSES, (a.x, a.z))
    for ids in (frame.instance_ids, one_id, one_id, one_id, one_id):
        m.update(frame.depth, ids, frame.classes, _pose(a))
    assert len([o for o in m.objects(ONT.receptacles, PLACEABLE) if o.object_class == first.cls]) == 1

    second.pos = second.pos + np.array([0.0, -10.0, 0.0])  # gone from view: one instance left
    frame = Renderer(w).render()
    m = SemanticMap(CLASSES, (a.x, a.z))
    m.update(frame.depth, frame.instance_ids, frame.classes, _pose(a))
    assert len([o for o in m.objects(ONT.receptacles, PLACEABLE) if o.object_class == first.cls]) == 1


def test_inventory_in_on_relation():
    m = SemanticMap(CLASSES, (0.0, 0.0))
    c, a, b = m.index["CounterTop"], m.index["Apple"], m.index["Book"]
    m.grid[c, 100:110, 100:130] = 1  # a counter
    m.grid[a, 104:106, 112:114] = 1  # an apple on it
    m.grid[b, 200:202, 200:202] = 1  # a book far away
    m.height_n[[c, a, b]] = m.grid[[c, a, b]].astype(np.float32) * 10  # each cell seen ten times
    objs = {o.object_class: o for o in m.objects(ONT.receptacles, PLACEABLE)}
    assert objs["Apple"].parent_id == objs["CounterTop"].id
    assert objs["Book"].parent_id == "" and objs["CounterTop"].parent_id == ""


def test_a_few_scattered_points_of_a_class_are_no_instance():
    """An estimated depth scatters a mask's pixels; each scattered group is no object."""
    m = SemanticMap(CLASSES, (0.0, 0.0))
    pot = m.index["Pot"]
    m.grid[pot, 60:64, 60:64] = 1
    m.height_n[pot, 60:64, 60:64] = 5  # 80 points: the pot
    for r in (90, 120, 150):
        m.grid[pot, r, r] = 1
        m.height_n[pot, r, r] = 3  # three points each, far from it
    found = [(o.object_class, o.cells) for o in m.objects(ONT.receptacles, PLACEABLE)]
    assert found == [("Pot", 16)]


def test_a_region_seen_mostly_as_an_alike_class_is_that_class_only():
    """A detector that calls a cup a mug one frame in ten leaves both classes on the map; the
    inventory keeps the class seen far more often there, and keeps both when both are seen."""
    m = SemanticMap(CLASSES, (0.0, 0.0))
    cup, mug = m.index["Cup"], m.index["Mug"]
    m.grid[[cup, mug], 50:53, 50:53] = 1
    m.height_n[cup, 50:53, 50:53], m.height_n[mug, 50:53, 50:53] = 90, 10
    m.grid[[mug, cup], 80:83, 80:83] = 1  # a mug and a cup side by side, each seen for itself
    m.height_n[mug, 80:83, 80:82], m.height_n[cup, 80:83, 81:83] = 40, 40
    found = sorted((o.object_class, round(o.x, 1)) for o in m.objects(ONT.receptacles, PLACEABLE))
    near, far = m.cell_to_world(51, 51)[0], m.cell_to_world(81, 81)[0]
    assert found == sorted([("Cup", round(near, 1)), ("Cup", round(far, 1)), ("Mug", round(far, 1))])


def test_a_sighting_is_confirmed_where_the_map_saw_its_class_and_not_where_it_saw_an_alike_one():
    """The map's check of one frame's label: a book seen where a laptop was seen nine times as
    often is not confirmed, nor in the cells around it; where books were seen, it is; a class
    with no alike class (a toilet) is confirmed everywhere, and so is a cell nobody saw."""
    m = SemanticMap(CLASSES, (0.0, 0.0))
    book, laptop = m.index["Book"], m.index["Laptop"]
    m.height_n[laptop, 50:60, 50:60], m.height_n[book, 50:60, 50:60] = 9, 1  # the laptop
    m.height_n[book, 80:84, 80:84] = 6  # a book
    m.height_n[laptop, 80:84, 84:90] = 6  # beside a laptop
    confirmed = m.confirmed("Book")
    assert not confirmed[50:60, 50:60].any() and not confirmed[49, 49]
    assert confirmed[80:84, 80:83].all() and not confirmed[80:84, 86:90].any()
    assert confirmed[200, 200] and m.confirmed("Laptop")[50:60, 50:60].all()
    assert m.confirmed("Toilet").all() and m.confirmed("NoSuchClass").all()


def test_frames_over_the_bus_reach_the_service(tmp_path):
    path, cfg = write_stack_config(tmp_path)
    router = spawn(["router"], path, log=tmp_path / "router.log")
    proc = spawn(["serve", "vision"], path, log=tmp_path / "vision.log")
    try:
        wait_serving(cfg.vision.target, proc)
        w = world_of(first_of("pick_and_place_simple"))
        r = Renderer(w)
        a = w.state.agent
        key = vision_pb2.MapKey(robot="r1", episode_id="e1")
        with Bus(cfg.bus) as bus, channel(cfg.vision.target) as ch:
            stub = vision_pb2_grpc.VisionStub(ch)
            with pytest.raises(grpc.RpcError) as err:
                stub.GetMap(vision_pb2.GetMapRequest(key=key), timeout=5)
            assert err.value.code() == grpc.StatusCode.NOT_FOUND

            def frame() -> CameraFrame:
                f = r.render()
                pose = AgentPose(*_pose(a))
                return CameraFrame("r1", "e1", w.state.steps, pose, f.depth, f.instance_ids, f.classes, time.time())

            publish_until_mapped(bus, stub, frame, 15)
            resp = stub.GetMap(vision_pb2.GetMapRequest(key=key), timeout=5)
            grid = np.frombuffer(resp.data, np.uint8).reshape(len(resp.channels), resp.size, resp.size)
            assert resp.size == MapSpec().size and grid[list(resp.channels).index("explored")].sum() > 100
            inv = stub.GetInventory(vision_pb2.GetInventoryRequest(key=key), timeout=5)
            assert len(inv.scene.objects) >= 1
            confirmed = stub.GetMap(vision_pb2.GetMapRequest(key=key, channel="confirmed:Mug"), timeout=5)
            assert list(confirmed.channels) == ["confirmed:Mug"] and len(confirmed.data) == resp.size**2
            with pytest.raises(grpc.RpcError) as err:
                stub.GetMap(vision_pb2.GetMapRequest(key=key, channel="confirmed:Unicorn"), timeout=5)
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            stub.Reset(vision_pb2.ResetRequest(key=key), timeout=5)
            with pytest.raises(grpc.RpcError):
                stub.GetMap(vision_pb2.GetMapRequest(key=key), timeout=5)
    finally:
        stop(proc)
        stop(router)


@needs_alfred
def test_the_map_covers_every_scene_from_its_start():
    """The map is centred on the start pose: every object of each floor plan of valid_seen,
    box and all, must fall inside it (FILM's 12 m left a living room's lamp off the map)."""
    spec, half = MapSpec(), MapSpec().extent_m / 2
    seen: set[str] = set()
    for traj in valid_seen():
        if traj.scene.floor_plan in seen:
            continue
        seen.add(traj.scene.floor_plan)
        w = world_of(traj)
        a = w.state.agent
        for o in w.state.objects.values():
            reach = max(abs(o.pos[0] - a.x), abs(o.pos[2] - a.z)) + max(o.size[0], o.size[2]) / 2
            assert reach < half - spec.cell_m, f"{traj.scene.floor_plan}: {o.id} is {reach:.2f} m from the start"
    assert len(seen) > 20
