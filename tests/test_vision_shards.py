"""Vision sharded by robot: two vision processes on a real router, four robots. Each process
maps only its shard's robots (it subscribes to their keys alone), refuses the others' calls with
a clear error, and a controller finds its robot's shard from the configuration."""

from __future__ import annotations

import re
import time
import urllib.request

import grpc
import pytest

from htnlift.common.bus import Bus
from htnlift.common.config import ConfigError, load_config, shard_of
from htnlift.common.messages import AgentPose, CameraFrame
from htnlift.common.pb import vision_pb2, vision_pb2_grpc
from htnlift.common.rpc import channel
from htnlift.sim.render import Renderer

from .alfred import first_of, needs_alfred, world_of
from .helpers import clean_env, free_port, publish_until_mapped, spawn, stop, wait_serving, write_stack_config

SHARDS = 2


def four_robots() -> list[str]:
    """Four robot names, two in each shard."""
    names: dict[int, list[str]] = {0: [], 1: []}
    for i in range(100):
        name = f"robot{i}"
        if len(names[shard_of(name, SHARDS)]) < 2:
            names[shard_of(name, SHARDS)].append(name)
    return names[0] + names[1]


def test_a_robot_has_one_shard_every_process_agrees_on():
    cfg = load_config(None, env={"HTNLIFT_VISION__SHARDS": "127.0.0.1:1,127.0.0.1:2", "HTNLIFT_VISION__SHARD": "1/2"})
    for robot in four_robots():
        assert cfg.vision.target_for(robot) == f"127.0.0.1:{shard_of(robot, 2) + 1}"
        assert cfg.vision.serves(robot) == (shard_of(robot, 2) == 1)
    assert load_config(None, env={}).vision.serves("anyone")
    named = load_config(None, env={"HTNLIFT_VISION__ROBOTS": "a,b"}).vision
    assert named.serves("a") and not named.serves("c")
    from htnlift.vision.service import frame_keys

    robots = four_robots()
    fleet = load_config(None, env={"HTNLIFT_VISION__SHARD": "0/2", "HTNLIFT_FLEET__ROBOTS": ",".join(robots)})
    assert frame_keys(fleet) == [f"htnlift/{r}/camera/frame" for r in robots if shard_of(r, 2) == 0]
    unnamed = load_config(None, env={"HTNLIFT_VISION__SHARD": "0/2"})  # nobody to name: all, filtered on arrival
    assert frame_keys(unnamed) == ["htnlift/*/camera/frame"] == frame_keys(load_config(None, env={}))
    for bad in ("2/2", "1", "a/b", "-1/2", "0/5000"):
        with pytest.raises(ConfigError, match="vision.shard"):
            load_config(None, env={"HTNLIFT_VISION__SHARD": bad})


def _dropped(metrics_port: int, reason: str) -> float:
    text = urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5).read().decode()
    pattern = rf'^htnlift_bus_dropped_total\{{[^}}]*reason="{reason}"[^}}]*\}} (\S+)$'
    return sum(float(n) for n in re.findall(pattern, text, re.M))


@needs_alfred
@pytest.mark.timeout(300)
def test_two_shards_map_four_robots_each_its_own(tmp_path):
    robots = four_robots()
    ports = [(free_port(), free_port(), free_port()) for _ in range(SHARDS)]
    shards = [f"127.0.0.1:{grpc_port}" for grpc_port, _, _ in ports]
    path, cfg = write_stack_config(tmp_path, vision={"shards": shards}, fleet={"robots": robots})
    router = spawn(["router"], path, log=tmp_path / "router.log")
    procs = []
    for i, (grpc_port, metrics_port, health_port) in enumerate(ports):
        env = clean_env(
            HTNLIFT_VISION__SHARD=f"{i}/{SHARDS}",
            HTNLIFT_VISION__GRPC_PORT=str(grpc_port),
            HTNLIFT_VISION__METRICS_PORT=str(metrics_port),
            HTNLIFT_VISION__HEALTH_PORT=str(health_port),
        )
        procs.append(spawn(["serve", "vision"], path, env=env, log=tmp_path / f"vision{i}.log"))
    try:
        for proc, target in zip(procs, shards):
            wait_serving(target, proc, timeout_s=60)
        w = world_of(first_of("pick_and_place_simple"))
        frame = Renderer(w).render()
        a = w.state.agent
        pose = AgentPose(a.x, a.y, a.z, a.rotation, a.horizon)
        with Bus(cfg.bus) as bus:
            for robot in robots:
                mine = shards.index(cfg.vision.target_for(robot))
                key = vision_pb2.MapKey(robot=robot, episode_id="e1")

                def one(robot=robot) -> CameraFrame:
                    return CameraFrame(
                        robot, "e1", 0, pose, frame.depth, frame.instance_ids, frame.classes, time.time()
                    )

                with channel(shards[mine]) as ch:
                    publish_until_mapped(bus, vision_pb2_grpc.VisionStub(ch), one, 20)
                with channel(shards[1 - mine]) as ch:
                    other = vision_pb2_grpc.VisionStub(ch)
                    for call, req in (
                        (other.GetMap, vision_pb2.GetMapRequest(key=key)),
                        (other.GetInventory, vision_pb2.GetInventoryRequest(key=key)),
                        (other.Begin, vision_pb2.BeginRequest(key=key)),
                        (other.Reset, vision_pb2.ResetRequest(key=key)),
                    ):
                        with pytest.raises(grpc.RpcError) as err:
                            call(req, timeout=5)
                        assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION, err.value.details()
                        assert "not_served" in err.value.details() and f"shard {1 - mine}/2" in err.value.details()
        # each subscribed to its own robots' keys only: no other robot's frame ever reached it
        for _, metrics_port, _ in ports:
            assert _dropped(metrics_port, "not_served") == 0
    finally:
        for proc in procs:
            stop(proc)
        stop(router)
