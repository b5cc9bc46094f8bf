"""A real `htnlift serve vision` whose gRPC port is flooded with stalled calls still answers the
probe the containers and Kubernetes run, `htnlift health vision` (review of issue 37, finding
1): it asks the health server on loopback, never the port the flood fills."""

from __future__ import annotations

import threading
import time

import grpc

from htnlift.common.rpc import health_status

from ..alfred import needs_alfred
from ..helpers import run_cli, spawn, stop, wait_serving, write_stack_config


@needs_alfred
def test_the_health_probe_answers_while_the_grpc_port_is_flooded(tmp_path, measured):
    path, cfg = write_stack_config(tmp_path, vision={"max_streams": 64, "max_reading": 64, "read_timeout_s": 20})
    router = spawn(["router"], path, log=tmp_path / "router.log")
    proc = spawn(["serve", "vision"], path, log=tmp_path / "vision.log")
    release = threading.Event()

    def never():
        release.wait()
        return
        yield

    ch = None
    try:
        wait_serving(cfg.vision.target, proc)
        ch = grpc.insecure_channel(cfg.vision.target, options=[("grpc.use_local_subchannel_pool", 1)])
        call = ch.stream_unary("/htnlift.v1.Vision/GetMap", request_serializer=bytes, response_deserializer=bytes)
        stalled = [call.future(never(), timeout=30) for _ in range(64)]  # every call the port holds
        time.sleep(1.0)
        assert health_status(cfg.vision.target, timeout_s=1.0) != "SERVING"  # the gRPC port is full
        t0 = time.perf_counter()
        out = run_cli(["--config", str(path), "health", "vision", "--timeout", "2"], 25)
        took = time.perf_counter() - t0
        assert out.returncode == 0 and "vision: SERVING" in out.stdout, out.stdout + out.stderr[-2000:]
        assert proc.poll() is None
        measured(
            "64 stalled GetMap calls at a running vision (max_streams 64), then `htnlift health vision`",
            f"SERVING from the health port; the probe's whole process took {took:.1f} s",
        )
        del stalled
    finally:
        release.set()
        if ch is not None:
            ch.close()
        stop(proc)
        stop(router)


@needs_alfred
def test_the_supervisor_leaves_a_flooded_running_vision_alone(tmp_path):
    """The real Supervisor with its real children (router, vision): a gRPC port full of stalled
    calls is "flooded", shown and not restarted (review of issue 37, finding 17)."""
    from htnlift.stack.supervisor import Supervisor

    path, cfg = write_stack_config(tmp_path, vision={"max_streams": 32, "max_reading": 32, "read_timeout_s": 20})
    sup = Supervisor(cfg, str(path), names=("vision",))
    release = threading.Event()

    def never():
        release.wait()
        return
        yield

    ch = None
    try:
        sup.step()  # starts the router and vision
        vision = sup.children[1]
        wait_serving(cfg.vision.target, vision.proc)
        ch = grpc.insecure_channel(cfg.vision.target, options=[("grpc.use_local_subchannel_pool", 1)])
        call = ch.stream_unary("/htnlift.v1.Vision/GetMap", request_serializer=bytes, response_deserializer=bytes)
        stalled = [call.future(never(), timeout=30) for _ in range(32)]
        time.sleep(1.0)
        now = time.time()
        for dt in (0.0, 60.0, 120.0):  # well past unhealthy_after_s, inside flooded_max_s
            sup.check_health(now + dt)
        assert vision.flooded and vision.proc.poll() is None and vision.restarts == 0
        assert sup.state()["children"]["vision"]["flooded"] is True  # what `htnlift status` shows
        del stalled
    finally:
        release.set()
        if ch is not None:
            ch.close()
        sup.stop_children()
