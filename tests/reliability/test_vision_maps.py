"""Which maps the vision service keeps when frames it never asked for arrive (review of issue
37, finding 2). The robot name is on every bus key, so without a bus ACL anyone can publish
frames for `robot0`, or for robots nobody runs:

- a spoofed frame for a listed robot's new episode evicts none of its maps in use (it is
  refused, `robot_busy`), and its running episode keeps its map;
- robots not listed (fleet.robots, and the stack's own `robot`) get a small quota of maps that
  nothing protects, so a flood of invented names neither evicts a listed robot's map nor
  refuses its next episode;
- with fleet.robots set, frames of robots not in it are refused.

Against a running router and vision service on 127.0.0.1, then MapTable alone for the
arithmetic."""

from __future__ import annotations

import re
import time
import urllib.request

import grpc
import numpy as np
import pytest

from htnlift.common.alfred import load_ontology
from htnlift.common.bus import Bus, camera_key
from htnlift.common.messages import AgentPose, CameraFrame
from htnlift.common.pb import vision_pb2, vision_pb2_grpc
from htnlift.common.rpc import channel
from htnlift.vision.client import RemoteMap
from htnlift.vision.frames import MapTable, TimeBudget

from ..alfred import ALFRED_ROOT, needs_alfred
from ..helpers import spawn, stop, wait_serving, wait_until, write_stack_config


def _dropped(cfg) -> dict[str, float]:
    text = urllib.request.urlopen(f"http://127.0.0.1:{cfg.vision.metrics_port}/metrics", timeout=5).read().decode()
    pattern = r'htnlift_bus_dropped_total\{kind="camera_frame",reason="(\w+)",service="vision"\} (\S+)'
    return {m.group(1): float(m.group(2)) for m in re.finditer(pattern, text)}


@needs_alfred
def test_spoofed_and_invented_robots_neither_evict_a_running_map_nor_refuse_the_next_episode(tmp_path, measured):
    # unlisted_time_share 1: all ten invented robots are mapped however loaded the machine (the
    # time budget has its own test; on a busy CI it refused the last of them here)
    vision = {"max_maps": 4, "max_episodes_per_robot": 2, "max_unlisted_maps": 2, "map_active_s": 60}
    vision["unlisted_time_share"] = 1.0
    path, cfg = write_stack_config(tmp_path, vision=vision)  # fleet.robots unset, robot: robot0 (the defaults)
    router = spawn(["router"], path, log=tmp_path / "router.log")
    proc = spawn(["serve", "vision"], path, log=tmp_path / "vision.log")
    try:
        wait_serving(cfg.vision.target, proc)
        ont = load_ontology(ALFRED_ROOT)
        depth = np.ones((ont.frame_h, ont.frame_w), np.float32)
        ids = np.zeros((ont.frame_h, ont.frame_w), np.int32)
        pose = AgentPose(0.0, 0.9, 0.0, 0.0, 30.0)

        def frame(robot: str, episode: str, step: int = 1) -> CameraFrame:
            return CameraFrame(robot, episode, step, pose, depth, ids, {}, time.time())

        with Bus(cfg.bus) as bus, channel(cfg.vision.target) as ch:
            stub = vision_pb2_grpc.VisionStub(ch)

            def steps(robot: str, episode: str) -> int:
                key = vision_pb2.MapKey(robot=robot, episode_id=episode)
                try:
                    return stub.GetMap(vision_pb2.GetMapRequest(key=key, channel="explored"), timeout=5).step
                except grpc.RpcError as exc:
                    assert exc.code() == grpc.StatusCode.NOT_FOUND, exc
                    return 0

            def publish_until_mapped(robot: str, episode: str) -> None:
                def mapped() -> bool:
                    bus.publish(camera_key(robot), frame(robot, episode))
                    return steps(robot, episode) >= 1

                wait_until(mapped, 15, f"{robot}/{episode} mapped", period_s=0.3)

            publish_until_mapped(cfg.robot, "honest")
            # the review's three frames: a spoofed episode twice (now more recent than the honest
            # one), then a second spoofed episode, which on h37 evicted the robot's least recent map
            for episode in ("fake1", "fake1", "fake2", "fake3"):
                bus.publish(camera_key(cfg.robot), frame(cfg.robot, episode))
            wait_until(lambda: _dropped(cfg).get("robot_busy", 0) >= 2, 10, "the spoofed episodes refused")
            assert steps(cfg.robot, "honest") >= 1 and steps(cfg.robot, "fake2") == 0
            # 10 invented robots, one frame each: they take turns in their two unprotected maps
            for i in range(10):
                bus.publish(camera_key(f"invented{i}"), frame(f"invented{i}", "e"))
            wait_until(lambda: steps("invented9", "e") >= 1, 15, "the last invented robot mapped")
            assert steps("invented0", "e") == 0 and steps("invented7", "e") == 0
            assert steps(cfg.robot, "honest") >= 1  # the running episode kept its map throughout
            # the honest episode ends (the controller resets its map); the next one maps at once,
            # beside the spoofed episode still held and the invented robots' two maps
            stub.Reset(vision_pb2.ResetRequest(key=vision_pb2.MapKey(robot=cfg.robot, episode_id="honest")), timeout=5)
            publish_until_mapped(cfg.robot, "next")
            drops = _dropped(cfg)
            assert drops.get("no_room", 0) == 0, drops
            measured(
                "a spoofed robot0 starting new episodes, then 10 invented robot names, against a running vision",
                f"the honest map kept, the next honest episode mapped; refused: {drops}",
            )
    finally:
        stop(proc)
        stop(router)


