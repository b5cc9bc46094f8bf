"""TLS on a stack host with nothing else configured (review of issue 37, finding 7): the stack's
own tools and controller present the host's certificate, which the default auth lists
(["operator"]) did not name, so `htnlift run`, `learn --through-stack` and the controller's map
resets were refused, and the refused resets were swallowed. Now the server's own certificate is
the stack's identity, admitted like fleet.hosts; other certificates are still refused, and a
failed reset is logged. Real gRPC servers over mutual TLS on 127.0.0.1, in this process."""

from __future__ import annotations

import logging

import grpc

from htnlift.common.config import Config, TlsConfig
from htnlift.common.pb import controller_pb2, controller_pb2_grpc, vision_pb2, vision_pb2_grpc
from htnlift.common.rpc import RpcServer, certificate_names, configure_tls, registration
from htnlift.common.service import auth_policy
from htnlift.vision.client import RemoteMap


def _tls(certs, name: str) -> TlsConfig:
    pem = certs / f"{name}.pem"
    return TlsConfig(
        enabled=True, ca_file=str(certs / "ca.pem"), cert_file=str(pem), key_file=str(pem.with_suffix(".key"))
    )


def test_the_stacks_own_certificate_may_call_the_mutating_rpcs_without_fleet_hosts(tmp_path, caplog):
    from htnlift.stack.certs import make_certificates

    certs = tmp_path / "certs"
    made = make_certificates(certs, ["stack"], ["robot1"], days=2)
    assert certificate_names(str(made["stack"])) == {"stack"}
    configure_tls(_tls(certs, "stack"))  # this process: the stack host's services and tools
    srv = None
    try:
        config = Config()  # fleet.hosts unset, auth.* the defaults
        srv = RpcServer(
            "tlsid",
            "127.0.0.1",
            0,
            [
                registration(vision_pb2, vision_pb2_grpc, "Vision"),
                registration(controller_pb2, controller_pb2_grpc, "Controller"),
            ],
            policy=auth_policy(config),
        )
        srv.start()
        target = f"127.0.0.1:{srv.port}"
        ca = (certs / "ca.pem").read_bytes()

        def code(name: str, rpc) -> grpc.StatusCode:
            pem = made[name]
            creds = grpc.ssl_channel_credentials(ca, pem.with_suffix(".key").read_bytes(), pem.read_bytes())
            with grpc.secure_channel(target, creds) as ch:
                try:
                    rpc(ch)
                except grpc.RpcError as exc:
                    return exc.code()
            return grpc.StatusCode.OK

        def run_episode(ch):
            controller_pb2_grpc.ControllerStub(ch).RunEpisode(controller_pb2.RunEpisodeRequest(), timeout=5)

        def reset(ch):
            key = vision_pb2.MapKey(robot="robot2", episode_id="e")
            vision_pb2_grpc.VisionStub(ch).Reset(vision_pb2.ResetRequest(key=key), timeout=5)

        def begin(robot: str):
            def rpc(ch):
                key = vision_pb2.MapKey(robot=robot, episode_id="e")
                vision_pb2_grpc.VisionStub(ch).Begin(vision_pb2.BeginRequest(key=key), timeout=5)

            return rpc

        passed = grpc.StatusCode.UNIMPLEMENTED  # past the policy, answered by the (unimplemented) servicer
        # Vision.Begin (maps made only by an authorised call): the stack, or a robot for its own map
        assert code("stack", begin("robot2")) == passed and code("robot1", begin("robot1")) == passed
        assert code("robot1", begin("robot2")) == grpc.StatusCode.PERMISSION_DENIED
        assert code("stack", run_episode) == passed and code("stack", reset) == passed
        assert code("operator", run_episode) == passed
        assert code("robot1", run_episode) == grpc.StatusCode.PERMISSION_DENIED
        assert code("robot1", reset) == grpc.StatusCode.PERMISSION_DENIED  # another robot's map
        # a reset the policy refuses (robot1 resetting robot2's map) is logged, not swallowed
        view = RemoteMap.__new__(RemoteMap)  # only what reset uses: its stub, key and link (no outage clock)
        view.key, view.link = vision_pb2.MapKey(robot="robot2", episode_id="e"), None
        with grpc.secure_channel(
            f"127.0.0.1:{srv.port}",
            grpc.ssl_channel_credentials(ca, (certs / "robot1.key").read_bytes(), (certs / "robot1.pem").read_bytes()),
        ) as ch:
            view.stub = vision_pb2_grpc.VisionStub(ch)
            with caplog.at_level(logging.WARNING, logger="htnlift.vision.client"):
                view.reset()
        (record,) = [r for r in caplog.records if "reset failed" in r.getMessage()]
        assert record.code == "PERMISSION_DENIED" and "auth.reset" in record.error
    finally:
        if srv is not None:
            srv.stop(0)
        configure_tls(TlsConfig())
