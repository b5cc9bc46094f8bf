"""`htnlift health SERVICE` asks the right process (review of issue 37, finding 6): this host's
service on its health port (answered however full its gRPC port is), and a service whose
`address` names another host there, on its gRPC port (its health port is that host's
loopback). Real servers on 127.0.0.1, the real CLI in a subprocess."""

from __future__ import annotations

import yaml

from htnlift.common.config import ServiceConfig
from htnlift.common.rpc import RpcServer

from .helpers import free_port, run_cli


def _config(tmp_path, vision: dict):
    path = tmp_path / "htnlift.yaml"
    path.write_text(yaml.safe_dump({"run_dir": str(tmp_path / "run"), "vision": vision}))
    return path


def test_health_of_a_local_service_asks_its_health_port(tmp_path):
    srv = RpcServer("healthcli", "127.0.0.1", 0, [], health_port=free_port())
    srv.start()
    try:
        closed = free_port()  # nothing listens on the gRPC port the config names
        for vision in (
            {"grpc_port": closed, "health_port": srv.health_port},
            {"address": f"127.0.0.1:{closed}", "health_port": srv.health_port},  # a loopback address: this host
        ):
            out = run_cli(["--config", str(_config(tmp_path, vision)), "health", "vision", "--timeout", "2"], 25)
            assert out.returncode == 0 and "vision: SERVING" in out.stdout, (vision, out.stdout, out.stderr[-2000:])
    finally:
        srv.stop(0)


def test_health_of_a_service_on_another_host_asks_its_address(tmp_path):
    srv = RpcServer("healthcli", "127.0.0.1", 0, [])  # no health server: a remote stack's is its loopback
    srv.start()
    try:
        # a target through gRPC's resolver stands for another host's name; still 127.0.0.1 here
        vision = {"address": f"dns:///127.0.0.1:{srv.port}", "health_port": free_port()}
        out = run_cli(["--config", str(_config(tmp_path, vision)), "health", "vision", "--timeout", "2"], 25)
        assert out.returncode == 0 and "vision: SERVING" in out.stdout, (out.stdout, out.stderr[-2000:])
    finally:
        srv.stop(0)


def test_which_target_a_health_check_asks():
    local = ServiceConfig(grpc_port=50052, health_port=50062)
    assert local.check_target == "127.0.0.1:50062"
    assert ServiceConfig(address="localhost:50052", health_port=50062).check_target == "127.0.0.1:50062"
    assert ServiceConfig(address="stack:50052", health_port=50062).check_target == "stack:50052"
    assert ServiceConfig(address="198.18.0.2:50052", health_port=50062).check_target == "198.18.0.2:50052"
    assert ServiceConfig(grpc_port=50052, health_host="::1", health_port=50062).health_target == "[::1]:50062"
    assert ServiceConfig(grpc_port=50052, health_port=0).check_target == "127.0.0.1:50052"


def test_a_moved_grpc_port_moves_its_health_port():
    """Review of issue 37, finding 10: a second stack on other gRPC ports collided with the first
    one's health ports 50061-50065."""
    from htnlift.common.config import load_config

    cfg = load_config(None, env={"HTNLIFT_PLANNER__GRPC_PORT": "6003"})
    assert cfg.planner.health_port == 6013 and cfg.llm.health_port == 50061  # the others as they were
    both = load_config(None, env={"HTNLIFT_PLANNER__GRPC_PORT": "6003", "HTNLIFT_PLANNER__HEALTH_PORT": "7003"})
    assert both.planner.health_port == 7003
    assert load_config(None, env={"HTNLIFT_VISION__GRPC_PORT": "0"}).vision.health_port == 0
