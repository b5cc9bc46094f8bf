"""The `htnlift` command: one subcommand per tool. Every tool runs standalone (in-process)
by default; the stack commands start, stop and inspect the running services."""
from __future__ import annotations

import argparse
import importlib
import json
import sys

from .common.config import SERVICE_NAMES, ConfigError, load_config, to_dict


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="htnlift",
        description="Learn generalized HTN methods from ALFRED demonstrations and language, plan with "
                    "them under hard timeouts, and act through a low-level controller; as services "
                    "over Zenoh and gRPC.",
        epilog="Configuration: --config FILE or HTNLIFT_CONFIG, overridden by HTNLIFT_* variables "
               "(see README). `htnlift COMMAND --help` explains each command.",
    )
    p.add_argument("--config", help="YAML configuration file (default: $HTNLIFT_CONFIG, else built-in defaults)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    sub.add_parser("up", help="start the router and the five services under a supervisor, in the background")
    sub.add_parser("down", help="stop the running stack")
    st = sub.add_parser("status", help="health, pid, uptime and restarts of each service")
    st.add_argument("--json", action="store_true", help="print JSON: {\"services\": [...], ...}")
    sv = sub.add_parser("serve", help="run one service in the foreground")
    sv.add_argument("service", choices=SERVICE_NAMES)
    sub.add_parser("router", help="run the Zenoh router in the foreground")
    sub.add_parser("supervise", help="run the supervisor in the foreground (what `up` starts)")
    sub.add_parser("config", help="print the effective configuration as JSON")
    hp = sub.add_parser("health", help="exit 0 when a service answers SERVING (for container health checks)")
    hp.add_argument("service", choices=SERVICE_NAMES)
    hp.add_argument("--timeout", type=float, default=2.0)
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        print(f"htnlift: configuration error: {exc}", file=sys.stderr)
        return 2
    if args.command == "serve":
        from .common.service import run_service
        spec = importlib.import_module(f"services.{args.service}.service").SPEC
        return run_service(spec, config)
    if args.command == "router":
        from .stack.router import run_router
        return run_router(config)
    if args.command == "supervise":
        from .stack.supervisor import run_supervisor
        return run_supervisor(config, args.config)
    if args.command == "config":
        print(json.dumps(to_dict(config), indent=2))
        return 0
    if args.command == "health":
        from .common.rpc import health_status
        status = health_status(config.service(args.service).target, timeout_s=args.timeout)
        print(f"{args.service}: {status}")
        return 0 if status == "SERVING" else 1
    from .stack import control
    if args.command == "up":
        return control.up(config, args.config)
    if args.command == "down":
        return control.down(config)
    if args.command == "status":
        status = control.stack_status(config)
        print(json.dumps(status, indent=2) if args.json else control.format_status(status))
        return 0 if all(s["healthy"] for s in status["services"]) else 1
    raise AssertionError(args.command)


if __name__ == "__main__":
    sys.exit(main())