@needs_alfred
def test_with_fleet_robots_set_an_unlisted_robots_frames_are_refused(tmp_path):
    path, cfg = write_stack_config(tmp_path, fleet={"robots": ["r1"]})
    router = spawn(["router"], path, log=tmp_path / "router.log")
    proc = spawn(["serve", "vision"], path, log=tmp_path / "vision.log")
    try:
        wait_serving(cfg.vision.target, proc)
        ont = load_ontology(ALFRED_ROOT)
        depth = np.ones((ont.frame_h, ont.frame_w), np.float32)
        ids = np.zeros((ont.frame_h, ont.frame_w), np.int32)
        pose = AgentPose(0.0, 0.9, 0.0, 0.0, 30.0)
        with Bus(cfg.bus) as bus, channel(cfg.vision.target) as ch:
            stub = vision_pb2_grpc.VisionStub(ch)

            def mapped(robot: str) -> bool:
                bus.publish(camera_key(robot), CameraFrame(robot, "e", 1, pose, depth, ids, {}, time.time()))
                key = vision_pb2.MapKey(robot=robot, episode_id="e")
                try:
                    return stub.GetMap(vision_pb2.GetMapRequest(key=key, channel="explored"), timeout=5).step >= 1
                except grpc.RpcError:
                    return False

            for robot in ("r1", cfg.robot):  # the listed robot and the stack's own
                wait_until(lambda robot=robot: mapped(robot), 15, f"{robot} mapped", period_s=0.3)
            assert not mapped("r9")
            wait_until(lambda: _dropped(cfg).get("unknown_robot", 0) >= 1, 10, "r9 refused")
    finally:
        stop(proc)
        stop(router)


def _table(**kw) -> tuple[MapTable[int], list[float]]:
    now = [0.0]
    args = {"protect_s": 60, "per_robot": 2, "listed": {"robot0", "r1"}.__contains__, "max_unlisted": 2}
    args.update(kw)
    return MapTable(4, 900, clock=lambda: now[0], **args), now


def _add(table: MapTable[int], key: tuple[str, str]) -> str:
    refused = table.admit(key)
    if not refused:
        table.put(key, 0)
    return refused


