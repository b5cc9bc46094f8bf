"""Prometheus metrics shared by every service, and the /metrics endpoint."""

from __future__ import annotations

from prometheus_client import Counter, Gauge, Histogram, start_http_server

RPC_REQUESTS = Counter("htnlift_rpc_requests_total", "gRPC requests handled", ["service", "method", "code"])
RPC_SECONDS = Histogram(
    "htnlift_rpc_seconds",
    "gRPC handling time",
    ["service", "method"],
    buckets=(0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60),
)
RPC_READ_TIMEOUTS = Counter(
    "htnlift_rpc_read_timeouts_total",
    "calls cancelled because their request message did not arrive within read_timeout_s",
    ["service"],
)
RPC_READS_REFUSED = Counter(
    "htnlift_rpc_reads_refused_total",
    "calls refused RESOURCE_EXHAUSTED before their request was read: max_reading calls were being read",
    ["service"],
)
RPC_READS_EVICTED = Counter(
    "htnlift_rpc_reads_evicted_total",
    "calls cancelled while their request was being read, to give their read slot to a new call "
    "(every slot taken, this one the longest reading; a flood of stalled uploads)",
    ["service"],
)
SERVICE_INFO = Gauge("htnlift_service_up", "1 while the service is serving", ["service", "instance"])
DEPENDENCY_HEALTHY = Gauge(
    "htnlift_dependency_healthy",
    "1 when a service this one calls answers its health check",
    ["service", "dependency"],
)
BUS_MESSAGES = Counter(
    "htnlift_bus_messages_total", "bus messages by direction and key kind", ["service", "direction", "kind"]
)
BUS_DROPPED = Counter(
    "htnlift_bus_dropped_total", "bus messages refused after decoding, by reason", ["service", "kind", "reason"]
)


def start_metrics(host: str, port: int, tls=None) -> tuple[object, int]:
    """Serve /metrics on host:port (port 0 picks a free one); returns (server, port). With tls (a
    TlsConfig that is enabled) over HTTPS, and only to clients whose certificate the CA signed."""
    if tls is not None and tls.enabled:
        server, _thread = start_http_server(
            port,
            addr=host,
            certfile=tls.cert_file,
            keyfile=tls.key_file,
            client_cafile=tls.ca_file,
            client_auth_required=True,
        )
    else:
        server, _thread = start_http_server(port, addr=host)
    return server, server.server_port
