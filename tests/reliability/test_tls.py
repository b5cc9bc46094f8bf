"""Transport security as configured: gRPC with mutual TLS (a plaintext client, and a TLS client
without a certificate, are both turned away; one with the CA's certificate is served), and the
bus over Zenoh TLS (messages pass between two TLS sessions; a plaintext session reaches
nothing). Certificates are made here, self-signed, with openssl."""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import grpc
import pytest

from htnlift.common.bus import Bus
from htnlift.common.config import BusConfig, TlsConfig
from htnlift.common.messages import EpisodeEvent
from htnlift.common.pb import planner_pb2, planner_pb2_grpc
from htnlift.common.rpc import configure_tls, health_status

from ..helpers import free_port, spawn, stop, wait_serving, wait_until, write_stack_config

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is needed to make certificates")


def make_certificates(d: Path) -> dict[str, str]:
    """A CA, and a certificate it signed for 127.0.0.1 and localhost (server and client use)."""
    d.mkdir(parents=True, exist_ok=True)

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True)

    run(*"req -x509 -newkey rsa:2048 -nodes -days 2 -subj /CN=htnlift-test-CA -keyout ca.key -out ca.pem".split())
    (d / "ext.cnf").write_text(
        "subjectAltName=IP:127.0.0.1,DNS:localhost\nextendedKeyUsage=serverAuth,clientAuth\n"
        "basicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\n"
    )
    run(*"req -newkey rsa:2048 -nodes -subj /CN=localhost -keyout node.key -out node.csr".split())
    run(
        *"x509 -req -in node.csr -CA ca.pem -CAkey ca.key -CAcreateserial -days 2 -extfile ext.cnf -out node.pem".split()
    )
    return {"ca": str(d / "ca.pem"), "cert": str(d / "node.pem"), "key": str(d / "node.key")}


@pytest.fixture
def certs(tmp_path):
    try:
        return make_certificates(tmp_path / "certs")
    except subprocess.CalledProcessError as exc:
        pytest.fail(f"openssl failed: {exc.stderr.decode()[-300:]}")


def test_grpc_with_mutual_tls(tmp_path, certs, measured):
    tls = {"enabled": True, "ca_file": certs["ca"], "cert_file": certs["cert"], "key_file": certs["key"]}
    tls["client_auth"] = True
    path, cfg = write_stack_config(tmp_path, tls=tls)
    router = spawn(["router"], path, log=tmp_path / "router.log")
    proc = spawn(["serve", "planner"], path, log=tmp_path / "planner.log")
    try:
        configure_tls(cfg.tls)  # this process's channels too
        wait_serving(cfg.planner.target, proc, timeout_s=60)
        with grpc.secure_channel(cfg.planner.target, _client(certs)) as ch:
            assert planner_pb2_grpc.PlannerStub(ch).ListDomains(planner_pb2.ListDomainsRequest(), timeout=5) is not None
        configure_tls(TlsConfig())
        assert health_status(cfg.planner.target, timeout_s=2) == "UNREACHABLE"  # plaintext
        anonymous = grpc.ssl_channel_credentials(root_certificates=Path(certs["ca"]).read_bytes())
        with grpc.secure_channel(cfg.planner.target, anonymous) as ch:  # TLS, but no client certificate
            with pytest.raises(grpc.RpcError) as err:
                planner_pb2_grpc.PlannerStub(ch).ListDomains(planner_pb2.ListDomainsRequest(), timeout=5)
            assert err.value.code() == grpc.StatusCode.UNAVAILABLE
        measured(
            "gRPC with mutual TLS: plaintext client; TLS client without a certificate",
            "both turned away; a client with the CA's certificate served",
        )
    finally:
        configure_tls(TlsConfig())
        stop(proc)
        stop(router)


def _client(certs) -> grpc.ChannelCredentials:
    return grpc.ssl_channel_credentials(
        root_certificates=Path(certs["ca"]).read_bytes(),
        private_key=Path(certs["key"]).read_bytes(),
        certificate_chain=Path(certs["cert"]).read_bytes(),
    )


