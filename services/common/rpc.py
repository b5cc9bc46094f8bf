"""gRPC helpers: a server with health, reflection and metrics; channels and health probes."""

from __future__ import annotations

import collections
import contextvars
import heapq
import logging
import random
import threading
import time
from collections.abc import Callable, Iterable
from concurrent import futures
from dataclasses import dataclass
from pathlib import Path

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from .config import ConfigError, TlsConfig
from .contracts import ServiceError
from .metrics import RPC_READ_TIMEOUTS, RPC_READS_EVICTED, RPC_READS_REFUSED, RPC_REQUESTS, RPC_SECONDS
from .paths import public_error

log = logging.getLogger("htnlift.rpc")

HEALTH_SERVICE = health.SERVICE_NAME
# the largest gRPC message sent, and received by a client: a full semantic map (C+2 channels of
# 320 x 320) is about 12 MB. A server receives at most its <service>.max_request_bytes
GRPC_MAX_MESSAGE_BYTES = 64 * 1024 * 1024
MESSAGE_OPTIONS = [
    ("grpc.max_send_message_length", GRPC_MAX_MESSAGE_BYTES),
    ("grpc.max_receive_message_length", GRPC_MAX_MESSAGE_BYTES),
]
KEEPALIVE_MS = 30000  # the servers' scale of pings (below): rare, a busy host answers late
# a channel whose server went away tries again at most this long apart: gRPC's default grows to
# 120 s, so a controller that kept calling a planner while it restarted (a minute on a loaded
# machine) waited out its next call's deadline for a reconnect the restarted planner was ready for
MAX_RECONNECT_BACKOFF_MS = 2000
# config.call_keepalive_s (0: the default): a robot's controller pings its calls' connections
# and gives a dead one up within 2.5 times it, not at a call's deadline or the kernel's TCP
# timeout (a cut during an LLM call reported 53 s after the cut). Servers take pings without strikes
_call_keepalive_s = 0.0
# a server takes clients' pings (call_keepalive_s): by default it allows one per 5 minutes
# without data and answers a third early one with GOAWAY ("too many pings"), which ends every
# call longer than a minute.
# No strikes at all: while vLLM compiled on both cores for four minutes, the llm server sent
# GOAWAY to a client pinging every 30 s and ended its first generation (pings read late on a
# busy machine look early); answering a ping allocates nothing
SERVER_KEEPALIVE = [
    ("grpc.http2.min_recv_ping_interval_without_data_ms", KEEPALIVE_MS // 2),
    ("grpc.http2.max_ping_strikes", 0),
    ("grpc.keepalive_permit_without_calls", 1),
]
# Servicer registrations: (add_XServicer_to_server, servicer, full service name)
Registration = tuple[Callable[[object, grpc.Server], None], object, str]


RESERVED_WORKERS = 2  # of `workers`, no request runs on them (workers - 2 run at once)
HEALTH_THREADS = 2  # the health server's threads
HEALTH_MAX_STREAMS = 16  # health checks the health server holds at once
READ_SLOT_WAIT_S = 2.0  # a call waits this long at most for one of max_reading, then is refused
# with every read slot taken, a new call cancels the longest-reading call once it has read this
# long: a slowloris flood then holds a slot for about this long, not read_timeout_s, and an
# honest request (read in milliseconds) always gets in. Only under pressure does a slow honest
# upload lose its slot; with slots free it keeps its whole read_timeout_s
READ_EVICT_AFTER_S = 0.5
HEALTH_MAX_REQUEST_BYTES = 4096  # a HealthCheckRequest names one service
MAX_STREAMS_PER_CONNECTION = 100  # HTTP/2 streams one connection may hold at a server (RFC 9113: not below 100)
# the server pings its clients: a vanished one's connection (and calls) are closed. Rarely, and
# with a minute for the ack: a CPU-starved host reads acks late (see SERVER_KEEPALIVE), and a
# ping timeout closes every call on the connection (a long Generate, a PlanHDDL)
SERVER_KEEPALIVE_PING = [
    ("grpc.keepalive_time_ms", 10 * KEEPALIVE_MS),
    ("grpc.keepalive_timeout_ms", 2 * KEEPALIVE_MS),
    ("grpc.http2.max_pings_without_data", 0),
]


class _ReadingSlots:
    """The calls whose message is being read, at most `limit` of them, and the calls waiting for
    a slot, served in order of arrival. The first in line takes a free slot, or, when every slot
    is taken, cancels the call that has been reading longest once it has read READ_EVICT_AFTER_S
    (a stalled upload, most likely) and takes its slot. A call that has waited wait_s leaves the
    line and is refused. In order, so a flood of stalled calls delays an honest one by about
    (calls ahead of it / limit) x READ_EVICT_AFTER_S; a victim's memory is freed as gRPC ends it."""

    def __init__(self, service: str, limit: int, evict_after_s: float = READ_EVICT_AFTER_S) -> None:
        self.service = service
        self.limit = max(limit, 1)
        self.evict_after_s = evict_after_s
        self._cond = threading.Condition()
        self._readers: dict[int, tuple[float, Callable[[], None]]] = {}  # insertion order = age
        self._line: collections.deque[int] = collections.deque()  # waiting tickets, first come first
        self._seq = 0

    def take(self, cancel: Callable[[], None], wait_s: float) -> int | None:
        """A token for a slot, or None when none came free within wait_s."""
        give_up = time.monotonic() + max(wait_s, 0.0)
        victim = None
        with self._cond:
            self._seq += 1
            ticket = self._seq
            self._line.append(ticket)
            try:
                while True:
                    now = time.monotonic()
                    if self._line[0] == ticket:
                        if len(self._readers) < self.limit:
                            break
                        oldest = next(iter(self._readers))
                        started, victim_cancel = self._readers[oldest]
                        if now - started >= self.evict_after_s:
                            del self._readers[oldest]
                            victim = victim_cancel
                            break
                        wake = min(give_up, started + self.evict_after_s)
                    else:
                        wake = give_up
                    if now >= give_up:
                        return None
                    self._cond.wait(max(wake - now, 0.005))
            finally:
                self._line.remove(ticket)
                self._cond.notify_all()  # the next in line may go
            self._readers[ticket] = (time.monotonic(), cancel)
        if victim is not None:
            RPC_READS_EVICTED.labels(self.service).inc()
            victim()  # outside the lock: cancelling wakes the victim's thread, which calls give_back
        return ticket

    def give_back(self, token: int) -> None:
        with self._cond:
            if self._readers.pop(token, None) is not None:
                self._cond.notify_all()

    def __len__(self) -> int:
        with self._cond:
            return len(self._readers)


class _Watchdog:
    """One thread that cancels calls past their deadline: a request whose message has not
    arrived by its read deadline, a stream past its stream_max_s. Cancelling a call wakes the thread
    waiting for its message, so a stalled upload holds a thread for read_timeout_s at most."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._heap: list[tuple[float, int, Callable[[], None]]] = []
        self._armed: set[int] = set()
        self._seq = 0
        self._thread: threading.Thread | None = None

    def arm(self, after_s: float, cancel: Callable[[], None]) -> int:
        with self._cond:
            self._seq += 1
            heapq.heappush(self._heap, (time.monotonic() + after_s, self._seq, cancel))
            self._armed.add(self._seq)
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="rpc-watchdog", daemon=True)
                self._thread.start()
            self._cond.notify()
            return self._seq

    def disarm(self, token: int) -> None:
        """The deadline's action will not run (unless it is already running: a message that
        arrives just at its deadline may have its call cancelled all the same, which is benign)."""
        with self._cond:
            self._armed.discard(token)
            # a disarmed entry leaves the heap when it reaches the top; while one long deadline is
            # there, every honest call's entry (and the context its action holds) would stay:
            # rebuilt once the dead entries outnumber the live ones
            if len(self._heap) > 2 * len(self._armed) + 64:
                self._heap = [e for e in self._heap if e[1] in self._armed]
                heapq.heapify(self._heap)

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._heap and self._heap[0][1] not in self._armed:
                    heapq.heappop(self._heap)  # disarmed: its call ended in time
                if not self._heap:
                    self._cond.wait()
                    continue
                due, token, cancel = self._heap[0]
                if due > time.monotonic():
                    self._cond.wait(due - time.monotonic())
                    continue
                heapq.heappop(self._heap)
                self._armed.discard(token)
            try:
                cancel()
            except Exception:  # a call that ended meanwhile
                pass


_WATCHDOG = _Watchdog()


def after(seconds: float, action: Callable[[], None]) -> Callable[[], None]:
    """action run on the watchdog's thread once seconds have passed, unless the function this
    returns is called first (a deadline for any reader: the OpenAI face's request line and headers)."""
    token = _WATCHDOG.arm(seconds, action)
    return lambda: _WATCHDOG.disarm(token)


@dataclass(frozen=True)
class Rule:
    """Who may call one RPC: certificate common names ("*": any the CA signed), and optionally
    owner(request), a name whose certificate may call it for that request (a robot, its map)."""

    names: frozenset[str]
    owner: Callable[[object], str] | None = None
    key: str = ""  # the auth.<key> config naming them, for the refusal


def peer_names(context) -> frozenset[str]:
    """The common names of the caller's certificate (mutual TLS); empty without TLS."""
    try:
        names = context.auth_context().get("x509_common_name", [])
    except Exception:
        return frozenset()
    return frozenset(n.decode(errors="replace") for n in names)


def _authorised(rule: Rule, request, context) -> bool:
    names = peer_names(context)
    if names & rule.names or (names and "*" in rule.names):
        return True
    if rule.owner is not None:
        try:
            return rule.owner(request) in names
        except Exception:
            return False
    return False


# The deadline (time.monotonic) of the call this thread serves, set by the admission interceptor
# from the caller's: work deep inside a handler (a wait for the model, a decoding step) checks it,
# so a call its caller gave up on stops instead of holding what the next call waits for. Unset
# (None) in-process and for a caller that gave no deadline.
_CALL_DEADLINE: contextvars.ContextVar[float | None] = contextvars.ContextVar("call_deadline", default=None)
NO_DEADLINE_S = 1e8  # gRPC reports "no deadline" as about 3e9 seconds left on some versions


class DeadlinePassed(Exception):
    """The caller's deadline passed while its call was served: answered DEADLINE_EXCEEDED."""


def time_left() -> float | None:
    """Seconds until the served call's deadline, None when it has none."""
    deadline = _CALL_DEADLINE.get()
    return None if deadline is None else deadline - time.monotonic()


def check_deadline(what: str) -> None:
    """Raise DeadlinePassed when the served call's deadline has passed (what: where it was)."""
    left = time_left()
    if left is not None and left <= 0:
        raise DeadlinePassed(f"the caller's deadline passed {what}")


class AdmissionInterceptor(grpc.ServerInterceptor):
    """Every call's request read under a deadline (read_timeout_s after its headers; the call is
    cancelled if its message has not come), so a stalled upload holds its thread no longer; then,
    for the service's own unary RPCs: the authorisation policy (with TLS: who may call the
    mutating RPCs), and admission of at most max_inflight at once (more get RESOURCE_EXHAUSTED
    at once, not a queue). Every request is counted and timed by method and status code, and the
    details of every refusal pass through paths.public_error (no server path reaches a caller).

    How a stalled upload holds nothing: gRPC reads a unary request's message on the call's
    thread before any handler runs, and cannot time the read out. The interceptor runs before
    that, on gRPC's polling thread, and hands gRPC a request-streaming handler instead, so the
    call reaches this code at once; the message is then read here, with the watchdog armed to
    cancel the call at the read deadline."""

    def __init__(
        self,
        service: str,
        max_inflight: int,
        read_timeout_s: float = 10.0,
        policy: dict[str, Rule] | None = None,
        health_only: bool = False,
        max_reading: int = 32,
        stream_max_s: float = 60.0,
    ) -> None:
        self.stream_max_s = stream_max_s
        self.service = service
        self.max_inflight = max_inflight
        self.read_timeout_s = max(read_timeout_s, 0.05)
        self.policy = policy or {}
        self.health_only = health_only
        self._slots = threading.BoundedSemaphore(max(max_inflight, 1))
        # calls whose message is being read: gRPC buffers a message until it is whole, so this
        # (times max_request_bytes) bounds the memory uploads hold
        self.max_reading = max(max_reading, 1)
        self._reading = _ReadingSlots(service, self.max_reading)

    def intercept_service(self, continuation, handler_call_details):
        handler = continuation(handler_call_details)
        full = handler_call_details.method
        if handler is None or (self.health_only and not full.startswith(f"/{HEALTH_SERVICE}/")):
            return None  # UNIMPLEMENTED
        if full == f"/{HEALTH_SERVICE}/Watch":  # a watch holds a thread for its whole life: not served
            return grpc.stream_unary_rpc_method_handler(_refuse_watch)
        if handler.request_streaming or handler.response_streaming:
            return self._streaming(handler)
        method = full.rsplit("/", 1)[-1]
        own = not full.startswith("/grpc.")  # health and reflection: never refused, never counted
        rule = self.policy.get(full) if _TLS is not None else None
        wrapped = self._unary(handler.unary_unary, method, own, rule)
        return grpc.stream_unary_rpc_method_handler(
            wrapped,
            request_deserializer=handler.request_deserializer,
            response_serializer=handler.response_serializer,
        )

    def _read(self, requests, context, timed_out: list | None = None):
        """The one request message, read under the read deadline; None when the call ends first
        (timed_out gets an entry when the deadline ended it)."""

        def cancel() -> None:
            if timed_out is not None:
                timed_out.append(True)
            context.cancel()

        # before any byte of it is asked for (a call not yet read holds no more than gRPC's first
        # flow-control window); a burst waits a moment for a slot (or takes a stalled one's)
        slot = self._reading.take(context.cancel, min(READ_SLOT_WAIT_S, self.read_timeout_s))
        if slot is None:
            RPC_READS_REFUSED.labels(self.service).inc()
            context.abort(
                grpc.StatusCode.RESOURCE_EXHAUSTED, f"busy: {self.max_reading} requests being received; try again"
            )
            return None  # abort raises; this is for the type checker
        token = _WATCHDOG.arm(self.read_timeout_s, cancel)
        try:
            return next(requests)
        except StopIteration:  # no message: a client that half-closed, or a call just cancelled
            if timed_out or not context.is_active():
                return None
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "the call carried no request message")
        except grpc.RpcError:  # cancelled: by the client, or by the watchdog at the read deadline
            return None
        finally:
            _WATCHDOG.disarm(token)
            self._reading.give_back(slot)

    def _unary(self, inner, method: str, own: bool, rule: Rule | None):
        service, slots, limit = self.service, self._slots, self.max_inflight

        def wrapped(requests, context):
            start = time.perf_counter()
            timed_out: list[bool] = []
            request = self._read(requests, context, timed_out)
            if request is None:  # the client went away, or its message never came
                RPC_READ_TIMEOUTS.labels(service).inc(len(timed_out))
                if own:
                    RPC_REQUESTS.labels(service, method, "CANCELLED").inc()
                # ends the call (already cancelled: nothing is sent); returning None instead
                # made gRPC log a serialization traceback for every stalled call
                context.abort(grpc.StatusCode.CANCELLED, "the request message did not arrive in time")
            code = grpc.StatusCode.OK
            admitted = False
            try:
                if rule is not None and not _authorised(rule, request, context):
                    code = grpc.StatusCode.PERMISSION_DENIED
                    who = ", ".join(sorted(peer_names(context))) or "no certificate"
                    context.abort(code, f"{method}: {who} may not call it (auth.{rule.key})")
                admitted = not own or slots.acquire(blocking=False)
                if not admitted:
                    code = grpc.StatusCode.RESOURCE_EXHAUSTED
                    context.abort(code, f"busy: {limit} requests in flight")
                remaining = context.time_remaining()
                deadline = None if remaining is None or remaining > NO_DEADLINE_S else time.monotonic() + remaining
                served = _CALL_DEADLINE.set(deadline)
                try:
                    return inner(request, context)
                except DeadlinePassed as exc:
                    code = grpc.StatusCode.DEADLINE_EXCEEDED
                    context.abort(code, str(exc))
                finally:
                    _CALL_DEADLINE.reset(served)
            except Exception as exc:
                _scrub(context, exc, service, method)
                code = context.code() or grpc.StatusCode.UNKNOWN
                raise
            finally:
                if admitted and own:
                    slots.release()
                if code is grpc.StatusCode.OK and context.code() is not None:
                    code = context.code()
                if own:
                    RPC_SECONDS.labels(service, method).observe(time.perf_counter() - start)
                    RPC_REQUESTS.labels(service, method, code.name).inc()

        return wrapped

    def _streaming(self, handler):
        """Reflection and any other streaming RPC: each message read under the read deadline, and
        the whole call cancelled after stream_max_s (<service>.stream_max_s: reflection's today; a
        streaming RPC of htnlift's own added later would be cancelled after it too)."""
        read_timeout = self.read_timeout_s

        def messages(requests, context):
            while True:
                token = _WATCHDOG.arm(read_timeout, context.cancel)
                try:
                    yield next(requests)
                except (StopIteration, grpc.RpcError):
                    return
                finally:
                    _WATCHDOG.disarm(token)

        def run(behavior, request_streaming: bool, response_streaming: bool):
            def wrapped(requests, context):
                token = _WATCHDOG.arm(self.stream_max_s, context.cancel)
                try:
                    if request_streaming:
                        arg = messages(requests, context)
                    else:
                        arg = self._read(requests, context)
                        if arg is None:
                            return iter(()) if response_streaming else None
                    out = behavior(arg, context)
                    if response_streaming:
                        yield from out
                    else:
                        yield out
                finally:
                    _WATCHDOG.disarm(token)

            if response_streaming:
                return wrapped
            return lambda requests, context: next(wrapped(requests, context), None)

        kw = {"request_deserializer": handler.request_deserializer, "response_serializer": handler.response_serializer}
        if handler.stream_stream is not None:
            return grpc.stream_stream_rpc_method_handler(run(handler.stream_stream, True, True), **kw)
        if handler.stream_unary is not None:
            return grpc.stream_unary_rpc_method_handler(run(handler.stream_unary, True, False), **kw)
        return grpc.stream_stream_rpc_method_handler(run(handler.unary_stream, False, True), **kw)


