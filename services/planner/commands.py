"""The planner's subcommands: plan (any HDDL problem, in-process or through PlanHDDL), verify
(PANDA's verifier) and domains (the version in force); add_commands gives the CLI their arguments."""

from __future__ import annotations

import sys
from pathlib import Path


def add_commands(sub, names=None) -> None:
    """Adds the planner's subcommands to the CLI's subparsers `sub`: those named, in that order
    (all when None), each naming its handler "module:function" for the CLI to import."""
    for name in names or _PARSERS:
        _PARSERS[name](sub)


def _plan_parser(sub) -> None:
    pl = sub.add_parser(
        "plan",
        help="plan any HDDL domain and problem (total order, IPC 2020 HDDL)",
        description="Plans a user's own HDDL domain and problem with one backend under a hard deadline and "
        "prints the plan in the IPC 2020 HTN plan format (primitive actions, root, and every decomposition). "
        "Outcomes: PLAN, UNSOLVABLE, TIMEOUT, ERROR, or UNSUPPORTED with the construct the backend lacks. "
        "Exit 0 on PLAN, 1 otherwise.",
    )
    pl.add_argument("domain", help="the domain file (.hddl)")
    pl.add_argument("problem", help="the problem file (.hddl)")
    pl.add_argument(
        "--backend",
        default="",
        help="inprocess, aries, panda, or portfolio (inprocess and panda at once, the plan checked by PANDA's "
        "verifier); default: planner.hddl_backend, else planner.backend",
    )
    pl.add_argument("--timeout", type=float, help="hard deadline, seconds (default: planner.timeout_s, 5)")
    pl.add_argument("--out", help="write the plan here instead of printing it")
    pl.add_argument("--through-stack", action="store_true", help="ask the running planner service (PlanHDDL)")
    pl.set_defaults(handler="planner.commands:plan")


def _verify_parser(sub) -> None:
    vf = sub.add_parser(
        "verify",
        help="check a plan with PANDA's verifier (pandaPIparser -v)",
        description="Runs PANDA's independent verifier on a plan in the IPC 2020 HTN format and says valid, or "
        "why not. Needs PANDA's binaries (`make panda`). Exit 0 when valid.",
    )
    vf.add_argument("domain", help="the domain file (.hddl)")
    vf.add_argument("problem", help="the problem file (.hddl)")
    vf.add_argument("plan", help="the plan file (IPC 2020 HTN plan format)")
    vf.set_defaults(handler="planner.commands:verify")


def _domains_parser(sub) -> None:
    dm = sub.add_parser(
        "domains",
        help="the domain version in force and its domains (exit 1 when none is loaded)",
        description="In-process: the version the planner would load from planner.domains. With "
        "--through-stack: the version the running planner service has loaded.",
    )
    dm.add_argument("--through-stack", action="store_true", help="ask the running planner service")
    dm.set_defaults(handler="planner.commands:domains")


_PARSERS = {"plan": _plan_parser, "verify": _verify_parser, "domains": _domains_parser}


def _text(path: str, what: str) -> str:
    from .hddl import MAX_TEXT_BYTES

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"the {what} {path} is not a file")
    if p.stat().st_size > MAX_TEXT_BYTES:
        raise ValueError(f"the {what} {path} is larger than {MAX_TEXT_BYTES} bytes")
    return p.read_text()


def plan(args, config) -> int:
    domain, problem = _text(args.domain, "domain"), _text(args.problem, "problem")
    timeout = args.timeout or config.planner.timeout_s
    if args.through_stack:
        from .client import RemotePlanner

        remote = RemotePlanner(config.planner.target)
        try:
            out = remote.plan_hddl(domain, problem, args.backend, timeout)
        finally:
            remote.close()
    else:
        from .client import local_planner

        engine = local_planner(config)  # no learned domains needed for a user's own
        try:
            out = engine.plan_hddl(domain, problem, args.backend, timeout)
        finally:
            engine.close()
    print(
        f"{out.outcome} ({out.backend}, {out.search_seconds:.3f} s){': ' + out.reason if out.reason else ''}",
        file=sys.stderr,
    )
    if out.outcome == "PLAN":
        if args.out:
            Path(args.out).write_text(out.plan)
            print(f"wrote {args.out} ({len(out.actions)} actions)", file=sys.stderr)
        else:
            print(out.plan, end="")
    return 0 if out.outcome == "PLAN" else 1


def verify(args, config) -> int:
    from .backends.panda import find_panda
    from .hddl import verify as run_verifier

    panda = find_panda(config.planner.panda_bin_dir)
    if panda is None:
        print(
            "htnlift verify: PANDA's binaries are missing: run `make panda` (or set planner.panda_bin_dir)",
            file=sys.stderr,
        )
        return 2
    for what, path in (("domain", args.domain), ("problem", args.problem), ("plan", args.plan)):
        if not Path(path).is_file():
            raise FileNotFoundError(f"the {what} {path} is not a file")
    ok, said = run_verifier(panda["pandaPIparser"], Path(args.domain), Path(args.problem), Path(args.plan))
    if ok:
        print("valid: PANDA's verifier accepts the plan")
        return 0
    lines = [ln for ln in said.splitlines() if "false" in ln or "not" in ln.lower()]
    print("invalid: " + ("; ".join(lines[-6:]) or said[-500:]))
    return 1


def domains(args, config) -> int:
    """The domain version in force and its domains: the store's (in-process) or what the running
    planner has loaded (--through-stack)."""
    import json

    if args.through_stack:
        from .client import RemotePlanner

        planner = RemotePlanner(config.planner.target)
    else:
        from .client import local_planner

        planner = local_planner(config)
    try:
        version = planner.registry.version
        names = planner.registry.names()
    finally:
        planner.close()
    print(json.dumps({"version": version.version if version else "", "domains": sorted(names)}, indent=2))
    return 0 if version else 1