def test_the_bus_over_zenoh_tls(tmp_path, certs, measured):
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    bus_tls = {
        "tls_ca_file": certs["ca"],
        "tls_cert_file": certs["cert"],
        "tls_key_file": certs["key"],
        "tls_mutual": True,
        "connect": [endpoint],
    }
    path, cfg = write_stack_config(tmp_path, bus=bus_tls, router={"listen": [endpoint]})
    router = spawn(["router"], path, log=tmp_path / "router.log")
    heard: list[EpisodeEvent] = []
    try:
        time.sleep(1.0)
        assert router.poll() is None, (tmp_path / "router.log").read_text()[-2000:]
        with Bus(cfg.bus) as sub, Bus(cfg.bus) as pub:
            sub.subscribe("htnlift/test/tls", lambda m, k: heard.append(m), expect=EpisodeEvent)
            event = EpisodeEvent("r1", "e1", "start", "{}", 0)

            def delivered() -> bool:
                pub.publish("htnlift/test/tls", event)
                return bool(heard)

            wait_until(delivered, 15, "a message over TLS", period_s=0.3)
        assert heard[0] == event
        plain = BusConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"])
        caught: list[EpisodeEvent] = []
        with Bus(cfg.bus) as pub:
            try:
                with Bus(plain) as spy:  # a plaintext session cannot join the TLS router
                    spy.subscribe("htnlift/test/tls", lambda m, k: caught.append(m), expect=EpisodeEvent)
                    for _ in range(10):
                        pub.publish("htnlift/test/tls", event)
                        time.sleep(0.1)
            except Exception:
                pass  # refused outright: as good
        assert caught == []
        measured(
            "the bus over Zenoh mutual TLS; a plaintext session at the TLS port",
            "messages delivered over TLS; the plaintext session received nothing",
        )
    finally:
        stop(router)


def test_the_routers_generated_acl_lets_a_robot_publish_only_under_its_own_name(tmp_path, measured):
    """Issue 37, findings 6 and 13: any bus peer could publish frames for any robot and announce
    domains. With mutual bus TLS and fleet.hosts, the router's access control (generated_acl,
    from the fleet) lets a robot's certificate publish only under htnlift/<robot>/, and only the
    stack's hosts announce. The router runs in this process, the sessions are real Zenoh TLS."""
    import zenoh

    from htnlift.common.bus import DOMAINS_KEY, episode_key, generated_acl, zenoh_config
    from htnlift.common.config import Config
    from htnlift.common.messages import DomainVersionAnnounced
    from htnlift.stack.certs import make_certificates

    made = make_certificates(tmp_path / "certs", ["stack"], ["robot1", "robot2"], days=2)
    endpoint = f"tls/127.0.0.1:{free_port()}"

    def bus(name: str) -> BusConfig:
        pem = made[name]
        return BusConfig(
            mode="client",
            connect=[endpoint],
            tls_ca_file=str(tmp_path / "certs" / "ca.pem"),
            tls_cert_file=str(pem),
            tls_key_file=str(pem.with_suffix(".key")),
            tls_mutual=True,
        )

    config = Config(bus=bus("stack"))
    config.fleet.hosts, config.fleet.robots = ["stack"], ["robot1", "robot2"]
    router = zenoh.open(zenoh_config(config.bus, mode="router", listen=[endpoint], acl=generated_acl(config)))
    heard: set[tuple[str, str]] = set()
    try:
        with Bus(bus("stack")) as stack, Bus(bus("robot1")) as robot1:
            stack.subscribe("htnlift/**", lambda m, k: heard.add((k, getattr(m, "version", "") or m.stage)))
            time.sleep(0.5)
            for _ in range(10):
                robot1.publish(episode_key("robot1"), EpisodeEvent("robot1", "e", "own"))
                robot1.publish(episode_key("robot2"), EpisodeEvent("robot2", "e", "spoofed"))  # another's key
                robot1.publish(DOMAINS_KEY, DomainVersionAnnounced("v0009", "/x", "0" * 64))  # not a host
                stack.publish(DOMAINS_KEY, DomainVersionAnnounced("v0002", "/y", "0" * 64))
                stack.publish(episode_key("robot2"), EpisodeEvent("robot2", "e", "stack"))  # the stack's controller
                time.sleep(0.1)
            time.sleep(0.5)
    finally:
        router.close()
    assert heard == {
        (episode_key("robot1"), "own"),
        (DOMAINS_KEY, "v0002"),
        (episode_key("robot2"), "stack"),
    }, heard
    measured(
        "robot1's certificate publishing on robot2's key and announcing domains, through the generated ACL",
        "both dropped by the router; its own key and the stack's announcements delivered",
    )