def _refuse_watch(requests, context):
    context.abort(grpc.StatusCode.UNIMPLEMENTED, "Health.Watch is not served here; call Health.Check")


def _scrub(context, exc: Exception, service: str, method: str) -> None:
    """A refusal's details without server paths; an exception no handler meant, logged here and
    answered as an internal error by its type alone (its text may name paths or secrets)."""
    details = context.details()
    if context.code() is None and not details:
        log.error("request failed", exc_info=exc, extra={"service": service, "method": method})
        # an abort: gRPC answers it without logging the exception (and its text) a second time
        context.abort(
            grpc.StatusCode.UNKNOWN, f"internal error ({type(exc).__name__}); the {service} service's log has it"
        )
    if details:
        text = details.decode(errors="replace") if isinstance(details, bytes) else str(details)
        context.set_details(public_error(text))


class RpcServer:
    """A service's gRPC server, and beside it a health server of its own (health_port, with its
    own threads), so health answers however many calls the service's port holds. Every call on
    the service's port has a thread at once (a pool of max_streams; beyond it gRPC refuses the
    call before reading it), and its request is read under read_timeout_s; workers - 2 requests
    run at once."""

    def __init__(
        self,
        service: str,
        host: str,
        port: int,
        registrations: Iterable[Registration],
        workers: int = 8,
        *,
        health_host: str = "127.0.0.1",
        health_port: int = 0,
        read_timeout_s: float = 10.0,
        max_streams: int = 256,
        policy: dict[str, Rule] | None = None,
        max_request_bytes: int = GRPC_MAX_MESSAGE_BYTES,
        max_reading: int = 32,
        connection_idle_s: float = 120.0,
        stream_max_s: float = 60.0,
        health_read_timeout_s: float = 1.0,
    ):
        max_streams = max(max_streams, workers, 8)
        admission = AdmissionInterceptor(
            service,
            max(workers - RESERVED_WORKERS, 1),
            read_timeout_s,
            policy,
            max_reading=max_reading,
            stream_max_s=stream_max_s,
        )
        self.server = grpc.server(
            futures.ThreadPoolExecutor(max_workers=max_streams, thread_name_prefix=f"{service}-rpc"),
            interceptors=[admission],
            maximum_concurrent_rpcs=max_streams,  # refused beyond this before a thread is taken: a bound
            # grpc defaults to SO_REUSEPORT: a second server on a taken port would silently
            # share it. A taken port must fail the start instead.
            options=_server_options(MAX_STREAMS_PER_CONNECTION, max_request_bytes, connection_idle_s),
        )
        self.health = health.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        names = [HEALTH_SERVICE, reflection.SERVICE_NAME]
        self.service_names: list[str] = []
        for add, servicer, name in registrations:
            add(servicer, self.server)
            self.service_names.append(name)
        reflection.enable_server_reflection(names + self.service_names, self.server)
        self.port = self._bind(self.server, host, port, f"{service}'s gRPC port (grpc_port)")
        self.health_server = None
        self.health_port = 0
        if health_port:
            self.health_server = grpc.server(
                futures.ThreadPoolExecutor(max_workers=HEALTH_THREADS, thread_name_prefix=f"{service}-health"),
                interceptors=[
                    AdmissionInterceptor(
                        service, 1, health_read_timeout_s, health_only=True, max_reading=HEALTH_MAX_STREAMS
                    )
                ],
                maximum_concurrent_rpcs=HEALTH_MAX_STREAMS,
                options=_server_options(4, HEALTH_MAX_REQUEST_BYTES, connection_idle_s),
            )
            health_pb2_grpc.add_HealthServicer_to_server(self.health, self.health_server)
            self.health_port = self._bind(
                self.health_server, health_host, health_port, f"{service}'s health port (health_port)"
            )

    @staticmethod
    def _bind(server: grpc.Server, host: str, port: int, what: str = "gRPC") -> int:
        creds = _TLS.server if _TLS else None
        address = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
        bound = server.add_secure_port(address, creds) if creds else server.add_insecure_port(address)
        if bound == 0:
            raise OSError(f"cannot bind {what} to {address} (taken by another process, or not this host's address)")
        return bound

    def start(self) -> None:
        self.server.start()
        if self.health_server is not None:
            self.health_server.start()
        self.set_serving(True)

    def set_serving(self, serving: bool) -> None:
        status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
        for name in ["", *self.service_names]:
            self.health.set(name, status)

    def stop(self, grace_s: float) -> None:
        self.set_serving(False)
        self.server.stop(grace_s).wait(grace_s + 1)
        if self.health_server is not None:
            self.health_server.stop(0).wait(1)


