"""`htnlift bench hddl`: the IPC 2020 total-order domains planned by every backend under one
timeout, every plan checked by PANDA's verifier, written to docs/hddl.md. Coverage counts only
verified plans; any unverifiable plan, crash or overrun is listed. PANDA runs in two engine
configurations, so its default is chosen by measurement."""

from __future__ import annotations

import platform
import statistics
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path

from tqdm import tqdm

from ..common.output import write_json
from ..planner import hddl
from ..planner.backends.aries import AriesBackend
from ..planner.backends.inprocess import InProcessBackend
from ..planner.backends.panda import ENGINE_ARGS, PandaBackend, find_panda
from ..planner.backends.portfolio import PortfolioBackend
from .reports import Headline, publish

COMMAND = "htnlift bench hddl"
OVERRUN_S = 0.5
# PANDA's engine in its defaults (no search options) beside the IPC 2023 agile configuration
PANDA_VARIANTS = {"panda": ENGINE_ARGS, "panda-defaults": ()}


def problems_of(folder: Path, per_domain: int) -> list[Path]:
    """An even sample of the folder's problems (every one when per_domain <= 0)."""
    found = sorted(p for p in folder.glob("*.hddl") if p.name != "domain.hddl")
    if per_domain <= 0 or len(found) <= per_domain:
        return found
    step = len(found) / per_domain
    return [found[int(i * step)] for i in range(per_domain)]


def ipc_jobs(ipc_dir: Path, per_domain: int) -> tuple[list[Path], list[tuple[Path, Path]]]:
    """The IPC domain folders under ipc_dir and (domain folder, problem) for an even sample of each."""
    domains = sorted(d for d in ipc_dir.iterdir() if (d / "domain.hddl").is_file())
    if not domains:
        raise FileNotFoundError(f"no IPC domains (folders with domain.hddl) under {ipc_dir}")
    return domains, [(d, p) for d in domains for p in problems_of(d, per_domain)]


def run_bench(ipc_dir: Path, per_domain: int = 5, timeout_s: float = 10.0, progress: bool = True) -> dict:
    panda = find_panda()
    if panda is None:
        raise FileNotFoundError("PANDA's binaries are missing (its verifier checks every plan): run `make panda`")
    backends = {"inprocess": InProcessBackend(), "aries": AriesBackend()}
    backends |= {name: PandaBackend(panda, args) for name, args in PANDA_VARIANTS.items()}
    # both at once, each on one of the two cores: the machine must be otherwise idle
    backends["portfolio"] = PortfolioBackend([backends["inprocess"], backends["panda"]], backends["panda"])
    domains, jobs = ipc_jobs(ipc_dir, per_domain)
    rows = []
    t0 = time.time()
    try:
        with tempfile.TemporaryDirectory(prefix="htnlift-bench-hddl-") as tmp:
            bar = tqdm(total=len(jobs) * len(backends), desc="bench hddl", unit="run", disable=not progress)
            for d, p in jobs:
                dtext, ptext = (d / "domain.hddl").read_text(), p.read_text()
                spell = hddl.original_case(dtext, ptext)
                for name, backend in backends.items():
                    start = time.perf_counter()
                    try:
                        res = hddl.solve(backend, dtext, ptext, timeout_s)
                        outcome, reason = res.outcome, res.reason
                    except Exception as exc:  # a crash is a finding, not the end of the bench
                        res, outcome, reason = None, "CRASH", f"{type(exc).__name__}: {exc}"
                    seconds = time.perf_counter() - start
                    verified, length = None, 0
                    if outcome == "PLAN" and res is not None:
                        length = len(res.actions)
                        plan = Path(tmp) / "plan.txt"
                        try:
                            plan.write_text(hddl.ipc_plan(res.actions, res.tree, spell))
                            verified, said = hddl.verify(panda["pandaPIparser"], d / "domain.hddl", p, plan)
                        except ValueError as exc:
                            verified, said = False, str(exc)
                        if not verified:
                            reason = said[-300:]
                    rows.append(
                        {
                            "domain": d.name,
                            "problem": p.name,
                            "backend": name,
                            "outcome": outcome,
                            "reason": reason[:300],
                            "seconds": round(seconds, 4),
                            "length": length,
                            "verified": verified,
                            "overrun": seconds > timeout_s + OVERRUN_S,
                        }
                    )
                    bar.update(1)
            bar.close()
    finally:
        for b in backends.values():
            b.close()
    return {
        "timeout_s": timeout_s,
        "per_domain": per_domain,
        "problems": len(jobs),
        "domains": [d.name for d in domains],
        "backends": list(backends),
        "seconds": round(time.time() - t0, 1),
        "runs": rows,
    }


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))] if xs else float("nan")


