"""gRPC helpers: a server with health, reflection and metrics; channels and health probes."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from concurrent import futures

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from .metrics import RPC_REQUESTS, RPC_SECONDS

HEALTH_SERVICE = health.SERVICE_NAME
MAX_MESSAGE_BYTES = 64 * 1024 * 1024  # a full semantic map (C+2 channels of 240 x 240) is about 7 MB
MESSAGE_OPTIONS = [
    ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
    ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
]
# Servicer registrations: (add_XServicer_to_server, servicer, full service name)
Registration = tuple[Callable[[object, grpc.Server], None], object, str]


class MetricsInterceptor(grpc.ServerInterceptor):
    """Counts and times every unary RPC by method and status code."""

    def __init__(self, service: str) -> None:
        self.service = service

    def intercept_service(self, continuation, handler_call_details):
        handler = continuation(handler_call_details)
        method = handler_call_details.method.rsplit("/", 1)[-1]
        if handler is None or handler.unary_unary is None or handler_call_details.method.startswith("/grpc."):
            return handler
        inner = handler.unary_unary
        service = self.service

        def wrapped(request, context):
            start = time.perf_counter()
            code = grpc.StatusCode.OK
            try:
                return inner(request, context)
            except Exception:
                code = context.code() or grpc.StatusCode.UNKNOWN
                raise
            finally:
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
        self.server = grpc.server(
            futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix=f"{service}-rpc"),
            interceptors=[MetricsInterceptor(service)],
            # grpc defaults to SO_REUSEPORT: a second server on a taken port would silently
            # share it. A taken port must fail the start instead.
            options=[("grpc.so_reuseport", 0), *MESSAGE_OPTIONS],
        )
        self.health = health.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        names = [HEALTH_SERVICE, reflection.SERVICE_NAME]
        self.service_names: list[str] = []
        for add, servicer, name in registrations:
            add(servicer, self.server)
            self.service_names.append(name)
        reflection.enable_server_reflection(names + self.service_names, self.server)
        self.port = self.server.add_insecure_port(f"{host}:{port}")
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
    return grpc.insecure_channel(
        target, options=[("grpc.enable_retries", 1), ("grpc.keepalive_time_ms", 30000), *MESSAGE_OPTIONS]
    )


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
