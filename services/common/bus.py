"""A thin Zenoh layer: a session from config, typed publish/subscribe, liveliness.

Key expressions:
  htnlift/<robot>/camera/frame         CameraFrame, controller -> vision
  htnlift/<robot>/map/snapshot         MapSnapshot, vision -> anyone
  htnlift/<robot>/episode/event        EpisodeEvent, controller -> anyone
  htnlift/fleet/learner/domains        DomainVersionAnnounced, learner -> planners
  htnlift/svc/<service>/<instance>     liveliness token of each running service process
"fleet" and "svc" are reserved and cannot be robot names. A router whose bus is mutual TLS
enforces who may publish which keys (generated_acl): a robot only its own.
"""

from __future__ import annotations

import json
import logging
import math
import os
import socket
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import zenoh

from . import codec
from .config import RESERVED_ROBOT_NAMES, BusConfig, Config, ConfigError
from .logs import clip

log = logging.getLogger(__name__)
ROOT = "htnlift"
MAX_CONNECT_TIMEOUT_S = 3600.0
# Retry the connect endpoints soon and then every 2 s, until bus.connect_timeout_s is spent.
CONNECT_RETRY = {"period_init_ms": 250, "period_max_ms": 2000, "period_increase_factor": 2}
# Zenoh reassembles a fragmented message up to this size (its default: 1 GiB): the largest
# legitimate payload (a map snapshot or a camera frame, codec.MAX_PAYLOAD_BYTES) and room for
# the key expression and Zenoh's own headers. Larger is dropped by Zenoh before it is buffered.
ZENOH_MAX_MESSAGE_BYTES = codec.MAX_PAYLOAD_BYTES + 64 * 1024
T = TypeVar("T")


def robot_key(robot: str, *parts: str) -> str:
    if robot in RESERVED_ROBOT_NAMES or not robot or any(c in robot for c in "/*$?#"):
        raise ValueError(f"invalid robot name {robot!r}")
    return "/".join((ROOT, robot, *parts))


def camera_key(robot: str) -> str:
    return robot_key(robot, "camera", "frame")


def map_key(robot: str) -> str:
    return robot_key(robot, "map", "snapshot")


def episode_key(robot: str) -> str:
    return robot_key(robot, "episode", "event")


DOMAINS_KEY = f"{ROOT}/fleet/learner/domains"
MAX_PUBLISHERS = 256  # declared publishers a session keeps; the least recently used is undeclared
SERVICE_TOKEN_PREFIX = f"{ROOT}/svc"


def instance_id() -> str:
    return f"{socket.gethostname()}-{os.getpid()}"


