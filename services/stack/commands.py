"""The stack's subcommands: up, down, status, router, supervise, health, config. Each is a
function (args, config) -> exit code that the CLI dispatches to."""

from __future__ import annotations

import json

from ..common.config import to_dict


def router(args, config) -> int:
    from .router import run_router

    return run_router(config)


def supervise(args, config) -> int:
    from .supervisor import run_supervisor

    return run_supervisor(config, args.config)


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

    status = health_status(config.service(args.service).target, timeout_s=args.timeout)
    print(f"{args.service}: {status}")
    return 0 if status == "SERVING" else 1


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
