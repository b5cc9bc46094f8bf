"""The Zenoh router process (eclipse-zenoh in router mode)."""

from __future__ import annotations

import signal
import socket
import threading

import zenoh

from ..common.bus import generated_acl, zenoh_config
from ..common.config import Config
from ..common.logs import setup_logging


def run_router(config: Config) -> int:
    log = setup_logging("router", config.log_level, config.log_format)
    stopping = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stopping.set())
    zenoh.init_log_from_env_or("error")
    acl = generated_acl(config)  # with mutual TLS and fleet.hosts: who may publish what
    plain = [e for e in config.router.listen if not e.startswith("tls/")]
    if acl and plain:  # a peer there has no certificate: the access control lets it publish nothing
        log.warning(
            "the router's access control is on, but these endpoints are not TLS: a service or robot "
            "connecting there has no certificate name and may publish nothing (listen on tls/ only)",
            extra={"endpoints": plain},
        )
    session = zenoh.open(zenoh_config(config.bus, mode="router", listen=config.router.listen, acl=acl))
    log.info(
        "routing",
        extra={"listen": config.router.listen, "zid": str(session.info.zid()), "access_control": bool(acl)},
    )
    stopping.wait()
    session.close()
    log.info("stopped")
    return 0


def router_reachable(config: Config, timeout_s: float = 0.5) -> bool:
    """True when the first TCP listen endpoint accepts connections."""
    for endpoint in config.router.listen:
        proto, _, addr = endpoint.partition("/")
        if proto not in ("tcp", "tls"):  # a TLS endpoint accepts TCP connections too
            continue
        host, _, port = addr.rpartition(":")
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
                return True
        except OSError:
            return False
    return False