def _ms(x: float) -> str:
    return "-" if x != x else (f"{x * 1000:.0f} ms" if x < 10 else f"{x:.1f} s")


def write_report(report: dict, out: Path) -> None:
    runs, backends = report["runs"], report["backends"]
    by = defaultdict(list)
    for r in runs:
        by[(r["domain"], r["backend"])].append(r)
    lines = [
        "# Any HDDL problem: the IPC 2020 total-order domains, every backend, every plan verified",
        "",
        f"Regenerate with `{COMMAND}` (took {report['seconds']:.0f} s on this machine: {platform.machine()}, 2 cores). "
        f"{report['problems']} problems: an even sample of {report['per_domain']} per domain "
        f"(`--per-domain 0` runs all of them), each with every backend under the same hard timeout of "
        f"{report['timeout_s']:g} s, end to end (reading the files included). A plan counts only when PANDA's "
        "verifier (`pandaPIparser -v`) accepts it. `panda` is PANDA's IPC 2023 agile configuration "
        "(greedy best-first search, `rc2(add)`), `panda-defaults` its engine without search options.",
        "",
        "## Coverage (verified plans / problems)",
        "",
        "| domain | " + " | ".join(backends) + " |",
        "| --- | " + " | ".join("---:" for _ in backends) + " |",
    ]
    for dom in report["domains"]:
        cells = []
        for b in backends:
            rs = by[(dom, b)]
            cells.append(f"{sum(bool(r['verified']) for r in rs)}/{len(rs)}")
        lines.append(f"| {dom} | " + " | ".join(cells) + " |")
    totals = [
        f"**{sum(bool(r['verified']) for r in runs if r['backend'] == b)}/{report['problems']}**" for b in backends
    ]
    lines.append("| **all** | " + " | ".join(totals) + " |")
    lines += [
        "",
        "## Time and plan length (solved problems), outcomes",
        "",
        "| backend | time p50 | time p99 | max time | mean plan length | outcomes | unverifiable | overruns |",
        "| --- | ---: | ---: | ---: | ---: | --- | ---: | ---: |",
    ]
    for b in backends:
        rs = [r for r in runs if r["backend"] == b]
        solved = [r for r in rs if r["verified"]]
        times = [r["seconds"] for r in solved]
        outcomes = Counter(r["outcome"] for r in rs)
        bad = sum(r["verified"] is False for r in rs)
        over = sum(r["overrun"] for r in rs)
        mean_len = statistics.mean(r["length"] for r in solved) if solved else 0
        lines.append(
            f"| {b} | {_ms(_pct(times, 0.5))} | {_ms(_pct(times, 0.99))} | {_ms(max(r['seconds'] for r in rs))} | "
            f"{mean_len:.1f} | {', '.join(f'{k} {v}' for k, v in sorted(outcomes.items()))} | {bad} | {over} |"
        )
    odd = [r for r in runs if r["verified"] is False or r["overrun"] or r["outcome"] in ("ERROR", "CRASH")]
    lines += ["", "## Errors, unverifiable plans and overruns", ""]
    if not odd:
        lines.append("None.")
    else:
        lines += ["| domain | problem | backend | outcome | seconds | why |", "| --- | --- | --- | --- | ---: | --- |"]
        for r in odd:
            why = r["reason"].replace("|", "/").replace("\n", " ")[:160]
            lines.append(
                f"| {r['domain']} | {r['problem']} | {r['backend']} | {r['outcome']} | {r['seconds']:.2f} | {why} |"
            )
    unsupported = [r for r in runs if r["outcome"] == "UNSUPPORTED"]
    if unsupported:
        lines += ["", "## Unsupported", ""]
        for (dom, b), n in sorted(Counter((r["domain"], r["backend"]) for r in unsupported).items()):
            why = next(r["reason"] for r in unsupported if r["domain"] == dom and r["backend"] == b)
            lines.append(f"- {dom}, {b} ({n}): {why[:200]}")
    portfolio = _portfolio_check(report, by) if "portfolio" in backends else None
    if portfolio is not None:
        lines += portfolio.pop("lines")
    verified = {b: sum(bool(r["verified"]) for r in runs if r["backend"] == b) for b in backends}
    rejected = sum(r["verified"] is False for r in runs)
    headline = Headline(
        "planner: any HDDL problem",
        ", ".join(f"{b} {n}/{report['problems']}" for b, n in verified.items())
        + f" verified plans within {report['timeout_s']:g} s; {rejected} returned plans rejected by PANDA's verifier",
        f"IPC 2020 total-order domains ({len(report['domains'])} domains, {report['per_domain']} problems each)",
    )
    publish(
        out,
        lines,
        [headline],
        verified=verified,
        problems=report["problems"],
        timeout_s=report["timeout_s"],
        portfolio=portfolio,
    )


