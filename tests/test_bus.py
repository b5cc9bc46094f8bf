"""Pub/sub and liveliness between separate processes through a real Zenoh router."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from htnlift.common.bus import MAX_PUBLISHERS, Bus, BusUnavailable, camera_key
from htnlift.common.config import ConfigError
from htnlift.common.messages import CameraFrame, EpisodeEvent

from .helpers import PROJECT_ROOT, clean_env, spawn, stop, wait_serving, wait_until

PUBLISHER = """
import sys, time, numpy as np
from htnlift.common.bus import Bus, camera_key
from htnlift.common.config import load_config
from htnlift.common.messages import AgentPose, CameraFrame
cfg = load_config(sys.argv[1])
with Bus(cfg.bus) as bus:
    for step in range(60):
        depth = np.full((300, 300), step / 10, dtype=np.float32)
        ids = np.full((300, 300), step, dtype=np.int32)
        bus.publish(camera_key("r7"), CameraFrame("r7", "ep", step, AgentPose(1, 0.9, 2, 90, 30), depth, ids, {step: "Apple"}))
        time.sleep(0.05)
"""


def test_pubsub_between_processes(stack_config, router):
    path, cfg = stack_config
    got: list[CameraFrame] = []
    done = threading.Event()

    def on_frame(msg, key):
        got.append(msg)
        if len(got) >= 5:
            done.set()

    with Bus(cfg.bus) as bus:
        bus.subscribe(camera_key("r7"), on_frame, expect=CameraFrame)
        pub = subprocess.Popen([sys.executable, "-c", PUBLISHER, str(path)], cwd=PROJECT_ROOT, env=clean_env())
        try:
            assert done.wait(20), f"received {len(got)} frames"
        finally:
            pub.kill()
            pub.wait()
    frame = got[-1]
    assert frame.robot == "r7" and frame.pose.rotation == 90.0
    assert frame.depth.dtype == np.float32 and frame.depth.shape == (300, 300)
    assert np.all(frame.depth == np.float32(frame.step / 10)) and frame.classes == {frame.step: "Apple"}
    steps = [f.step for f in got]
    assert steps == sorted(steps)  # one publisher, reliable transport: in order


def test_liveliness_lists_who_is_up(stack_config, router, tmp_path):
    path, cfg = stack_config
    proc = spawn(["serve", "learner"], path, log=tmp_path / "learner.log")
    try:
        wait_serving(cfg.learner.target, proc)
        with Bus(cfg.bus) as bus:
            wait_until(lambda: "learner" in {a.name for a in bus.alive()}, 10, "learner token")
            proc.kill()
            proc.wait()
            wait_until(lambda: "learner" not in {a.name for a in bus.alive()}, 15, "learner token gone")
    finally:
        stop(proc)


def test_a_client_started_before_its_router_connects_once_it_is_up(stack_config, tmp_path):
    """Services and their router start at once (make up, compose, a robot reconnecting): a
    client retries its endpoints for bus.connect_timeout_s instead of exiting at once."""
    path, cfg = stack_config
    opened: list[Bus] = []
    errors: list[BaseException] = []

    def open_bus():
        try:
            opened.append(Bus(cfg.bus))
        except BaseException as exc:  # noqa: BLE001 - reported by the assertion below
            errors.append(exc)

    opener = threading.Thread(target=open_bus)
    opener.start()
    time.sleep(1.5)  # the client's first tries find nothing
    router = spawn(["router"], path, log=tmp_path / "router.log")
    try:
        opener.join(cfg.bus.connect_timeout_s + 5)
        assert not errors, errors
        assert opened, "the client did not connect"
        opened[0].close()
    finally:
        stop(router)


def test_no_router_is_a_clear_error_within_the_connect_timeout(stack_config):
    _, cfg = stack_config
    cfg.bus.connect_timeout_s = 1.0
    t0 = time.monotonic()
    with pytest.raises(
        BusUnavailable, match=r"could not open the bus \(client mode, tcp/127\.0\.0\.1:\d+\) within 1 s"
    ):
        Bus(cfg.bus)
    assert time.monotonic() - t0 < 5
    cfg.bus.connect_timeout_s = float("nan")
    with pytest.raises(ConfigError, match="bus.connect_timeout_s must be between 0 and 3600"):
        Bus(cfg.bus)


def test_a_session_keeps_a_bounded_number_of_publishers_and_the_recent_ones_still_deliver(stack_config, router):
    """Vision publishes a snapshot on a key named by each robot it maps: 1,000 invented names
    declared 1,000 publishers, kept for the process's life. Now the least recently used go."""
    _, cfg = stack_config
    got: list[str] = []
    with Bus(cfg.bus) as bus, Bus(cfg.bus) as listener:
        listener.subscribe("htnlift/*/map/snapshot", lambda msg, key: got.append(key))
        time.sleep(0.5)  # the subscription reaches the router
        for i in range(MAX_PUBLISHERS + 50):
            bus.publish(f"htnlift/r{i}/map/snapshot", EpisodeEvent(f"r{i}", "e", "mapped"))
        assert len(bus._publishers) == MAX_PUBLISHERS
        # r0's publisher was undeclared: it is declared again
        bus.publish("htnlift/r0/map/snapshot", EpisodeEvent("r0", "e", "mapped"))
        wait_until(lambda: len(got) == MAX_PUBLISHERS + 51, 10, "every message delivered")
    assert got[-1] == "htnlift/r0/map/snapshot" and len(set(got)) == MAX_PUBLISHERS + 50


def test_a_session_knows_when_a_put_has_somewhere_to_go(stack_config, router):
    """What the controller waits for before an episode's first frame (RemoteMap._wait_for_route):
    a subscriber in another session, known through the router, and not once it is gone."""
    _, cfg = stack_config
    key = camera_key("r9")
    with Bus(cfg.bus) as robot, Bus(cfg.bus) as vision:
        assert not robot.has_subscribers(key)
        sub = vision.subscribe("htnlift/*/camera/frame", lambda msg, k: None, expect=CameraFrame)
        wait_until(lambda: robot.has_subscribers(key), 10, "the subscriber known to the publishing session")
        assert not robot.has_subscribers(camera_key("r9").replace("camera/frame", "episode/event"))
        sub.undeclare()
        wait_until(lambda: not robot.has_subscribers(key), 10, "the subscriber gone")
