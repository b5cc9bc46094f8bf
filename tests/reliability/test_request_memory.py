"""What uploads may hold of a service's memory (review of issue 37, finding 3): every call's
request is read before admission, and gRPC buffers a message until it is whole, so 256 calls
each sending most of 64 MiB and stalling once pinned gigabytes. Now a request larger than the
service's max_request_bytes is refused from its length, and at most max_reading calls are read
at once: the next takes the slot of the call that has read longest (a stalled upload, cancelled)
before any byte of its own message is asked for, while health answers. Real gRPC servers on 127.0.0.1 in this process, as in
test_stalled_calls.py."""

from __future__ import annotations

import threading
import time

import grpc
import pytest

from htnlift.common.config import HDDL_MAX_TEXT_BYTES, load_config
from htnlift.common.metrics import RPC_READS_EVICTED, RPC_READS_REFUSED
from htnlift.common.pb import vision_pb2, vision_pb2_grpc
from htnlift.common.rpc import RpcServer, channel, health_status, registration

from ..helpers import free_port

GET_MAP = "/htnlift.v1.Vision/GetMap"


def _server(**kw) -> RpcServer:
    # no servicer: every RPC that reaches its handler answers UNIMPLEMENTED
    srv = RpcServer("memtest", "127.0.0.1", 0, [registration(vision_pb2, vision_pb2_grpc, "Vision")], **kw)
    srv.start()
    return srv


def _get_map(target: str, robot: str, timeout_s: float = 5.0) -> grpc.StatusCode:
    with channel(target) as ch:
        try:
            vision_pb2_grpc.VisionStub(ch).GetMap(
                vision_pb2.GetMapRequest(key=vision_pb2.MapKey(robot=robot, episode_id="e")), timeout=timeout_s
            )
        except grpc.RpcError as exc:
            return exc.code()
    return grpc.StatusCode.OK


def test_a_request_over_max_request_bytes_is_refused_and_a_smaller_one_is_read():
    srv = _server(max_request_bytes=64 * 1024)
    try:
        target = f"127.0.0.1:{srv.port}"
        assert _get_map(target, "r" * 1000) == grpc.StatusCode.UNIMPLEMENTED  # read, and reached its handler
        assert _get_map(target, "r" * (200 * 1024)) == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert health_status(target, timeout_s=1.0) == "SERVING"
    finally:
        srv.stop(0)


def test_a_call_beyond_max_reading_takes_the_slot_of_the_longest_stalled_upload(measured):
    """With every read slot held by stalled uploads, a new call cancels the one that has read
    longest (past READ_EVICT_AFTER_S) and takes its slot: it is served at once, not refused until
    the stalls' read deadlines, and nothing more is held."""
    srv = _server(read_timeout_s=20.0, max_reading=4, health_port=free_port())
    target, health = f"127.0.0.1:{srv.port}", f"127.0.0.1:{srv.health_port}"
    release = threading.Event()

    def never():
        release.wait()
        return
        yield

    ch = grpc.insecure_channel(target, options=[("grpc.use_local_subchannel_pool", 1)])
    stalled = []
    for _ in range(4):  # oldest first
        stalled.append(
            ch.stream_unary(GET_MAP, request_serializer=bytes, response_deserializer=bytes).future(never(), timeout=30)
        )
        time.sleep(0.05)
    evicted_before = RPC_READS_EVICTED.labels("memtest")._value.get()
    refused_before = RPC_READS_REFUSED.labels("memtest")._value.get()
    try:
        time.sleep(0.3)  # the four are being read (their message never comes)
        t0 = time.perf_counter()
        assert _get_map(target, "honest") == grpc.StatusCode.UNIMPLEMENTED  # read and answered
        served_in = time.perf_counter() - t0
        assert served_in < 2.0  # at READ_EVICT_AFTER_S, far from the stalls' 20 s read deadline
        with pytest.raises(grpc.RpcError) as first:
            stalled[0].result(timeout=5)
        assert first.value.code() == grpc.StatusCode.CANCELLED  # the longest reading gave its slot
        assert all(not f.done() for f in stalled[1:])  # the rest still hold theirs
        assert RPC_READS_EVICTED.labels("memtest")._value.get() - evicted_before == 1
        assert RPC_READS_REFUSED.labels("memtest")._value.get() == refused_before
        assert health_status(health, timeout_s=1.0) == "SERVING"
    finally:
        release.set()
        ch.close()
        srv.stop(0)
    measured(
        "a fifth call while 4 stalled uploads fill max_reading 4 (read_timeout_s 20)",
        f"served in {served_in:.2f} s: the longest-reading stalled upload was cancelled for its slot; health SERVING",
    )


def test_request_size_defaults_fit_the_largest_honest_request():
    cfg = load_config(None, env={})
    assert cfg.planner.max_request_bytes > 2 * HDDL_MAX_TEXT_BYTES  # a PlanHDDL domain and problem at their largest
    assert cfg.llm.max_request_bytes > cfg.llm.max_embed_texts * cfg.llm.max_input_chars  # an ASCII Embed at its cap
    for name in ("vision", "controller", "learner"):  # keys, paths and an instruction: KiBs
        assert cfg.service(name).max_request_bytes <= 1 << 20
    # what uploads may hold at once, against the shipped container limits (deploy/compose.yaml)
    assert cfg.planner.max_reading * cfg.planner.max_request_bytes < 512 << 20  # of 2 GiB
    assert cfg.llm.max_reading * cfg.llm.max_request_bytes <= 1 << 30  # of 4 GiB


def test_calls_waiting_for_a_read_slot_are_served_in_order_of_arrival():
    """A flood's calls that arrived first are first in line, so an honest call waits behind at most
    the calls ahead of it, never behind every call that arrives after it."""
    from htnlift.common.rpc import _ReadingSlots

    slots = _ReadingSlots("order", 2, evict_after_s=0.2)
    cancelled: list[str] = []
    held = [slots.take(lambda name=name: cancelled.append(name), 1.0) for name in ("a", "b")]
    assert None not in held and len(slots) == 2
    order: list[int] = []

    def wait(i: int) -> None:
        assert slots.take(lambda: None, 5.0) is not None
        order.append(i)

    threads = [threading.Thread(target=wait, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
        time.sleep(0.02)
    for t in threads:
        t.join(10)
    assert order == [0, 1, 2, 3] and cancelled == ["a", "b"] and len(slots) == 2
    t0 = time.monotonic()
    assert slots.take(lambda: None, 0.05) is None  # every reader younger than evict_after_s: refused
    assert time.monotonic() - t0 < 0.5