PORTFOLIO_MEMBERS = ("inprocess", "panda")
PORTFOLIO_SLACK = 1.10  # the portfolio may take the faster member's time plus 10%


def _portfolio_check(report: dict, by: dict) -> dict:
    """Issue 40's rule for PlanHDDL's default: the portfolio covers, on every domain, at least what
    each member covers alone, in at most the faster member's time plus 10% (a domain's time: the
    wall time of all its runs, a timeout counted at its length, as a user waits for it)."""
    lines = [
        "",
        "## The portfolio against its members",
        "",
        "`portfolio` runs `inprocess` and `panda` at once (one core each) under the one deadline and keeps "
        "the first plan PANDA's verifier accepts. It is PlanHDDL's default if, on every domain, it verifies at "
        f"least as many plans as each member alone in at most {PORTFOLIO_SLACK:.2f} times the faster member's "
        "time (a domain's time: the wall time of all its runs, timeouts included).",
        "",
        "| domain | inprocess | panda | portfolio | inprocess time | panda time | portfolio time | holds |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    failed = []
    for dom in report["domains"]:
        cov = {b: sum(bool(r["verified"]) for r in by[(dom, b)]) for b in (*PORTFOLIO_MEMBERS, "portfolio")}
        took = {b: sum(r["seconds"] for r in by[(dom, b)]) for b in (*PORTFOLIO_MEMBERS, "portfolio")}
        covers = all(cov["portfolio"] >= cov[b] for b in PORTFOLIO_MEMBERS)
        fast = took["portfolio"] <= PORTFOLIO_SLACK * min(took[b] for b in PORTFOLIO_MEMBERS)
        if not (covers and fast):
            failed.append(dom)
        verdict = "yes" if covers and fast else ("no: coverage" if not covers else "no: time")
        lines.append(
            f"| {dom} | {cov['inprocess']} | {cov['panda']} | {cov['portfolio']} | {took['inprocess']:.1f} s | "
            f"{took['panda']:.1f} s | {took['portfolio']:.1f} s | {verdict} |"
        )
    holds = not failed
    lines += [
        "",
        "The rule holds on every domain: the portfolio is PlanHDDL's default (`planner.hddl_backend`)."
        if holds
        else f"The rule fails on {', '.join(failed)}: the portfolio is not PlanHDDL's default.",
    ]
    return {"lines": lines, "holds": holds, "failed": failed}


def bench_hddl(ipc_dir: Path, out: Path, per_domain: int = 5, timeout_s: float = 10.0) -> dict:
    report = run_bench(ipc_dir, per_domain, timeout_s)
    write_report(report, out)
    write_json(out.with_suffix(".json"), report)
    return report