CONNECTION_AGE_MS = 5 * 60_000  # an autoscaler's new replica gets its share within minutes
CONNECTION_AGE_GRACE_MS = 10 * 60_000  # longer than any call (an LLM call's 300 s)


def _server_options(streams_per_connection: int, max_request_bytes: int, idle_s: float) -> list[tuple[str, int]]:
    return [
        ("grpc.so_reuseport", 0),
        ("grpc.max_connection_idle_ms", max(int(idle_s * 1000), 1000)),  # no call this long: closed
        # a connection lives this long at most, its calls then given the grace to finish: a client
        # resolves its target again when it reconnects, and so reaches replicas added since
        ("grpc.max_connection_age_ms", CONNECTION_AGE_MS),
        ("grpc.max_connection_age_grace_ms", CONNECTION_AGE_GRACE_MS),
        ("grpc.max_concurrent_streams", streams_per_connection),
        ("grpc.max_send_message_length", GRPC_MAX_MESSAGE_BYTES),
        ("grpc.max_receive_message_length", max_request_bytes),
        *SERVER_KEEPALIVE,
        *SERVER_KEEPALIVE_PING,
    ]


def channel(target: str) -> grpc.Channel:
    """A client channel to one address or several ("ipv4:a:p,b:p", or a "dns:///" name with
    many records, such as a headless Service): requests go round-robin over the replicas that
    are up (gRPC's default, pick_first, pinned every client to the first it reached), and a
    call's retry on UNAVAILABLE or RESOURCE_EXHAUSTED goes to the next."""
    options = [
        ("grpc.lb_policy_name", "round_robin"),
        ("grpc.enable_retries", 1),
        *_keepalive_options(_call_keepalive_s),
        ("grpc.max_reconnect_backoff_ms", MAX_RECONNECT_BACKOFF_MS),
        *MESSAGE_OPTIONS,
    ]
    if _TLS:
        return grpc.secure_channel(target, _TLS.client, options=options)
    return grpc.insecure_channel(target, options=options)


