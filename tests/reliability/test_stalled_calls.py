"""A client that sends a call's headers and never its message holds nothing (issue 37, finding
1): gRPC reads a unary request on a worker thread before any handler runs, so 8 such calls (the
default workers) once made health UNREACHABLE, and the supervisor then restarted the service
into crash-loop. Here, on real gRPC servers in this process: every call's message is read under
a read deadline (the call is cancelled when it has not come), health is answered on a server of
its own, and the supervisor tells a flooded service (health port SERVING, gRPC port full) from a
hung one (health port silent) and kills only the hung one. Refusals carry no server path, an
unexpected exception only its type; the authorisation policy refuses mutating calls to a
certificate it does not list, /metrics is served over mutual TLS too, and TLS without client
certificates cannot be configured."""

from __future__ import annotations

import shutil
import ssl
import subprocess
import threading
import time
import urllib.request

import grpc
import pytest

from htnlift.common.config import Config, ConfigError, TlsConfig
from htnlift.common.metrics import RPC_READ_TIMEOUTS, start_metrics
from htnlift.common.pb import learner_pb2, learner_pb2_grpc, vision_pb2, vision_pb2_grpc
from htnlift.common.rpc import RpcServer, configure_tls, health_status, registration
from htnlift.common.service import auth_policy
from htnlift.stack.supervisor import Supervisor

from ..helpers import free_port

CHECK = "/grpc.health.v1.Health/Check"


def _stall(target: str, n: int, method: str = CHECK):
    """n calls that send their headers and then nothing; (futures, release)."""
    release = threading.Event()

    def never():
        release.wait()
        return
        yield

    ch = grpc.insecure_channel(target, options=[("grpc.use_local_subchannel_pool", 1)])
    call = ch.stream_unary(method, request_serializer=bytes, response_deserializer=bytes)
    futures = [call.future(never(), timeout=30) for _ in range(n)]
    return futures, release, ch


def _server(**kw) -> RpcServer:
    srv = RpcServer("stalltest", "127.0.0.1", 0, [], **kw)
    srv.start()
    return srv


def test_stalled_uploads_are_cancelled_at_the_read_deadline_and_health_answers_throughout(measured):
    srv = _server(workers=3, read_timeout_s=1.0, max_streams=64, max_reading=64, health_port=free_port())
    target, health = f"127.0.0.1:{srv.port}", f"127.0.0.1:{srv.health_port}"
    before = RPC_READ_TIMEOUTS.labels("stalltest")._value.get()  # counted for every call, health included
    futures, release, ch = _stall(target, 48)
    try:
        time.sleep(0.2)
        worst = 0.0
        for _ in range(4):  # on both ports, while 48 calls stall (3 workers: 1 request at a time)
            for t in (health, target):
                t0 = time.perf_counter()
                assert health_status(t, timeout_s=1.0) == "SERVING"
                worst = max(worst, time.perf_counter() - t0)
            time.sleep(0.1)
        codes = []
        for f in futures:
            try:
                f.result(timeout=10)
            except grpc.RpcError as exc:
                codes.append(exc.code())
        assert codes == [grpc.StatusCode.CANCELLED] * 48  # each ended by its read deadline
        assert health_status(target, timeout_s=1.0) == "SERVING"
        counted = lambda: RPC_READ_TIMEOUTS.labels("stalltest")._value.get() - before  # noqa: E731
        for _ in range(50):  # the client learns of the cancel a moment before the server's thread
            if counted() >= 48:
                break
            time.sleep(0.05)
        assert counted() == 48
    finally:
        release.set()
        ch.close()
        srv.stop(0)
    measured(
        "48 calls that send headers and never their message, at a server of 3 workers",
        f"health answered within {worst:.2f} s on both ports; every stalled call cancelled at its 1 s read deadline",
    )
    assert worst < 1.0


