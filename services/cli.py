"""The `htnlift` command: the top-level arguments, the subcommands each package's commands.py
adds (with the handler of each, "module:function", imported only when it runs: the router and
the services start fast), and a dispatch to it. Every tool runs standalone (in-process) by
default; the stack commands start, stop and inspect the running services."""

from __future__ import annotations

import argparse
import importlib
import sys

from .common.config import SERVICE_NAMES, ConfigError, load_config
from .controller import commands as controller
from .evaluation import commands as evaluation
from .learner import commands as learner
from .llm import commands as llm
from .planner import commands as planner
from .stack import commands as stack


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
    p.add_argument("--alfred-root", help="the ALFRED data (default: $HTNLIFT_ALFRED_ROOT, else ../shared/alfred)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    # in the order `htnlift --help` lists them
    stack.add_commands(sub, ["up", "down", "status"])
    sv = sub.add_parser("serve", help="run one service in the foreground")
    sv.add_argument("service", choices=SERVICE_NAMES)
    stack.add_commands(sub, ["router", "supervise", "config"])
    evaluation.add_commands(sub, ["replay", "plan-eval"])
    learner.add_commands(sub, ["learn"])
    llm.add_commands(sub, ["parse"])
    evaluation.add_commands(sub, ["parse-eval"])
    llm.add_commands(sub, ["generate"])
    evaluation.add_commands(sub, ["map-eval"])
    controller.add_commands(sub, ["run"])
    evaluation.add_commands(sub, ["eval", "topdown", "bench"])
    planner.add_commands(sub, ["plan", "verify", "domains"])
    stack.add_commands(sub, ["health", "certs"])
    return p


NO_CHANNEL_COMMANDS = frozenset({"certs", "config"})


def serve(args, config) -> int:
    from .common.service import run_service

    spec = importlib.import_module(f"{__package__}.{args.service}.service").SPEC
    return run_service(spec, config)


def main(argv: list[str] | None = None) -> int:
    from .stack.parent import die_with_supervisor

    die_with_supervisor()  # a supervised child does not outlive its supervisor
    args = _parser().parse_args(argv)
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        print(f"htnlift: configuration error: {exc}", file=sys.stderr)
        return 2
    if args.alfred_root:
        config.alfred_root = args.alfred_root
    try:
        # commands that open no channel need no certificates: `certs` makes them, `config` shows them
        if args.command not in NO_CHANNEL_COMMANDS:
            from .common.rpc import configure_channels, configure_tls

            configure_channels(config.call_keepalive_s)
            if config.tls.enabled:
                configure_tls(config.tls)  # every server and channel of this process
    except ConfigError as exc:
        print(f"htnlift: configuration error: {exc}", file=sys.stderr)
        return 2
    try:
        if args.command == "serve":
            return serve(args, config)
        module, _, function = args.handler.partition(":")  # relative to this package
        return getattr(importlib.import_module(f"{__package__}.{module}"), function)(args, config)
    except Exception as exc:
        code = _exit_code(exc)
        if code is None:
            raise
        print(f"htnlift {args.command}: {exc}", file=sys.stderr)
        return code


def _exit_code(exc: Exception) -> int | None:
    """2 for bad input, 1 for a backend or service that failed; None: a bug, shown as is. (The
    error types are imported here, not at start: the router and services must start fast.)"""
    from .common.contracts import InstructionError, ServiceError
    from .llm.backends import BackendError

    if isinstance(exc, InstructionError):
        exc.args = (f"{exc.code}: {exc}",)
        return 2
    if isinstance(exc, (FileNotFoundError, ValueError)):  # bad input: a clear message, not a traceback
        return 2
    if isinstance(exc, (BackendError, ServiceError)):
        return 1
    return None


if __name__ == "__main__":
    sys.exit(main())
