from __future__ import annotations

import pytest

from htnlift.stack.router import router_reachable

from .helpers import spawn, stop, wait_until, write_stack_config


@pytest.fixture
def stack_config(tmp_path):
    """(path, Config) of a config with free ports, isolated run dir."""
    return write_stack_config(tmp_path)


@pytest.fixture
def router(stack_config, tmp_path):
    path, cfg = stack_config
    proc = spawn(["router"], path, log=tmp_path / "router.log")
    wait_until(lambda: router_reachable(cfg), 15, "router listening")
    yield proc
    stop(proc)
