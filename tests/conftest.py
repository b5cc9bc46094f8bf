"""Shared fixtures. Reliability tests record what they measured (`measured(case, figure)`); with
RELIABILITY_JSON set, the figures and every test's outcome are written there when the
session ends, for `htnlift bench reliability` to turn into docs/reliability.md."""

from __future__ import annotations

import json
import os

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


FIGURES: list[dict] = []
OUTCOMES: dict[str, str] = {}


@pytest.fixture
def measured(request):
    def record(case: str, figure: str) -> None:
        FIGURES.append({"test": request.node.nodeid, "case": case, "figure": figure})

    return record


def pytest_configure(config):
    # pytest-xdist registers it; a venv without xdist (make test-vllm's) runs the same marks serially
    config.addinivalue_line("markers", "xdist_group(name): run these tests on one pytest-xdist worker")


def pytest_collection_modifyitems(config, items):
    """On both cores (pytest-xdist, --dist loadgroup), the tests of a module that share a
    module-scoped fixture (a stack of services, a trained model) run on one worker, so it is set
    up once; every other test goes to whichever worker is free."""
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        defs = info.name2fixturedefs.values() if info is not None else ()
        if any(d[-1].scope == "module" for d in defs if d):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    rep = outcome.get_result()
    if rep.when == "call" or (rep.when == "setup" and rep.outcome != "passed"):
        OUTCOMES[item.nodeid] = rep.outcome


def pytest_sessionfinish(session, exitstatus):
    path = os.environ.get("RELIABILITY_JSON")
    if path:
        with open(path, "w") as f:
            json.dump({"figures": FIGURES, "outcomes": OUTCOMES}, f, indent=1)
