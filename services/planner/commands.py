"""The planner's subcommands: plan (any HDDL problem, in-process or through PlanHDDL) and verify
(PANDA's verifier)."""

from __future__ import annotations

import sys
from pathlib import Path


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
