"""Hostile camera frames on the bus, against a running vision service: each is refused before
anything is allocated for it, counted by reason, and an honest robot's frames still map. The
case of the issue: 202 tiny frames (a 1x1 frame with instance id 2^31-1, a (4000,1,1) depth, 200
distinct episodes) took the service from 266 MB to 7.5 GB."""

from __future__ import annotations

import re
import time
import urllib.request

import grpc
import numpy as np

from htnlift.common.alfred import load_ontology
from htnlift.common.bus import Bus, camera_key
from htnlift.common.messages import AgentPose, CameraFrame
from htnlift.common.pb import vision_pb2, vision_pb2_grpc
from htnlift.common.rpc import channel, health_status
from htnlift.sim.render import Renderer
from htnlift.vision.frames import MapTable
from htnlift.vision.mapping import SemanticMap

from ..alfred import ALFRED_ROOT, first_of, needs_alfred, world_of
from ..helpers import spawn, stop, wait_serving, wait_until, write_stack_config

pytestmark = needs_alfred
# distinct episodes whose maps settle the allocator; three times as many then must not grow RSS by a
# map each (max_maps 4 keeps four)
WARM_EPISODES = 40


def _rss_mb(pid: int) -> float:
    text = open(f"/proc/{pid}/status").read()
    return int(re.search(r"VmRSS:\s+(\d+) kB", text).group(1)) / 1024


def _dropped(cfg) -> dict[str, float]:
    text = urllib.request.urlopen(f"http://127.0.0.1:{cfg.vision.metrics_port}/metrics", timeout=5).read().decode()
    return {
        m.group(1): float(m.group(2))
        for m in re.finditer(
            r'htnlift_bus_dropped_total\{kind="camera_frame",reason="(\w+)",service="vision"\} (\S+)', text
        )
    }


def _map_mb(n_classes: int) -> float:
    m = SemanticMap(["c"] * n_classes, (0.0, 0.0))
    return sum(t.nbytes for t in (m.grid, m.height_sum, m.height_n)) / 2**20


def _one_pixel(ids: np.ndarray, value: int) -> np.ndarray:
    out = ids.astype(np.int32, copy=True)
    out[0, 0] = value
    return out


def test_hostile_frames_are_refused_and_maps_are_bounded(tmp_path, measured):
    # unlisted_time_share 1: every map of these unlisted robots is made (the time budget has its own tests)
    vision = {"max_maps": 4, "max_episodes_per_robot": 2, "map_idle_s": 600, "unlisted_time_share": 1.0}
    path, cfg = write_stack_config(tmp_path, vision=vision)
    router = spawn(["router"], path, log=tmp_path / "router.log")
    proc = spawn(["serve", "vision"], path, log=tmp_path / "vision.log")
    try:
        wait_serving(cfg.vision.target, proc)
        w = world_of(first_of("pick_and_place_simple"))
        frame = Renderer(w).render()
        a = w.state.agent
        pose = AgentPose(a.x, a.y, a.z, a.rotation, a.horizon)
        honest = CameraFrame("r1", "e1", 1, pose, frame.depth, frame.instance_ids, frame.classes, time.time())
        tiny = np.zeros((1, 1), np.float32)
        hostile = [
            ("r9", CameraFrame("r9", "e", 1, pose, tiny, np.full((1, 1), 2**31 - 1, np.int32), {2**31 - 1: "Apple"})),
            ("r9", CameraFrame("r9", "e", 1, pose, np.zeros((4000, 1, 1), np.float32), np.zeros((1, 1), np.int32), {})),
            ("r9", CameraFrame("r9", "e", 1, pose, frame.depth.astype(np.int64), frame.instance_ids, {})),
            ("r9", CameraFrame("r9", "e", 1, pose, frame.depth, _one_pixel(frame.instance_ids, 2**31 - 1), {})),
            ("r9", CameraFrame("r9", "e", 1, pose, frame.depth, np.full_like(frame.instance_ids, 2**30), {})),
            ("r9", CameraFrame("r9", "e", 1, AgentPose(float("nan"), 0, 0, 0, 0), frame.depth, frame.instance_ids, {})),
            ("r1", CameraFrame("r9", "e", 1, pose, frame.depth, frame.instance_ids, {})),  # spoofs another robot's key
            ("r9", CameraFrame("r9", "../../etc", 1, pose, frame.depth, frame.instance_ids, {})),
        ]
        with Bus(cfg.bus) as bus, channel(cfg.vision.target) as ch:
            stub = vision_pb2_grpc.VisionStub(ch)
            key = vision_pb2.MapKey(robot="r1", episode_id="e1")

            def mapped() -> bool:
                bus.publish(camera_key("r1"), honest)
                try:
                    return stub.GetMap(vision_pb2.GetMapRequest(key=key, channel="explored"), timeout=5).step >= 1
                except grpc.RpcError:
                    return False

            wait_until(mapped, 15, "the honest frame mapped", period_s=0.3)

            def episodes(first: int, n: int) -> None:
                """n distinct episodes of another robot, each one full valid frame; it keeps only its last two.
                Returns once the last one is mapped, so every frame before it has been handled."""
                for i in range(first, first + n):
                    bus.publish(
                        camera_key("r2"), CameraFrame("r2", f"ep{i}", 1, pose, frame.depth, frame.instance_ids, {})
                    )
                last = vision_pb2.MapKey(robot="r2", episode_id=f"ep{first + n - 1}")

                def last_mapped() -> bool:
                    try:
                        return stub.GetMap(vision_pb2.GetMapRequest(key=last, channel="explored"), timeout=5).step >= 1
                    except grpc.RpcError:
                        return False

                wait_until(last_mapped, 120, f"episode ep{first + n - 1} mapped", period_s=0.5)

            map_mb = _map_mb(len(load_ontology(ALFRED_ROOT).world_classes))
            before = _rss_mb(proc.pid)
            for robot, f in hostile:
                bus.publish(camera_key(robot), f)
            wait_until(lambda: sum(_dropped(cfg).values()) >= len(hostile), 30, "every hostile frame counted")
            hostile_mb = _rss_mb(proc.pid) - before
            assert hostile_mb < 200, f"hostile frames grew RSS by {hostile_mb:.0f} MB"
            measured(
                "8 hostile camera frames on the bus (bad ids, shapes, dtype, pose, key, name)",
                f"all 8 dropped and counted by reason; RSS +{hostile_mb:.0f} MB; SERVING",
            )
            episodes(0, WARM_EPISODES)
            warmed = _rss_mb(proc.pid)
            drops = _dropped(cfg)
            assert drops == {
                "bad_id": 2.0,
                "bad_shape": 2.0,
                "bad_dtype": 1.0,
                "bad_pose": 1.0,
                "wrong_key": 1.0,
                "bad_name": 1.0,
            }, drops
            assert health_status(cfg.vision.target, timeout_s=2) == "SERVING"
            # The allocator keeps some freed maps' pages (glibc raises its mmap threshold after a free), so
            # RSS settles a few maps above the start and then stays level (measured: within 2.5 maps over
            # 1,400 episodes). Keeping the maps of the later episodes would add one map each.
            later = 3 * WARM_EPISODES
            for b in range(3):
                episodes(WARM_EPISODES * (1 + b), WARM_EPISODES)
            final = _rss_mb(proc.pid)
            assert final - warmed < 4 * map_mb, (
                f"RSS grew {final - warmed:.0f} MB over {later} episodes after the first {WARM_EPISODES}"
                f" (a map is {map_mb:.0f} MB)"
            )
            total = WARM_EPISODES + later
            assert final - before < 10 * map_mb, f"RSS grew {final - before:.0f} MB over {total} episodes"
            measured(
                f"{total} distinct episodes of one robot (max_maps 4)",
                f"RSS +{final - warmed:.0f} MB after the first {WARM_EPISODES} (a map is {map_mb:.0f} MB); oldest maps "
                "evicted; the honest robot's map kept",
            )
            # the honest robot's map is unchanged in kind and still served; the oldest episodes were evicted
            assert stub.GetMap(vision_pb2.GetMapRequest(key=key, channel="explored"), timeout=5).step >= 1
            for i in (0, 1, 2):
                try:
                    stub.GetMap(
                        vision_pb2.GetMapRequest(key=vision_pb2.MapKey(robot="r2", episode_id=f"ep{i}")), timeout=5
                    )
                    raise AssertionError(f"ep{i} was kept beyond max_maps")
                except grpc.RpcError as exc:
                    assert exc.code() == grpc.StatusCode.NOT_FOUND
    finally:
        stop(proc)
        stop(router)