@dataclass(frozen=True)
class _Credentials:
    server: grpc.ServerCredentials
    client: grpc.ChannelCredentials
    names: frozenset[str] = frozenset()  # the common names of this process's own certificate


def certificate_names(path: str) -> frozenset[str]:
    """The subject common names of a PEM certificate (empty when it cannot be read)."""
    import ssl

    try:
        decoded = ssl._ssl._test_decode_cert(str(Path(path).expanduser()))  # type: ignore[attr-defined]
    except Exception:
        return frozenset()
    return frozenset(v for rdn in decoded.get("subject", ()) for k, v in rdn if k == "commonName")


def own_names() -> frozenset[str]:
    """The common names of the certificate this process presents (with TLS): the stack's own
    identity, which the authorisation policy admits like fleet.hosts."""
    return _TLS.names if _TLS is not None else frozenset()


def _keepalive_options(call_keepalive_s: float) -> list[tuple[str, int]]:
    if not call_keepalive_s:
        return [("grpc.keepalive_time_ms", KEEPALIVE_MS)]
    return [
        ("grpc.keepalive_time_ms", int(call_keepalive_s * 1000)),
        ("grpc.keepalive_timeout_ms", int(call_keepalive_s * 1500)),
        ("grpc.http2.max_pings_without_data", 0),  # a long call sends no data: ping it all the same
    ]