def test_map_table_protects_listed_robots_and_quotas_unlisted_ones():
    table, now = _table()
    assert _add(table, ("robot0", "honest")) == ""
    assert _add(table, ("robot0", "fake1")) == ""
    assert _add(table, ("robot0", "fake2")) == "robot_busy"  # both its maps in use: neither evicted
    for i in range(100):
        now[0] += 0.1
        assert _add(table, (f"x{i}", "e")) == ""  # unlisted: they evict each other, never a listed map
    assert table.peek(("robot0", "honest")) == 0 and table.peek(("x98", "e")) == 0 and table.peek(("x97", "e")) is None
    assert _add(table, ("r1", "e")) == ""  # a listed robot's new map: the table is full, an unlisted map goes
    assert len(table) == 4 and table.peek(("x98", "e")) is None
    assert _add(table, ("r1", "e2")) == ""  # the last unlisted map goes
    assert _add(table, ("x200", "e")) == "no_room"  # every map is a listed one in use
    now[0] += 61  # robot0's maps went unused: its next episode replaces its least recent one
    table.get(("r1", "e"))
    table.get(("r1", "e2"))
    assert _add(table, ("robot0", "next")) == ""
    assert table.peek(("robot0", "honest")) is None and table.peek(("robot0", "fake1")) == 0


def test_map_table_refuses_unlisted_robots_when_they_have_no_quota():
    table, _ = _table(max_unlisted=0)
    assert _add(table, ("r9", "e")) == "unknown_robot" and len(table) == 0
    assert _add(table, ("r1", "e")) == ""


@needs_alfred
def test_with_maps_need_begin_only_a_begun_episode_is_mapped(tmp_path):
    """The close of finding 6 without a bus ACL: a map is made only by Vision.Begin (an
    authorised gRPC call with TLS), so frames of spoofed or invented episodes make nothing."""
    vision = {"maps_need_begin": True, "max_maps": 2, "max_episodes_per_robot": 1, "map_active_s": 60}
    path, cfg = write_stack_config(tmp_path, vision=vision)
    router = spawn(["router"], path, log=tmp_path / "router.log")
    proc = spawn(["serve", "vision"], path, log=tmp_path / "vision.log")
    try:
        wait_serving(cfg.vision.target, proc)
        ont = load_ontology(ALFRED_ROOT)
        depth = np.ones((ont.frame_h, ont.frame_w), np.float32)
        ids = np.zeros((ont.frame_h, ont.frame_w), np.int32)
        pose = AgentPose(0.0, 0.9, 0.0, 0.0, 30.0)
        with Bus(cfg.bus) as bus, channel(cfg.vision.target) as ch:
            stub = vision_pb2_grpc.VisionStub(ch)

            def key(robot: str, episode: str):
                return vision_pb2.MapKey(robot=robot, episode_id=episode)

            def steps(robot: str, episode: str) -> int:
                try:
                    req = vision_pb2.GetMapRequest(key=key(robot, episode), channel="explored")
                    return stub.GetMap(req, timeout=5).step
                except grpc.RpcError:
                    return -1

            RemoteMap(bus, cfg.vision.target, cfg.robot, "honest", (0.0, 0.0)).begin(
                (0.0, 0.0)
            )  # the controller's call
            assert steps(cfg.robot, "honest") == 0  # made, before any frame

            def mapped() -> bool:
                for robot, episode in ((cfg.robot, "honest"), (cfg.robot, "spoofed"), ("invented", "e")):
                    bus.publish(camera_key(robot), CameraFrame(robot, episode, 1, pose, depth, ids, {}, time.time()))
                return steps(cfg.robot, "honest") >= 1

            wait_until(mapped, 15, "the begun episode mapped", period_s=0.3)
            wait_until(lambda: _dropped(cfg).get("not_begun", 0) >= 2, 10, "the others' frames refused")
            assert steps(cfg.robot, "spoofed") == -1 and steps("invented", "e") == -1
            # a second episode of the same robot while the first is in use: refused, nothing evicted
            with pytest.raises(grpc.RpcError) as err:
                stub.Begin(vision_pb2.BeginRequest(key=key(cfg.robot, "second")), timeout=5)
            assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "robot_busy" in err.value.details()
            assert steps(cfg.robot, "honest") >= 1
    finally:
        stop(proc)
        stop(router)


