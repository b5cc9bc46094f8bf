"""The OpenAI face against a client that drips its request (review of issue 37, finding 14): the
handler's 30 s timeout is per recv, so 16 connections sending a header byte every 29 s held
every slot without a key. Now a request's line, headers and body must arrive within
read_timeout_s of its start: the dripping connection is closed, its slot and thread come back,
and an honest request is answered meanwhile. A real HTTP server on 127.0.0.1 in this process."""

from __future__ import annotations

import http.client
import socket
import threading
import time
from types import SimpleNamespace

from htnlift.llm.openai_api import serve_openai

from ..helpers import free_port, wait_until


def _models(port: int) -> int:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    conn.request("GET", "/v1/models")
    status = conn.getresponse().status
    conn.close()
    return status


def test_a_request_dripped_a_byte_at_a_time_is_cut_at_the_read_deadline(measured):
    port = free_port()
    server = serve_openai(
        SimpleNamespace(backend_name="stub"), "127.0.0.1", port, max_connections=2, read_timeout_s=1.0
    )
    try:
        threads = threading.active_count()
        drips = [socket.create_connection(("127.0.0.1", port), timeout=5) for _ in range(2)]  # every slot
        request = b"GET /v1/models HTTP/1.1\r\nHost: x\r\nX-Slow: " + b"y" * 100
        t0 = time.perf_counter()
        cut_after = None
        for byte in request:
            try:
                for s in drips:
                    s.sendall(bytes([byte]))
            except OSError:  # closed by the server
                cut_after = time.perf_counter() - t0
                break
            time.sleep(0.05)  # far inside the per-recv timeout
        if cut_after is None:
            raise AssertionError("the dripped request was never cut")
        assert cut_after < 3.0
        for s in drips:
            s.close()
        assert _models(port) == 200  # the slots came back
        wait_until(lambda: threading.active_count() <= threads + 1, 5, "the connection threads gone")
    finally:
        server.shutdown()
        server.server_close()
    measured(
        "2 connections dripping a request a byte every 50 ms at the OpenAI face (2 connections, read deadline 1 s)",
        f"both closed {cut_after:.1f} s in; an honest request answered 200 after",
    )
