"""The base every service process runs on: config, logs, /metrics, bus, liveliness, gRPC,
health, and a graceful stop on SIGTERM or SIGINT."""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from .bus import Bus, BusUnavailable, instance_id
from .config import EXIT_CONFIG, Config, ConfigError
from .logs import setup_logging
from .metrics import DEPENDENCY_HEALTHY, SERVICE_INFO, start_metrics
from .rpc import Registration, RpcServer, Rule, health_status, own_names


@dataclass
class ServiceContext:
    """What a service's servicers are built from."""

    name: str
    config: Config
    bus: Bus
    log: logging.Logger
    stopping: threading.Event
    # called on shutdown, in reverse order of registration
    on_stop: list[Callable[[], None]] = field(default_factory=list)


@dataclass
class ServiceSpec:
    name: str
    build: Callable[[ServiceContext], list[Registration]]
    dependencies: tuple[str, ...] = ()  # services whose health this one watches


def _map_robot(request: Any) -> str:
    """The robot a map request names (a robot may begin and reset its own maps)."""
    return request.key.robot


def auth_policy(config: Config) -> dict[str, Rule]:
    """The mutating RPCs and who may call them (config auth.*), enforced on every call when TLS
    is on (rpc.AdmissionInterceptor): learning into a store, resetting a map (a robot may reset
    its own: the certificate named as the request's robot), running an episode. The stack itself
    may call each: fleet.hosts, and this process's own certificate (a host's services and tools
    share it), so `htnlift run`, `learn --through-stack` and the controller's map resets work on
    a stack host with TLS on and nothing else configured."""
    a = config.auth
    stack = [*config.fleet.hosts, *own_names()]
    return {
        "/htnlift.v1.Learner/Learn": Rule(frozenset([*a.learn, *stack]), key="learn"),
        "/htnlift.v1.Vision/Reset": Rule(frozenset([*a.reset, *stack]), owner=_map_robot, key="reset"),
        "/htnlift.v1.Vision/Begin": Rule(frozenset([*a.reset, *stack]), owner=_map_robot, key="reset"),
        "/htnlift.v1.Controller/RunEpisode": Rule(frozenset([*a.run_episode, *stack]), key="run_episode"),
    }


def _watch_dependencies(ctx: ServiceContext, deps: tuple[str, ...], period_s: float = 2.0) -> None:
    while not ctx.stopping.is_set():
        for dep in deps:
            ok = health_status(ctx.config.service(dep).target, timeout_s=1.0) == "SERVING"
            DEPENDENCY_HEALTHY.labels(ctx.name, dep).set(1 if ok else 0)
        ctx.stopping.wait(period_s)


# Every allocation of at least this many bytes is its own mapping, returned to the system when
# freed. glibc's default threshold rises after each large free (up to 32 MiB), after which a
# hostile 8 MiB bus payload's copies (Zenoh's reassembly, the payload's bytes) stayed in the heap:
# the planner grew 50 MB over a dozen of them, now a few. Frames (720 kB) are mapped per frame;
# measured, no slower
MMAP_THRESHOLD_BYTES = 1 << 20
_M_MMAP_THRESHOLD = -3  # mallopt's parameter number (malloc.h)


def _return_large_frees_to_the_system() -> None:
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)
    except (OSError, AttributeError):  # not glibc: its allocator, its own policy
        pass


def return_free_heap_to_the_system() -> None:
    """Give the pages of the heap's free chunks back (glibc's malloc_trim). Freed memory inside
    the heap otherwise stays with the process: the controller's RSS climbed 13 MB per 100
    episodes with its Python objects flat and the heap's free space growing (docs/soak.md)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc
        pass


def run_service(spec: ServiceSpec, config: Config) -> int:
    _return_large_frees_to_the_system()
    log = setup_logging(spec.name, config.log_level, config.log_format)
    svc_cfg = config.service(spec.name)
    stopping = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, _frame: stopping.set())

    _metrics_server, metrics_port = start_metrics(svc_cfg.host, svc_cfg.metrics_port, config.tls)
    try:
        bus = Bus(config.bus)
    except ConfigError as exc:  # exit with why; a configuration error is not restarted
        log.error("could not start: configuration error", extra={"error": str(exc)})
        return EXIT_CONFIG
    except BusUnavailable as exc:  # exit with why; the supervisor restarts us
        log.error("could not start", extra={"error": str(exc)})
        return 1
    ctx = ServiceContext(spec.name, config, bus, log, stopping)
    try:
        server = RpcServer(
            spec.name,
            svc_cfg.host,
            svc_cfg.grpc_port,
            spec.build(ctx),
            workers=svc_cfg.workers,
            health_host=svc_cfg.health_host,
            health_port=svc_cfg.health_port,
            read_timeout_s=svc_cfg.read_timeout_s,
            max_streams=svc_cfg.max_streams,
            max_request_bytes=svc_cfg.max_request_bytes,
            max_reading=svc_cfg.max_reading,
            connection_idle_s=svc_cfg.connection_idle_s,
            stream_max_s=svc_cfg.stream_max_s,
            health_read_timeout_s=svc_cfg.health_read_timeout_s,
            policy=auth_policy(config),
        )
        server.start()
    except Exception as exc:  # a taken port, unreadable models: exit with why, never linger half-started
        config_error = isinstance(exc, ConfigError)
        log.error(
            "could not start: configuration error" if config_error else "could not start",
            extra={"error": f"{type(exc).__name__}: {exc}"},
        )
        _run_stop_hooks(ctx, log)
        bus.close()
        return EXIT_CONFIG if config_error else 1
    instance = instance_id()
    bus.declare_alive(spec.name, instance)
    SERVICE_INFO.labels(spec.name, instance).set(1)
    if spec.dependencies:
        threading.Thread(target=_watch_dependencies, args=(ctx, spec.dependencies), daemon=True).start()
    log.info(
        "serving",
        extra={
            "grpc": f"{svc_cfg.host}:{server.port}",
            "health": f"{svc_cfg.health_host}:{server.health_port}" if server.health_port else "on the gRPC port",
            "metrics": f"{svc_cfg.host}:{metrics_port}",
            "bus_mode": config.bus.mode,
            "bus_connect": config.bus.connect,
            "zid": str(bus.session.info.zid()),  # the name Zenoh's router logs give this session
        },
    )
    stopping.wait()

    log.info("stopping")
    SERVICE_INFO.labels(spec.name, instance).set(0)
    server.stop(grace_s=config.supervisor.stop_grace_s / 2)
    _run_stop_hooks(ctx, log)
    bus.close()
    log.info("stopped")
    return 0


def _run_stop_hooks(ctx: ServiceContext, log) -> None:
    for hook in reversed(ctx.on_stop):
        try:
            hook()
        except Exception:
            log.exception("stop hook failed")
