"""The controller as a robot-side process: it knows only the router endpoint and the
services' gRPC addresses (environment only, no config file), and reaches the stack."""

from __future__ import annotations

import re
import urllib.request

from htnlift.common.bus import Bus

from .helpers import clean_env, free_port, spawn, stop, wait_serving, wait_until


def test_controller_reaches_stack_by_endpoints_alone(stack_config, router, tmp_path):
    path, cfg = stack_config
    others = [spawn(["serve", n], path, log=tmp_path / f"{n}.log") for n in ("llm", "vision", "planner")]
    grpc_port, metrics_port = free_port(), free_port()
    env = clean_env(
        HTNLIFT_BUS__MODE="client",
        HTNLIFT_BUS__CONNECT=cfg.bus.connect[0],
        HTNLIFT_LLM__ADDRESS=cfg.llm.target,
        HTNLIFT_VISION__ADDRESS=cfg.vision.target,
        HTNLIFT_PLANNER__ADDRESS=cfg.planner.target,
        HTNLIFT_CONTROLLER__GRPC_PORT=str(grpc_port),
        HTNLIFT_CONTROLLER__METRICS_PORT=str(metrics_port),
        HTNLIFT_CONTROLLER__HEALTH_PORT=str(free_port()),  # not the default's: a stack may be up here
        HTNLIFT_ROBOT="kitchen-robot",
    )
    controller = spawn(["serve", "controller"], None, env=env, log=tmp_path / "controller.log")
    try:
        for n, p in zip(("llm", "vision", "planner"), others):
            wait_serving(cfg.service(n).target, p)
        wait_serving(f"127.0.0.1:{grpc_port}", controller)

        def deps_up() -> bool:
            text = urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5).read().decode()
            found = dict(
                re.findall(r'htnlift_dependency_healthy\{dependency="(\w+)",service="controller"\} (\S+)', text)
            )
            return found == {"llm": "1.0", "vision": "1.0", "planner": "1.0"}

        wait_until(deps_up, 15, "controller sees llm, vision, planner healthy")
        with Bus(cfg.bus) as bus:
            wait_until(lambda: {"controller", "planner"} <= {a.name for a in bus.alive()}, 10, "tokens via router")
    finally:
        stop(controller)
        for p in others:
            stop(p)
    assert '"bus_mode": "client"' in (tmp_path / "controller.log").read_text()
