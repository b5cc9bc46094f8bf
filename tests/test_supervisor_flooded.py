"""A flooded service is not left flooded forever (review of issue 37, finding 11): its health
port's SERVING only proves its gRPC core runs, so a main port wedged for good looked like a
flood and was never restarted. Flooded longer than supervisor.flooded_max_s, it is killed like a
hung one. A real gRPC server (its health port SERVING, its main port filled with stalled calls)
beside a stand-in process, as in tests/reliability/test_stalled_calls.py."""

from __future__ import annotations

import subprocess
import threading
import time

import grpc

from htnlift.common.config import Config
from htnlift.common.rpc import RpcServer
from htnlift.stack.supervisor import Supervisor

from .helpers import free_port


def test_a_service_flooded_past_flooded_max_s_is_restarted(tmp_path):
    srv = RpcServer("floodtest", "127.0.0.1", 0, [], workers=3, read_timeout_s=20.0, max_streams=8,
                    health_port=free_port())  # fmt: skip
    srv.start()
    config = Config(run_dir=str(tmp_path / "run"))
    config.supervisor.flooded_max_s = 100.0
    config.planner.grpc_port, config.planner.health_port = srv.port, srv.health_port
    sup = Supervisor(config, None, names=("planner",))
    child = sup.children[1]
    child.proc = subprocess.Popen(["sleep", "60"])
    child.started_at, child.served = time.time(), True
    release = threading.Event()

    def never():
        release.wait()
        return
        yield

    ch = grpc.insecure_channel(config.planner.target, options=[("grpc.use_local_subchannel_pool", 1)])
    call = ch.stream_unary("/grpc.health.v1.Health/Check", request_serializer=bytes, response_deserializer=bytes)
    stalled = [call.future(never(), timeout=30) for _ in range(8)]
    try:
        time.sleep(0.3)
        now = time.time()
        t0 = time.perf_counter()
        sup.check_health(now)
        took = time.perf_counter() - t0
        assert child.flooded and child.proc.poll() is None
        sup.check_health(now + 60)
        assert child.proc.poll() is None  # flooded a minute: left running
        sup.check_health(now + 101)
        assert child.proc.wait(5) != 0 and child.kill_reason.startswith("restarted: flooded for")
        assert took < 2.5  # both ports asked, each within its 1 s timeout
    finally:
        release.set()
        ch.close()
        if child.proc.poll() is None:
            child.proc.kill()
        srv.stop(0)
        del stalled