def test_bounded_maps_evict_least_recently_used_and_idle():
    now = [0.0]
    maps: MapTable[int] = MapTable(
        2, idle_s=10, clock=lambda: now[0], protect_s=0, per_robot=2, listed=lambda r: True, max_unlisted=0
    )
    for key in (("a", "e"), ("b", "e")):
        assert maps.admit(key) == ""
        maps.put(key, 0)
    assert maps.get(("a", "e")) == 0  # a is now the most recent
    assert maps.admit(("c", "e")) == ""
    maps.put(("c", "e"), 3)
    assert maps.peek(("b", "e")) is None and maps.peek(("a", "e")) == 0 and len(maps) == 2
    now[0] = 11.0
    assert maps.admit(("d", "e")) == ""
    maps.put(("d", "e"), 4)
    assert len(maps) == 1 and maps.peek(("d", "e")) == 4 and maps.evicted == 3


def test_keys_nobody_uses_cannot_evict_one_in_use(measured):
    """Issue 37, finding 6: one frame from each of 16 invented robot names evicted the running
    episode's map. A listed robot's map used within protect_s (vision.map_active_s) is never
    evicted; invented (unlisted) robots take turns in a quota of their own, so the listed
    robot's next episode finds room at once (tests/reliability/test_vision_maps.py runs this
    against a running vision)."""
    now = [0.0]
    maps: MapTable[int] = MapTable(
        16, idle_s=900, clock=lambda: now[0], protect_s=60, per_robot=2, listed={"honest"}.__contains__, max_unlisted=4
    )
    assert maps.admit(("honest", "e1")) == ""
    maps.put(("honest", "e1"), 0)
    for i in range(1000):  # invented robots, one frame each, while the honest robot maps every second
        now[0] += 0.5
        if i % 2 == 0:
            assert maps.get(("honest", "e1")) == 0
        assert maps.admit((f"invented{i}", "e")) == ""
        maps.put((f"invented{i}", "e"), i)
    # the honest map stays; invented ones only replace each other, four at most
    assert maps.peek(("honest", "e1")) == 0 and len(maps) == 5
    assert maps.admit(("honest", "e2")) == ""  # the honest robot's next episode, at once
    maps.put(("honest", "e2"), 1)
    assert maps.peek(("honest", "e1")) == 0 and maps.peek(("honest", "e2")) == 1
    measured(
        "1,000 invented robot names, one frame each every 0.5 s, beside a listed robot mapping (16 maps, map_active_s 60)",
        "the listed robot's map kept throughout and its next episode mapped at once; the invented names took turns "
        "in their 4 unprotected maps (MapTable on a fake clock; test_vision_maps.py against a running vision)",
    )