def zenoh_config(
    cfg: BusConfig, mode: str | None = None, listen: list[str] | None = None, acl: dict | None = None
) -> zenoh.Config:
    """A session's config from the bus section; acl: an access_control section (the router's,
    generated_acl) used when bus.acl_file names none."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode or cfg.mode))
    conf.insert_json5("transport/link/rx/max_message_size", json.dumps(ZENOH_MAX_MESSAGE_BYTES))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    endpoints = listen if listen is not None else cfg.listen
    if endpoints:
        conf.insert_json5("listen/endpoints", json.dumps(endpoints))
    if cfg.connect and (mode or cfg.mode) != "router":
        conf.insert_json5("connect/endpoints", json.dumps(cfg.connect))
        if not (math.isfinite(cfg.connect_timeout_s) and 0 <= cfg.connect_timeout_s <= MAX_CONNECT_TIMEOUT_S):
            raise ConfigError(
                f"bus.connect_timeout_s must be between 0 and {MAX_CONNECT_TIMEOUT_S:g}, got {cfg.connect_timeout_s}"
            )
        conf.insert_json5("connect/timeout_ms", json.dumps(int(cfg.connect_timeout_s * 1000)))
        conf.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
    tls: dict[str, str | bool] = {}
    if cfg.tls_ca_file:
        tls["root_ca_certificate"] = _pem(cfg.tls_ca_file)
    if cfg.tls_cert_file or cfg.tls_key_file:
        cert, key = _pem(cfg.tls_cert_file), _pem(cfg.tls_key_file)
        tls.update(listen_certificate=cert, listen_private_key=key, connect_certificate=cert, connect_private_key=key)
    if cfg.tls_mutual:
        tls["enable_mtls"] = True
    if tls:
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    if cfg.acl_file:
        try:
            acl = json.loads(Path(cfg.acl_file).read_text())
        except (OSError, ValueError) as exc:
            raise ConfigError(f"bus.acl_file {cfg.acl_file}: {exc}") from None
    if acl:
        conf.insert_json5("access_control", json.dumps(acl))
    return conf


_READ = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query", "reply"]
_EVERY = [*_READ, "put", "delete", "declare_queryable", "liveliness_token"]


def generated_acl(config: Config) -> dict | None:
    """The router's access control, from the fleet and auth sections: with mutual TLS each peer
    is known by its certificate's common name, and may publish only what its role publishes.
    A robot: its camera frames and episode events under its own keys, and its controller's
    service token; the stack's hosts (fleet.hosts): every service's keys; domain announcements: only
    auth.announce (default fleet.hosts). Everyone may subscribe and ask who is alive. None (no
    access control) unless the bus is mutual TLS, fleet.hosts is set and bus.acl_file is not."""
    bus, fleet = config.bus, config.fleet
    if bus.acl_file or not bus.tls_mutual or not fleet.hosts:
        return None
    rules = [
        {"id": "read", "permission": "allow", "flows": ["ingress"], "messages": _READ, "key_exprs": [f"{ROOT}/**"]},
        {"id": "deliver", "permission": "allow", "flows": ["egress"], "messages": _EVERY, "key_exprs": [f"{ROOT}/**"]},
        {
            "id": "stack-put",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["put"],
            "key_exprs": [f"{ROOT}/*/camera/frame", f"{ROOT}/*/episode/event", f"{ROOT}/*/map/snapshot"],
        },
        {
            "id": "stack-alive",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["liveliness_token"],
            "key_exprs": [f"{SERVICE_TOKEN_PREFIX}/**"],
        },
        {
            "id": "announce",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["put"],
            "key_exprs": [DOMAINS_KEY],
        },
    ]
    subjects = [
        {"id": "anyone"},
        {"id": "hosts", "cert_common_names": sorted(set(fleet.hosts))},
        {"id": "announcers", "cert_common_names": sorted(set(config.auth.announce or fleet.hosts))},
    ]
    policies = [
        {"id": "everyone-reads", "rules": ["read", "deliver"], "subjects": ["anyone"]},
        {"id": "stack", "rules": ["stack-put", "stack-alive"], "subjects": ["hosts"]},
        {"id": "announcers", "rules": ["announce"], "subjects": ["announcers"]},
    ]
    for i, robot in enumerate(sorted(set(fleet.robots))):
        robot_key(robot)  # a ValueError for a name no key can carry
        rules += [
            {
                "id": f"robot{i}-put",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["put"],
                "key_exprs": [camera_key(robot), episode_key(robot)],
            },
            {
                "id": f"robot{i}-alive",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["liveliness_token"],
                "key_exprs": [f"{SERVICE_TOKEN_PREFIX}/controller/**"],
            },
        ]
        subjects.append({"id": f"robot{i}", "cert_common_names": [robot]})
        policies.append({"id": f"robot{i}", "rules": [f"robot{i}-put", f"robot{i}-alive"], "subjects": [f"robot{i}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def _pem(path: str) -> str:
    """A PEM file's path, checked now: Zenoh would only say the session could not open."""
    p = Path(path).expanduser().resolve()
    if not p.is_file():
        raise ConfigError(f"bus TLS file {path} does not exist")
    return str(p)


class BusUnavailable(RuntimeError):
    """The Zenoh session could not be opened: no router answered at the connect endpoints."""


@dataclass(frozen=True)
class AliveService:
    name: str
    instance: str


