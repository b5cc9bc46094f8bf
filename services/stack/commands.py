"""The stack's subcommands: up, down, status, router, supervise, health, config. Each is a
function (args, config) -> exit code that the CLI dispatches to; add_commands gives the CLI
their arguments."""

from __future__ import annotations

import json

from ..common.config import SERVICE_NAMES, to_dict


def add_commands(sub, names=None) -> None:
    """Adds the stack's subcommands to the CLI's subparsers `sub`: those named, in that order
    (all when None), each naming its handler "module:function" for the CLI to import."""
    for name in names or _PARSERS:
        _PARSERS[name](sub)


def _up_parser(sub) -> None:
    up = sub.add_parser("up", help="start the router and the five services under a supervisor, in the background")
    up.set_defaults(handler="stack.commands:up")


def _down_parser(sub) -> None:
    down = sub.add_parser("down", help="stop the running stack")
    down.set_defaults(handler="stack.commands:down")


def _status_parser(sub) -> None:
    st = sub.add_parser("status", help="health, pid, uptime and restarts of each service")
    st.add_argument("--json", action="store_true", help='print JSON: {"services": [...], ...}')
    st.set_defaults(handler="stack.commands:status")


def _router_parser(sub) -> None:
    rt = sub.add_parser("router", help="run the Zenoh router in the foreground")
    rt.set_defaults(handler="stack.commands:router")


def _supervise_parser(sub) -> None:
    sv = sub.add_parser("supervise", help="run the supervisor in the foreground (what `up` starts)")
    sv.add_argument("--log", default="", help="write its own output to this file, rotated by size (what `up` does)")
    sv.set_defaults(handler="stack.commands:supervise")


def _config_parser(sub) -> None:
    cf = sub.add_parser("config", help="print the effective configuration as JSON")
    cf.set_defaults(handler="stack.commands:show_config")


def _health_parser(sub) -> None:
    hp = sub.add_parser(
        "health", help="exit 0 when a service answers SERVING, or the router accepts (container health checks)"
    )
    hp.add_argument("service", choices=(*SERVICE_NAMES, "router"))
    hp.add_argument("--timeout", type=float, default=2.0)
    hp.set_defaults(handler="stack.commands:health")


def _certs_parser(sub) -> None:
    ce = sub.add_parser(
        "certs",
        help="make a CA and the certificates of a secured stack (hosts, robots, the operator) with openssl",
    )
    ce.add_argument("dir", help="where to write them (an existing CA there is reused)")
    ce.add_argument(
        "--hosts", nargs="*", default=[], metavar="NAME[=ADDR,...]", help="stack hosts and the names/IPs they serve at"
    )
    ce.add_argument("--robots", nargs="*", default=[], metavar="NAME", help="robots (fleet.robots)")
    ce.add_argument("--days", type=int, default=365)
    ce.add_argument("--force", action="store_true", help="make again the certificates that exist (new keys)")
    ce.set_defaults(handler="stack.commands:certs")


_PARSERS = {
    "up": _up_parser,
    "down": _down_parser,
    "status": _status_parser,
    "router": _router_parser,
    "supervise": _supervise_parser,
    "config": _config_parser,
    "health": _health_parser,
    "certs": _certs_parser,
}


def router(args, config) -> int:
    from .router import run_router

    return run_router(config)


def supervise(args, config) -> int:
    from .supervisor import run_supervisor

    return run_supervisor(config, args.config, args.log)


def show_config(args, config) -> int:
    print(json.dumps(to_dict(config), indent=2))
    return 0


def health(args, config) -> int:
    if args.service == "router":
        from .router import router_reachable

        ok = router_reachable(config, timeout_s=args.timeout)
        print(f"router: {'accepting' if ok else 'not accepting'} on {', '.join(config.router.listen)}")
        return 0 if ok else 1
    from ..common.rpc import health_status

    svc = config.service(args.service)
    # this host's process on its health port (answered however busy its gRPC port is); a
    # service whose address names another host there, on its gRPC port
    target = svc.check_target
    status = health_status(target, timeout_s=args.timeout)
    print(f"{args.service}: {status}")
    return 0 if status == "SERVING" else 1


def certs(args, config) -> int:
    from pathlib import Path

    from .certs import CertError, make_certificates

    try:
        made = make_certificates(Path(args.dir), args.hosts, args.robots, args.days, force=args.force)
    except CertError as exc:
        print(f"htnlift certs: {exc}")
        return 2
    for name, path in made.items():
        kept = " (kept: it exists; --force makes it again)" if name in made.kept else ""
        print(f"{name}: {path} (key {path.with_suffix('.key')}){kept}")
    return 0


def up(args, config) -> int:
    from . import control

    return control.up(config, args.config)


def down(args, config) -> int:
    from . import control

    return control.down(config)


def status(args, config) -> int:
    from . import control

    result = control.stack_status(config)
    print(json.dumps(result, indent=2) if args.json else control.format_status(result))
    return 0 if all(s["healthy"] for s in result["services"]) else 1