def test_frames_still_on_the_bus_after_a_reset_do_not_make_the_map_again(tmp_path):
    """Found by the stack's own episodes: the controller publishes its frames lossless and resets
    the map when the episode ends, so a few frames arrive after the Reset. They made the map
    again, in use for map_active_s, and with max_episodes_per_robot 2 the robot's third episode
    was refused (robot_busy). A reset episode's frames are now dropped (episode_ended)."""
    vision = {"max_episodes_per_robot": 2, "map_active_s": 60}
    path, cfg = write_stack_config(tmp_path, vision=vision)
    router = spawn(["router"], path, log=tmp_path / "router.log")
    proc = spawn(["serve", "vision"], path, log=tmp_path / "vision.log")
    try:
        wait_serving(cfg.vision.target, proc)
        ont = load_ontology(ALFRED_ROOT)
        depth = np.ones((ont.frame_h, ont.frame_w), np.float32)
        ids = np.zeros((ont.frame_h, ont.frame_w), np.int32)
        pose = AgentPose(0.0, 0.9, 0.0, 0.0, 30.0)
        with Bus(cfg.bus) as bus, channel(cfg.vision.target) as ch:
            stub = vision_pb2_grpc.VisionStub(ch)

            def steps(episode: str) -> int:
                key = vision_pb2.MapKey(robot=cfg.robot, episode_id=episode)
                try:
                    return stub.GetMap(vision_pb2.GetMapRequest(key=key, channel="explored"), timeout=5).step
                except grpc.RpcError as exc:
                    assert exc.code() == grpc.StatusCode.NOT_FOUND, exc
                    return -1

            for n in range(4):  # four episodes one after another, each with late frames
                episode = f"episode{n}"
                RemoteMap(bus, cfg.vision.target, cfg.robot, episode, (0.0, 0.0)).begin((0.0, 0.0))

                def mapped(episode=episode) -> bool:
                    bus.publish(camera_key(cfg.robot), CameraFrame(cfg.robot, episode, 1, pose, depth, ids, {}, 0.0))
                    return steps(episode) >= 1

                wait_until(mapped, 15, f"{episode} mapped", period_s=0.3)
                stub.Reset(
                    vision_pb2.ResetRequest(key=vision_pb2.MapKey(robot=cfg.robot, episode_id=episode)), timeout=5
                )
                for _ in range(3):  # the frames still on their way
                    bus.publish(camera_key(cfg.robot), CameraFrame(cfg.robot, episode, 2, pose, depth, ids, {}, 0.0))
            wait_until(lambda: _dropped(cfg).get("episode_ended", 0) >= 12, 15, "every late frame dropped")
            assert all(steps(f"episode{n}") == -1 for n in range(4))
            assert _dropped(cfg).get("robot_busy", 0) == 0
    finally:
        stop(proc)
        stop(router)


def test_begin_against_a_vision_without_it_is_no_failure(caplog):
    """A controller of this version against an older vision (no Begin): its first frame makes the map."""
    import logging

    from htnlift.common.rpc import RpcServer, registration

    srv = RpcServer("beginold", "127.0.0.1", 0, [registration(vision_pb2, vision_pb2_grpc, "Vision")])
    srv.start()
    try:
        view = RemoteMap(None, f"127.0.0.1:{srv.port}", "robot0", "e", (0.0, 0.0), retry_s=0.0)
        with caplog.at_level(logging.WARNING, logger="htnlift.vision.client"):
            view.begin((0.0, 0.0))
        assert not [r for r in caplog.records if "not begun" in r.getMessage()]
    finally:
        srv.stop(0)


def test_unlisted_robots_frames_take_at_most_their_share_of_visions_time():
    """A new map costs vision 0.06-0.3 s; 1,000 invented names in a burst kept vision busy for
    minutes, Zenoh's router gave up on its link (a lossless link blocked past wait_before_close),
    and the listed robot's next frame was lost with it. Unlisted frames now spend a budget refilled
    at vision.unlisted_time_share of the clock (bursts of 1 s): past it they are refused."""
    now = [0.0]
    budget = TimeBudget(0.25, burst_s=1.0, clock=lambda: now[0])
    spent = mapped = 0
    for _ in range(1000):  # 100 frames a second for 10 s, each costing 0.3 s when mapped
        now[0] += 0.01
        if budget.available():
            budget.spend(0.3)
            spent += 0.3
            mapped += 1
    assert spent <= 1.0 + 0.25 * 10 + 0.3  # the burst, the share of 10 s, one frame's debt
    assert mapped >= 10  # and it is spent, not refused outright
    assert not TimeBudget(0.0, clock=lambda: now[0]).available()  # a share of 0: unlisted robots refused