def test_the_supervisor_leaves_a_flooded_service_running_and_kills_a_hung_one(tmp_path, measured):
    srv = _server(workers=3, read_timeout_s=20.0, max_streams=8, health_port=free_port())
    config = Config(run_dir=str(tmp_path / "run"))
    config.supervisor.services = ["planner"]
    config.planner.grpc_port, config.planner.health_port = srv.port, srv.health_port
    sup = Supervisor(config, None, names=("planner",))
    child = sup.children[1]
    child.proc = subprocess.Popen(["sleep", "60"])
    child.started_at, child.served = time.time(), True
    futures, release, ch = _stall(config.planner.target, 8)  # every call the gRPC port takes
    try:
        time.sleep(0.3)
        assert health_status(config.planner.target, timeout_s=1.0) != "SERVING"  # the port is full
        now = time.time()
        for dt in (0.0, 60.0, 120.0):  # well past unhealthy_after_s (30 s)
            sup.check_health(now + dt)
        assert child.flooded and child.proc.poll() is None  # flooded: shown, never killed
        t0 = time.perf_counter()
        assert health_status(f"127.0.0.1:{srv.health_port}", timeout_s=1.0) == "SERVING"
        health_s = time.perf_counter() - t0
        release.set()
        srv.health_server.stop(0).wait(2)  # now its health port is silent: hung
        sup.check_health(now + 200)
        assert child.proc.poll() is None  # not yet: not serving for unhealthy_after_s first
        sup.check_health(now + 200 + config.supervisor.unhealthy_after_s + 1)
        assert child.proc.wait(5) != 0 and child.kill_reason.startswith("restarted")
    finally:
        release.set()
        ch.close()
        if child.proc.poll() is None:
            child.proc.kill()
        srv.stop(0)
    measured(
        "every call the gRPC port takes stalled (8 streams) for 120 s of the supervisor's clock, then the health port silenced",
        f"flooded: shown, never killed (health port answered in {health_s:.2f} s); "
        f"hung: killed after unhealthy_after_s ({child.kill_reason})",
    )


def test_refusals_name_no_server_path_and_unexpected_errors_only_their_type(measured):
    class Learner(learner_pb2_grpc.LearnerServicer):
        def GetDomains(self, request, context):
            context.abort(
                grpc.StatusCode.NOT_FOUND, "/srv/htnlift/.htnlift/domains/versions/v0001 has no manifest.json"
            )

        def Status(self, request, context):
            raise KeyError("/home/operator/secret/key.pem")

    srv = RpcServer("pathtest", "127.0.0.1", 0, [registration(learner_pb2, learner_pb2_grpc, "Learner", Learner())])
    srv.start()
    try:
        with grpc.insecure_channel(f"127.0.0.1:{srv.port}") as ch:
            stub = learner_pb2_grpc.LearnerStub(ch)
            with pytest.raises(grpc.RpcError) as err:
                stub.GetDomains(learner_pb2.GetDomainsRequest(), timeout=5)
            assert err.value.code() == grpc.StatusCode.NOT_FOUND
            assert err.value.details() == ".../v0001 has no manifest.json"
            with pytest.raises(grpc.RpcError) as err:
                stub.Status(learner_pb2.StatusRequest(job_id="x"), timeout=5)
            assert err.value.code() == grpc.StatusCode.UNKNOWN
            assert "KeyError" in err.value.details() and "/home" not in err.value.details()
            unexpected = err.value.details()
    finally:
        srv.stop(0)
    measured(
        "a handler aborting with a server path; a handler raising KeyError('/home/operator/secret/key.pem')",
        f"NOT_FOUND '.../v0001 has no manifest.json'; UNKNOWN {unexpected!r}",
    )


