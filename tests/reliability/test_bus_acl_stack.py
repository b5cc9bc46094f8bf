"""The bus access control end to end (review of issue 37, finding 17): `htnlift router` reading
fleet and auth from its configuration generates the ACL, and a running vision behind it maps a
robot's frames published under its own name, never the frames its certificate publishes under
another robot's. Real router and vision processes, real Zenoh mutual TLS, on 127.0.0.1."""

from __future__ import annotations

import shutil
import time

import grpc
import numpy as np
import pytest

from htnlift.common.alfred import load_ontology
from htnlift.common.bus import Bus, camera_key
from htnlift.common.config import BusConfig
from htnlift.common.messages import AgentPose, CameraFrame
from htnlift.common.pb import vision_pb2, vision_pb2_grpc
from htnlift.common.rpc import channel

from ..alfred import ALFRED_ROOT, needs_alfred
from ..helpers import free_port, spawn, stop, wait_serving, wait_until, write_stack_config

pytestmark = [needs_alfred, pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl missing")]


def test_a_robot_certificate_maps_only_under_its_own_name_through_htnlift_router(tmp_path):
    from htnlift.stack.certs import make_certificates

    certs = tmp_path / "certs"
    made = make_certificates(certs, ["stack"], ["robot1", "robot2"], days=2)
    endpoint = f"tls/127.0.0.1:{free_port()}"

    def bus(name: str) -> dict:
        pem = made[name]
        return {"mode": "client", "connect": [endpoint], "tls_ca_file": str(certs / "ca.pem"),
                "tls_cert_file": str(pem), "tls_key_file": str(pem.with_suffix(".key")), "tls_mutual": True}  # fmt: skip

    path, cfg = write_stack_config(
        tmp_path,
        bus=bus("stack"),
        router={"listen": [endpoint]},
        fleet={"hosts": ["stack"], "robots": ["robot1", "robot2"]},
    )
    router = spawn(["router"], path, log=tmp_path / "router.log")
    proc = spawn(["serve", "vision"], path, log=tmp_path / "vision.log")
    try:
        wait_serving(cfg.vision.target, proc)
        # generated from the config; vision (no torch to import) can be serving before the router
        # has written its start line
        log = tmp_path / "router.log"
        wait_until(lambda: '"access_control": true' in log.read_text(), 30, "the router's ACL line in its log")
        ont = load_ontology(ALFRED_ROOT)
        depth = np.ones((ont.frame_h, ont.frame_w), np.float32)
        ids = np.zeros((ont.frame_h, ont.frame_w), np.int32)
        pose = AgentPose(0.0, 0.9, 0.0, 0.0, 30.0)
        with Bus(BusConfig(**bus("robot1"))) as robot1, channel(cfg.vision.target) as ch:
            stub = vision_pb2_grpc.VisionStub(ch)

            def steps(robot: str) -> int:
                key = vision_pb2.MapKey(robot=robot, episode_id="e")
                try:
                    return stub.GetMap(vision_pb2.GetMapRequest(key=key, channel="explored"), timeout=5).step
                except grpc.RpcError:
                    return 0

            def mapped() -> bool:
                for robot in ("robot1", "robot2"):  # its own key, and another robot's
                    robot1.publish(camera_key(robot), CameraFrame(robot, "e", 1, pose, depth, ids, {}, time.time()))
                return steps("robot1") >= 1

            wait_until(mapped, 20, "robot1's own frames mapped", period_s=0.3)
            time.sleep(1.0)
            assert steps("robot2") == 0  # published by robot1's certificate: the router dropped them
    finally:
        stop(proc)
        stop(router)