class Bus:
    """One Zenoh session. Callbacks run on Zenoh's threads: keep them short."""

    def __init__(self, cfg: BusConfig) -> None:
        zenoh.init_log_from_env_or("error")
        self.cfg = cfg
        conf = zenoh_config(cfg)
        try:
            self.session = zenoh.open(conf)
        except zenoh.ZError as exc:
            where = ", ".join(cfg.connect) if cfg.mode != "router" else "its listen endpoints"
            raise BusUnavailable(
                f"could not open the bus ({cfg.mode} mode, {where}) within {cfg.connect_timeout_s:g} s"
                f" (bus.connect_timeout_s): {str(exc).split(' at ')[0]}"
            ) from None
        self._publishers: OrderedDict[str, Any] = OrderedDict()  # least recently used first
        self._handles: list[Any] = []

    def _publisher(self, key: str, lossless: bool) -> Any:
        pub = self._publishers.get(key)
        if pub is None:
            congestion = zenoh.CongestionControl.BLOCK if lossless else zenoh.CongestionControl.DROP
            pub = self._publishers[key] = self.session.declare_publisher(key, congestion_control=congestion)
            while len(self._publishers) > MAX_PUBLISHERS:  # keys named by peers (robots): bounded
                _, old = self._publishers.popitem(last=False)
                old.undeclare()
        else:
            self._publishers.move_to_end(key)
        return pub

    def publish(self, key: str, msg: Any, lossless: bool = True) -> None:
        """Put msg on key. lossless (the default): when the link is congested, wait rather than
        drop (Zenoh's default is to drop): the controller counts on every camera frame reaching
        vision, and a dropped frame made episodes stall or differ. Map snapshots, superseded by
        the next one, pass lossless=False."""
        self._publisher(key, lossless).put(codec.encode(msg))

    def has_subscribers(self, key: str, lossless: bool = True) -> bool:
        """Whether this session knows a subscriber of key: what a put needs to go anywhere. A
        session reconnecting (a robot's link just back) learns the subscribers a moment after it
        can already answer liveliness queries, and a put before that is dropped on this side."""
        return bool(self._publisher(key, lossless).matching_status.matching)

    def subscribe(self, key: str, callback: Callable[[Any, str], None], expect: type | None = None) -> Any:
        def on_sample(sample: zenoh.Sample) -> None:
            key_expr = str(sample.key_expr)
            size = len(sample.payload)  # checked before the payload is copied out of Zenoh's buffer
            try:
                if size > codec.MAX_PAYLOAD_BYTES:
                    raise codec.CodecError(f"a payload of {size} bytes; at most {codec.MAX_PAYLOAD_BYTES}")
                msg: Any = codec.decode(sample.payload.to_bytes(), expect)
            except codec.CodecError as exc:
                log.warning("dropped undecodable message", extra={"key": clip(key_expr), "error": clip(exc)})
                return
            try:
                callback(msg, key_expr)
            except Exception:  # a subscriber's bug must not kill Zenoh's thread
                log.exception("subscriber callback failed", extra={"key": clip(key_expr)})

        sub = self.session.declare_subscriber(key, on_sample)
        self._handles.append(sub)
        return sub

    def declare_alive(self, service: str, instance: str | None = None) -> Any:
        token = self.session.liveliness().declare_token(f"{SERVICE_TOKEN_PREFIX}/{service}/{instance or instance_id()}")
        self._handles.append(token)
        return token

    def alive(self, timeout_s: float = 1.0) -> list[AliveService]:
        out = []
        for reply in self.session.liveliness().get(f"{SERVICE_TOKEN_PREFIX}/**", timeout=timeout_s):
            if reply.ok is None:
                continue
            parts = str(reply.ok.key_expr).split("/")
            if len(parts) >= 4:
                out.append(AliveService(parts[2], "/".join(parts[3:])))
        return sorted(set(out), key=lambda a: (a.name, a.instance))

    def close(self) -> None:
        for handle in reversed(self._handles):
            try:
                handle.undeclare()
            except Exception:  # already gone with a closing session
                pass
        self._handles.clear()
        self._publishers.clear()
        self.session.close()

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
