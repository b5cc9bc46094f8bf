"""One retry budget per outage of a host's link (common.rpc.Link): calls to a host that stopped
answering share the budget the first of them started, whichever service they ask, and so does
the wait for a bus route to vision's frames; an answer from the host stops the clock; an outage
older than a call's budget gives that call a fresh one. Real gRPC channels on 127.0.0.1: ports
nothing listens on, and a real health server; a real Zenoh router with no vision on it."""

from __future__ import annotations

import threading
import time
from concurrent import futures

import grpc
import pytest
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from htnlift.common.bus import Bus
from htnlift.common.contracts import ServiceError
from htnlift.common.rpc import Link, call, link_host
from htnlift.vision.client import RemoteMap

from .helpers import free_port

BUDGET_S = 1.5


def _check(port: int):
    stub = health_pb2_grpc.HealthStub(grpc.insecure_channel(f"127.0.0.1:{port}"))
    return stub.Check


def _failing_call(service: str, port: int, link: Link, retry_s: float = BUDGET_S) -> float:
    """Seconds a call to a port nothing listens on took to give up."""
    t0 = time.monotonic()
    with pytest.raises(ServiceError) as failed:
        call(service, _check(port), health_pb2.HealthCheckRequest(), 1.0, retry_s=retry_s, link=link)
    assert failed.value.code == "UNAVAILABLE"
    return time.monotonic() - t0


def test_calls_to_a_host_that_stopped_answering_share_the_first_ones_budget():
    link = Link("127.0.0.1")
    vision_port, llm_port = free_port(), free_port()
    t0 = time.monotonic()
    first = _failing_call("vision", vision_port, link, retry_s=0.5)  # a reset's short budget, spent retrying
    assert 0.45 <= first < 1.0
    second = _failing_call("llm", llm_port, link)  # begun while the outage is younger than its budget
    took = time.monotonic() - t0
    assert second < BUDGET_S - 0.3, f"a second service on the dead host waited {second:.1f} s: its own budget again"
    assert BUDGET_S - 0.05 <= took < BUDGET_S + 0.5  # both within one budget, from the first call's start
    # the outage is now older than a whole budget: a call after it (a link back, reconnecting) has its own
    assert _failing_call("vision", vision_port, link) >= BUDGET_S - 0.05


def test_an_answer_from_the_host_stops_the_clock_and_no_call_loses_its_own_budget():
    server = grpc.server(futures.ThreadPoolExecutor(2))
    health_pb2_grpc.add_HealthServicer_to_server(health.HealthServicer(), server)
    live = server.add_insecure_port("127.0.0.1:0")
    server.start()
    try:
        link = Link("127.0.0.1")
        dead = free_port()
        _failing_call("vision", dead, link)
        call("planner", _check(live), health_pb2.HealthCheckRequest(), 5.0, retry_s=BUDGET_S, link=link)
        # the host answered: the next failure's budget is its own again
        assert _failing_call("vision", dead, link) >= BUDGET_S - 0.05
    finally:
        server.stop(None)


def test_a_missing_bus_route_to_vision_runs_on_the_links_outage_clock(stack_config, router):
    _, cfg = stack_config
    with Bus(cfg.bus) as robot:  # a router, and no vision subscribed to the robot's frames
        view = RemoteMap(robot, f"127.0.0.1:{free_port()}", "r8", "ep-1", (0.0, 0.0), retry_s=BUDGET_S)
        view.link = Link("127.0.0.1")
        # the host stopped answering a call: the route's wait ends with that outage's budget
        t0 = time.monotonic()
        _failing_call("llm", free_port(), view.link, retry_s=0.5)
        with pytest.raises(ServiceError) as failed:
            view._wait_for_route()
        assert failed.value.code == "UNAVAILABLE" and "no route" in failed.value.details
        assert BUDGET_S - 0.05 <= time.monotonic() - t0 < BUDGET_S + 0.4
        # a route missing with no outage running starts the clock: a call begun during the wait shares it
        view.link = Link("127.0.0.1")
        waited: list[float] = []

        def wait() -> None:
            t = time.monotonic()
            with pytest.raises(ServiceError):
                view._wait_for_route()
            waited.append(time.monotonic() - t)

        waiter = threading.Thread(target=wait)
        t0 = time.monotonic()
        waiter.start()
        time.sleep(0.8)
        _failing_call("planner", free_port(), view.link)
        took = time.monotonic() - t0
        waiter.join(timeout=10)
        assert BUDGET_S - 0.05 <= waited[0] < BUDGET_S + 0.4
        assert took < BUDGET_S + 0.4, (
            f"a call begun 0.8 s into the route's wait ended {took:.1f} s after it: a budget of its own"
        )


def test_an_episodes_map_is_not_freed_through_a_link_not_answering(stack_config, router, caplog):
    _, cfg = stack_config
    with Bus(cfg.bus) as robot:
        view = RemoteMap(robot, f"127.0.0.1:{free_port()}", "r8", "ep-2", (0.0, 0.0), retry_s=BUDGET_S)
        view.link = Link("127.0.0.1")
        with caplog.at_level("WARNING", logger="htnlift.vision.client"):
            assert not view.free()  # the link answering: a reset tried, and it failed
            assert "vision map reset failed" in caplog.text
            caplog.clear()
            _failing_call("llm", free_port(), view.link, retry_s=0.2)  # the host stopped answering
            assert not view.link.answering()
            assert not view.free()  # left for before the next episode, no reset tried
            assert "vision map reset failed" not in caplog.text


def test_a_targets_host_is_what_its_services_share():
    assert link_host("stack.lan:50052") == link_host("stack.lan:50053") == "stack.lan"
    assert link_host("dns:///stack.lan:50052") == "stack.lan"
    assert link_host("ipv4:198.18.0.1:50051,198.18.0.2:50051") == "198.18.0.1,198.18.0.2"
    assert link_host("[::1]:50051") == "::1" and link_host("unix:/run/htnlift.sock") == "unix:/run/htnlift.sock"