def configure_channels(call_keepalive_s: float) -> None:
    """Every channel this process opens from now on pings its calls' connection every
    call_keepalive_s (0: gRPC's own keepalive). Called once, when a process has read its config."""
    global _call_keepalive_s
    _call_keepalive_s = call_keepalive_s


def dead_link_s(call_keepalive_s: float) -> float:
    """The longest a call waits on a connection that died, with this keepalive (0: none)."""
    return 2.5 * call_keepalive_s


_TLS: _Credentials | None = None


def configure_tls(tls: TlsConfig) -> None:
    """Every server and channel of this process uses mutual TLS from now on, with the PEM files
    the config names; off: plaintext. Called once, when a process has read its config. TLS is
    always mutual: a server that took clients without certificates would know none of them,
    and the authorisation policy (auth.*) reads the caller's certificate."""
    global _TLS
    if not tls.enabled:
        _TLS = None
        return
    if not tls.client_auth:
        raise ConfigError(
            "tls.client_auth cannot be false while tls.enabled: TLS without client certificates "
            "authenticates no one (make them with `htnlift certs`)"
        )

    def pem(path: str, what: str) -> bytes:
        if not path:
            raise ConfigError(f"tls.enabled needs tls.{what}")
        try:
            data = Path(path).expanduser().read_bytes()
        except OSError as exc:
            raise ConfigError(f"tls.{what} {path}: {exc.strerror}") from None
        if b"-----BEGIN" not in data:
            raise ConfigError(f"tls.{what} {path} is not a PEM file")
        return data

    ca = pem(tls.ca_file, "ca_file")
    cert, key = pem(tls.cert_file, "cert_file"), pem(tls.key_file, "key_file")
    server = grpc.ssl_server_credentials([(key, cert)], root_certificates=ca, require_client_auth=True)
    client = grpc.ssl_channel_credentials(root_certificates=ca, private_key=key, certificate_chain=cert)
    _TLS = _Credentials(server, client, certificate_names(tls.cert_file))


