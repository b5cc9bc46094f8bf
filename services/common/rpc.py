"""gRPC helpers: a server with health, reflection and metrics; channels and health probes."""

from __future__ import annotations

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
from .metrics import RPC_REQUESTS, RPC_SECONDS

HEALTH_SERVICE = health.SERVICE_NAME
MAX_MESSAGE_BYTES = 64 * 1024 * 1024  # a full semantic map (C+2 channels of 320 x 320) is about 12 MB
MESSAGE_OPTIONS = [
    ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
    ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
]
KEEPALIVE_MS = 30000  # channels ping an idle or long-waiting connection this often
# a channel whose server went away tries again at most this long apart: gRPC's default grows to
# 120 s, so a controller that kept calling a planner while it restarted (a minute on a loaded
# machine) waited out its next call's deadline for a reconnect the restarted planner was ready for
MAX_RECONNECT_BACKOFF_MS = 2000
# a server takes those pings: by default it allows one per 5 minutes without data and answers a
# third early one with GOAWAY ("too many pings"), which ends every call longer than a minute.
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


HEALTH_RESERVED_THREADS = 2  # worker threads no request but health and reflection may hold


class AdmissionInterceptor(grpc.ServerInterceptor):
    """Admits at most max_inflight unary requests at once (more get RESOURCE_EXHAUSTED at once,
    not a queue), so threads stay free for health checks however busy the service is; counts
    and times every request by method and status code."""

    def __init__(self, service: str, max_inflight: int) -> None:
        self.service = service
        self.max_inflight = max_inflight
        self._slots = threading.BoundedSemaphore(max_inflight)

    def intercept_service(self, continuation, handler_call_details):
        handler = continuation(handler_call_details)
        method = handler_call_details.method.rsplit("/", 1)[-1]
        if handler is None or handler.unary_unary is None or handler_call_details.method.startswith("/grpc."):
            return handler  # health and reflection: never refused, never counted
        inner = handler.unary_unary
        service, slots, limit = self.service, self._slots, self.max_inflight

        def wrapped(request, context):
            start = time.perf_counter()
            code = grpc.StatusCode.OK
            admitted = slots.acquire(blocking=False)
            try:
                if not admitted:
                    code = grpc.StatusCode.RESOURCE_EXHAUSTED
                    context.abort(code, f"busy: {limit} requests in flight")
                return inner(request, context)
            except Exception:
                code = context.code() or grpc.StatusCode.UNKNOWN
                raise
            finally:
                if admitted:
                    slots.release()
                if code is grpc.StatusCode.OK and context.code() is not None:
                    code = context.code()
                RPC_SECONDS.labels(service, method).observe(time.perf_counter() - start)
                RPC_REQUESTS.labels(service, method, code.name).inc()

        return grpc.unary_unary_rpc_method_handler(
            wrapped,
            request_deserializer=handler.request_deserializer,
            response_serializer=handler.response_serializer,
        )


class RpcServer:
    def __init__(self, service: str, host: str, port: int, registrations: Iterable[Registration], workers: int = 8):
        workers = max(workers, HEALTH_RESERVED_THREADS + 1)
        self.server = grpc.server(
            futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix=f"{service}-rpc"),
            interceptors=[AdmissionInterceptor(service, workers - HEALTH_RESERVED_THREADS)],
            maximum_concurrent_rpcs=workers * 8,  # beyond this even health is refused: a bound on the queue
            # grpc defaults to SO_REUSEPORT: a second server on a taken port would silently
            # share it. A taken port must fail the start instead.
            options=[("grpc.so_reuseport", 0), *MESSAGE_OPTIONS, *SERVER_KEEPALIVE],
        )
        self.health = health.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        names = [HEALTH_SERVICE, reflection.SERVICE_NAME]
        self.service_names: list[str] = []
        for add, servicer, name in registrations:
            add(servicer, self.server)
            self.service_names.append(name)
        reflection.enable_server_reflection(names + self.service_names, self.server)
        creds = _TLS.server if _TLS else None
        address = f"{host}:{port}"
        self.port = self.server.add_secure_port(address, creds) if creds else self.server.add_insecure_port(address)
        if self.port == 0:
            raise OSError(f"cannot bind gRPC to {host}:{port}")

    def start(self) -> None:
        self.server.start()
        self.set_serving(True)

    def set_serving(self, serving: bool) -> None:
        status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
        for name in ["", *self.service_names]:
            self.health.set(name, status)

    def stop(self, grace_s: float) -> None:
        self.set_serving(False)
        self.server.stop(grace_s).wait(grace_s + 1)


def channel(target: str) -> grpc.Channel:
    options = [
        ("grpc.enable_retries", 1),
        ("grpc.keepalive_time_ms", KEEPALIVE_MS),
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


_TLS: _Credentials | None = None


def configure_tls(tls: TlsConfig) -> None:
    """Every server and channel of this process uses TLS (mutual with client_auth) from now
    on, with the PEM files the config names; off: plaintext. Called once, when a process has
    read its config."""
    global _TLS
    if not tls.enabled:
        _TLS = None
        return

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
    server = grpc.ssl_server_credentials(
        [(key, cert)], root_certificates=ca if tls.client_auth else None, require_client_auth=tls.client_auth
    )
    mine = (key, cert) if tls.client_auth else (None, None)  # a client's own, for mutual TLS
    client = grpc.ssl_channel_credentials(root_certificates=ca, private_key=mine[0], certificate_chain=mine[1])
    _TLS = _Credentials(server, client)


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


def call(
    service: str,
    method: Callable,
    request,
    timeout_s: float,
    *,
    retry_s: float = 0.0,
    passthrough: Callable[[grpc.RpcError], Exception | None] | None = None,
):
    """One unary RPC to `service`; every failure raised as a ServiceError naming it. A transient
    failure (UNAVAILABLE, RESOURCE_EXHAUSTED) is tried again with jittered, doubling backoff
    until retry_s has passed, so a service that restarts within it is not an episode's end.
    passthrough maps a failure that is the caller's own (a bad argument) to its exception."""
    give_up = time.monotonic() + max(retry_s, 0.0)
    pause = RETRY_FIRST_S
    while True:
        try:
            return method(request, timeout=timeout_s)
        except grpc.RpcError as exc:
            mine = passthrough(exc) if passthrough else None
            if mine is not None:
                raise mine from None
            error = ServiceError(service, exc.code().name, exc.details() or "")
            left = give_up - time.monotonic()
            if not error.transient or left <= 0:
                raise error from None
            time.sleep(min(left, pause * random.uniform(0.5, 1.5)))
            pause = min(pause * 2, RETRY_MAX_S)
