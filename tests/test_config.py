from __future__ import annotations

from pathlib import Path

import pytest

from htnlift.common.config import ConfigError, load_config


def test_defaults_bind_loopback():
    cfg = load_config(None, env={})
    assert cfg.bus.connect == ["tcp/127.0.0.1:7447"] and cfg.router.listen == ["tcp/127.0.0.1:7447"]
    for name in ("llm", "vision", "planner", "controller", "learner"):
        assert cfg.service(name).host == "127.0.0.1"
    assert cfg.alfred_path == (Path.cwd() / "../shared/alfred").resolve()  # the working directory, never the install


def test_file_then_environment(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("robot: kitchen1\nplanner:\n  grpc_port: 6000\nbus:\n  mode: peer\n")
    cfg = load_config(
        f,
        env={
            "HTNLIFT_PLANNER__GRPC_PORT": "6001",
            "HTNLIFT_BUS__CONNECT": "tcp/a:1, tcp/b:2",
            "HTNLIFT_ALFRED_ROOT": "/data/alfred",
            "HTNLIFT_BUS__MULTICAST_SCOUTING": "no",
        },
    )
    assert cfg.robot == "kitchen1" and cfg.bus.mode == "peer"
    assert cfg.planner.grpc_port == 6001 and cfg.planner.target == "127.0.0.1:6001"
    assert cfg.bus.connect == ["tcp/a:1", "tcp/b:2"] and cfg.bus.multicast_scouting is False
    assert str(cfg.alfred_path) == "/data/alfred"


def test_config_file_from_environment(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("robot: r9\n")
    assert load_config(None, env={"HTNLIFT_CONFIG": str(f)}).robot == "r9"


@pytest.mark.parametrize(
    "text,env,match",
    [
        ("plannr:\n  grpc_port: 1\n", {}, "unknown key.*plannr"),
        ("planner:\n  grpc_port: many\n", {}, "planner.grpc_port: expected int"),
        ("- a\n- b\n", {}, "top level must be a mapping"),
        ("a: [\n", {}, "not valid YAML"),
        ("", {"HTNLIFT_BUS__MULTICAST_SCOUTING": "maybe"}, "bus.multicast_scouting: expected a boolean"),
    ],
)
def test_bad_config_names_the_problem(tmp_path, text, env, match):
    f = tmp_path / "c.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_config(f, env=env)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.yaml", env={})


def test_overriding_one_key_keeps_the_section_defaults():
    cfg = load_config(None, env={"HTNLIFT_PLANNER__TIMEOUT_S": "2.5", "HTNLIFT_LLM__ADDRESS": "gpu-box:50051"})
    assert cfg.planner.timeout_s == 2.5 and cfg.planner.grpc_port == 50053 and cfg.planner.metrics_port == 9103
    assert cfg.llm.target == "gpu-box:50051" and cfg.llm.metrics_port == 9101


def test_a_call_keepalive_is_off_or_a_sane_period():
    assert load_config(None, env={}).call_keepalive_s == 0.0
    assert load_config(None, env={"HTNLIFT_CALL_KEEPALIVE_S": "4"}).call_keepalive_s == 4.0
    for bad in ("0.2", "-1", "1e6", "nan"):
        with pytest.raises(ConfigError, match="call_keepalive_s"):
            load_config(None, env={"HTNLIFT_CALL_KEEPALIVE_S": bad})