def health_status(target: str, timeout_s: float = 1.0, service: str = "") -> str:
    """SERVING, NOT_SERVING, ... or UNREACHABLE."""
    with channel(target) as ch:
        try:
            resp = health_pb2_grpc.HealthStub(ch).Check(
                health_pb2.HealthCheckRequest(service=service), timeout=timeout_s
            )
        except grpc.RpcError:
            return "UNREACHABLE"
        return health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status)


def _unimplemented_servicer(pb2, pb2_grpc, service: str) -> object:
    base = getattr(pb2_grpc, f"{service}Servicer")
    methods = pb2.DESCRIPTOR.services_by_name[service].methods_by_name

    def make(method: str):
        def handler(self, request, context):
            context.abort(grpc.StatusCode.UNIMPLEMENTED, f"{service}.{method} is not implemented in this build")

        return handler

    return type(f"Unimplemented{service}", (base,), {m: make(m) for m in methods})()


def registration(pb2, pb2_grpc, service: str, servicer: object | None = None) -> Registration:
    """The registration of `service` from its generated modules. Without a servicer, every
    RPC answers UNIMPLEMENTED (never a fake result)."""
    servicer = servicer if servicer is not None else _unimplemented_servicer(pb2, pb2_grpc, service)
    full_name = pb2.DESCRIPTOR.services_by_name[service].full_name
    return getattr(pb2_grpc, f"add_{service}Servicer_to_server"), servicer, full_name