def test_tls_cannot_be_configured_without_client_certificates(measured):
    with pytest.raises(ConfigError, match="client_auth"):
        configure_tls(TlsConfig(enabled=True, client_auth=False))
    measured(
        "tls.enabled with tls.client_auth false", "ConfigError: TLS without client certificates is refused at start"
    )


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl makes the certificates")
def test_mutating_calls_are_refused_to_certificates_the_policy_does_not_list(tmp_path, measured):
    from htnlift.stack.certs import make_certificates

    made = make_certificates(tmp_path / "certs", ["stack"], ["robot1"], days=2)
    ca = (tmp_path / "certs" / "ca.pem").read_bytes()
    config = Config()
    config.fleet.hosts = ["stack"]
    stack = made["stack"]
    configure_tls(
        TlsConfig(enabled=True, ca_file=str(tmp_path / "certs" / "ca.pem"), cert_file=str(stack),
                  key_file=str(stack.with_suffix(".key")))
    )  # fmt: skip
    try:
        srv = RpcServer(
            "authtest",
            "127.0.0.1",
            0,
            [
                registration(vision_pb2, vision_pb2_grpc, "Vision"),
                registration(learner_pb2, learner_pb2_grpc, "Learner"),
            ],
            policy=auth_policy(config),
        )
        srv.start()

        def as_(name: str):
            pem = made[name]
            creds = grpc.ssl_channel_credentials(ca, pem.with_suffix(".key").read_bytes(), pem.read_bytes())
            return grpc.secure_channel(f"127.0.0.1:{srv.port}", creds)

        def code(name: str, rpc) -> grpc.StatusCode:
            with as_(name) as ch:
                try:
                    rpc(ch)
                except grpc.RpcError as exc:
                    return exc.code()
            return grpc.StatusCode.OK

        def reset(robot):
            return lambda ch: vision_pb2_grpc.VisionStub(ch).Reset(
                vision_pb2.ResetRequest(key=vision_pb2.MapKey(robot=robot)), timeout=5
            )

        def learn(ch):
            return learner_pb2_grpc.LearnerStub(ch).Learn(learner_pb2.LearnRequest(), timeout=5)

        # allowed: answered by the (unimplemented) servicer; refused: by the policy, before it
        passed = grpc.StatusCode.UNIMPLEMENTED
        assert code("robot1", learn) == grpc.StatusCode.PERMISSION_DENIED
        assert code("stack", learn) == passed  # the stack itself: fleet.hosts (and its own certificate)
        assert code("operator", learn) == passed
        assert code("robot1", reset("robot2")) == grpc.StatusCode.PERMISSION_DENIED
        assert code("robot1", reset("robot1")) == passed  # a robot resets its own maps
        assert code("stack", reset("robot2")) == passed  # the stack's controller frees its maps
        assert code("operator", reset("robot2")) == passed
        srv.stop(0)
        # /metrics over TLS too, and only to a certificate the CA signed
        tls = TlsConfig(enabled=True, ca_file=str(tmp_path / "certs" / "ca.pem"), cert_file=str(stack),
                        key_file=str(stack.with_suffix(".key")))  # fmt: skip
        metrics, port = start_metrics("127.0.0.1", 0, tls)
        url = f"https://127.0.0.1:{port}/metrics"
        anonymous = ssl.create_default_context(cafile=tls.ca_file)
        with pytest.raises((ssl.SSLError, OSError)):
            urllib.request.urlopen(url, context=anonymous, timeout=5).read()
        known = ssl.create_default_context(cafile=tls.ca_file)
        known.load_cert_chain(made["operator"], made["operator"].with_suffix(".key"))
        assert b"htnlift_rpc" in urllib.request.urlopen(url, context=known, timeout=5).read()
        metrics.shutdown()
    finally:
        configure_tls(TlsConfig())
    measured(
        "Learn by a robot's and the stack's certificate; Reset of robot2's map by robot1; /metrics without a client certificate",
        "PERMISSION_DENIED before the servicer (the operator's certificate passes; robot1 may reset its own "
        "maps, the stack any); /metrics refused at the TLS handshake",
    )


def test_reflection_streams_still_answer_through_the_read_deadlines(measured):
    from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase

    srv = _server(read_timeout_s=1.0)
    try:
        with grpc.insecure_channel(f"127.0.0.1:{srv.port}") as ch:
            db = ProtoReflectionDescriptorDatabase(ch)
            assert "grpc.health.v1.Health" in db.get_services()
            assert db.FindFileContainingSymbol("grpc.health.v1.Health").name.endswith("health.proto")
    finally:
        srv.stop(0)
    measured("server reflection (a request-and-response stream) under 1 s read deadlines", "answered")