RETRY_FIRST_S, RETRY_MAX_S = 0.1, 2.0  # backoff between tries: doubling, jittered, capped
# codes only a server that read the request sends: a link that carried them is up (DEADLINE_EXCEEDED,
# CANCELLED and UNKNOWN may be the client's own, on a link that carried nothing)
SERVER_CODES = frozenset(
    {"INVALID_ARGUMENT", "NOT_FOUND", "ALREADY_EXISTS", "PERMISSION_DENIED", "FAILED_PRECONDITION", "OUT_OF_RANGE"}
    | {"UNIMPLEMENTED", "UNAUTHENTICATED", "ABORTED", "DATA_LOSS", "RESOURCE_EXHAUSTED"}
)
MAX_LINKS = 64  # the hosts a process calls are its configuration's: a bound, not an expectation


class Link:
    """The outage clock of one host's link: started by the first call to it that found it
    UNAVAILABLE since its last answer, stopped by any answer. Every call to the host while the
    clock runs counts its retry budget from the clock's start, not from its own: on a cut link the
    free-map retries before an episode, its Begin and its reads had each waited out a budget of
    their own, and a cut episode reported 21 s after the cut with a 15 s budget. A clock older
    than a call's budget no longer binds it (a link back after a long cut gets a fresh budget for
    its reconnect), and it never lengthens one (another service answering on the host stops it)."""

    def __init__(self, host: str) -> None:
        self.host = host
        self._lock = threading.Lock()
        self._since: float | None = None  # monotonic: the failed call's start

    def answered(self) -> None:
        with self._lock:
            if self._since is not None:
                log.info(
                    "link answers again", extra={"host": self.host, "after_s": round(time.monotonic() - self._since, 1)}
                )
            self._since = None

    def answering(self) -> bool:
        """False while an outage clock runs: the host left a request unanswered since its last answer."""
        with self._lock:
            return self._since is None

    def failed(self, started: float, retry_s: float, error: ServiceError) -> float:
        """The deadline of a call started at `started` that just found the host UNAVAILABLE: its own
        budget, or what is left of the running outage's when that ends first."""
        with self._lock:
            fresh = self._since is None or (retry_s > 0 and self._since + retry_s <= started)
            if fresh:  # the first failure since an answer, or an outage older than this call's whole budget
                log.warning(
                    "link not answering",
                    # since when: the failed call's start (a call on a dead connection fails only
                    # once its keepalive gives the connection up); a budget counts from there
                    extra={
                        "host": self.host,
                        "asked": error.service,
                        "code": error.code,
                        "unanswered_s": round(time.monotonic() - started, 3),
                        "outage_s": round(time.monotonic() - (self._since or started), 1),
                    },
                )
                self._since = started
            since = self._since if self._since is not None else started
            return min(started, since) + retry_s


_LINKS: collections.OrderedDict[str, Link] = collections.OrderedDict()
_LINKS_LOCK = threading.Lock()


def link_host(target: str) -> str:
    """The host part of a gRPC target ("host:port", "ipv4:a:p,b:p", "dns:///name:port", "[v6]:port"):
    the calls to every service on one host share its link."""
    rest = target.split("///", 1)[-1] if "///" in target else target
    if rest.startswith(("ipv4:", "ipv6:")):
        rest = rest[5:]
    if rest.startswith("unix:"):
        return rest
    hosts = []
    for address in rest.split(","):
        host = address.rsplit(":", 1)[0] if address.count(":") == 1 or address.startswith("[") else address
        hosts.append(host.strip("[]"))
    return ",".join(hosts)


def link_of(target: str) -> Link:
    """The process's one Link for target's host (bounded: the least recently asked goes first)."""
    host = link_host(target)
    with _LINKS_LOCK:
        found = _LINKS.get(host)
        if found is None:
            found = _LINKS[host] = Link(host)
            while len(_LINKS) > MAX_LINKS:
                _LINKS.popitem(last=False)
        _LINKS.move_to_end(host)
        return found


def _given_up(error: ServiceError, timeout_s: float, retry_s: float) -> ServiceError:
    """The error an episode reports, saying how long it waited: gRPC's own words for a call
    that ran out its time ("Deadline Exceeded") name no time, and a cut link gives nothing else."""
    if error.code == "DEADLINE_EXCEEDED":
        return ServiceError(error.service, error.code, f"no answer within the call's {timeout_s:g} s")
    if error.transient and retry_s > 0:
        return ServiceError(
            error.service, error.code, f"{error.details} (still failing after {retry_s:g} s of retries)"
        )
    return error


def call(
    service: str,
    method: Callable,
    request,
    timeout_s: float,
    *,
    retry_s: float = 0.0,
    passthrough: Callable[[grpc.RpcError], Exception | None] | None = None,
    link: Link | None = None,
):
    """One unary RPC to `service`; every failure raised as a ServiceError naming it. A transient
    failure (UNAVAILABLE, RESOURCE_EXHAUSTED) is tried again with jittered, doubling backoff
    until retry_s has passed, so a service that restarts within it is not an episode's end; with
    the service host's link (link_of), counted from the start of the link's outage when one runs.
    passthrough maps a failure that is the caller's own (a bad argument) to its exception."""
    started = time.monotonic()
    give_up = started + max(retry_s, 0.0)
    pause = RETRY_FIRST_S
    while True:
        try:
            answer = method(request, timeout=timeout_s)
        except grpc.RpcError as exc:
            error = ServiceError(service, exc.code().name, exc.details() or "")
            if link is not None and error.code in SERVER_CODES:
                link.answered()  # the host answered, if not as asked
            mine = passthrough(exc) if passthrough else None
            if mine is not None:
                raise mine from None
            if link is not None and error.code == "UNAVAILABLE":  # RESOURCE_EXHAUSTED: busy, but answering
                give_up = min(give_up, link.failed(started, max(retry_s, 0.0), error))
            left = give_up - time.monotonic()
            if not error.transient or left <= 0:
                raise _given_up(error, timeout_s, retry_s) from None
            time.sleep(min(left, pause * random.uniform(0.5, 1.5)))
            pause = min(pause * 2, RETRY_MAX_S)
        else:
            if link is not None:
                link.answered()
            return answer
