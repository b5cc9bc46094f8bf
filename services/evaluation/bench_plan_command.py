"""`htnlift bench plan-command`: what `htnlift plan` costs a user beyond the search it reports.
The command runs as a user runs it (a fresh process each time, in-process planner engine) on
an even sample of the IPC 2020 total-order problems, and its wall time is set beside the search
time it prints, so that loading what the problem never uses shows as the difference."""

from __future__ import annotations

import platform
import re
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

from tqdm import tqdm

from .bench_hddl import ipc_jobs
from .reports import Headline, publish

COMMAND = "htnlift bench plan-command"
# what the command prints first on stderr: "PLAN (panda, 0.084 s)" or "TIMEOUT (panda, 10.012 s): ..."
OUTCOME_LINE = re.compile(r"^([A-Z_]+) \(([\w-]+), ([0-9.]+) s\)")
FAST_S = 0.1  # a search this short is "milliseconds": the command should then cost little more
QUICK_COMMAND_S = 1.5  # the wall time a command on such a problem should stay under


def run_once(domain: Path, problem: Path, backend: str, timeout_s: float) -> dict:
    """One `htnlift plan` in a process of its own: its wall time and what it printed of its search."""
    cmd = [sys.executable, "-m", "htnlift.cli", "plan", str(domain), str(problem), "--backend", backend]
    cmd += ["--timeout", f"{timeout_s:g}"]
    start = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s + 120)
    wall = time.perf_counter() - start
    found = next((m for m in map(OUTCOME_LINE.match, p.stderr.splitlines()) if m), None)
    if found is None:
        return {"outcome": "NO REPORT", "search_s": float("nan"), "wall_s": wall, "said": p.stderr[-300:]}
    return {"outcome": found.group(1), "search_s": float(found.group(3)), "wall_s": wall, "said": ""}


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(x for x in xs if x == x)
    return xs[min(len(xs) - 1, int(q * len(xs)))] if xs else float("nan")


def bench_plan_command(
    ipc_dir: Path, out: Path, per_domain: int = 4, timeout_s: float = 10.0, backend: str = "panda"
) -> dict:
    domains, jobs = ipc_jobs(ipc_dir, per_domain)
    runs = []
    t0 = time.time()
    for d, p in tqdm(jobs, desc="bench plan-command", unit="run"):
        runs.append({"domain": d.name, "problem": p.name, **run_once(d / "domain.hddl", p, backend, timeout_s)})
    seconds = time.time() - t0
    for r in runs:
        r["beyond_s"] = r["wall_s"] - r["search_s"]
    beyond = [r["beyond_s"] for r in runs]
    fast = [r for r in runs if r["search_s"] <= FAST_S]
    slow_fast = [r for r in fast if r["wall_s"] >= QUICK_COMMAND_S]
    late = [r for r in runs if r["wall_s"] > timeout_s + QUICK_COMMAND_S]
    lines = [
        "# `htnlift plan`: the command's wall time beside its search's",
        "",
        f"Regenerate with `{COMMAND}` (took {seconds:.0f} s on this machine: {platform.machine()}, 2 cores, alone). "
        f"{len(runs)} runs of `htnlift plan DOMAIN PROBLEM --backend {backend} --timeout {timeout_s:g}`, each a "
        f"fresh process as a user runs it, on an even sample of {per_domain} problems per IPC 2020 total-order "
        f"domain in `{ipc_dir}`. *Search* is the time the command prints (the backend's, reading and verifying "
        "included); *beyond* is the rest of its wall time: the interpreter, imports, the configuration, the "
        "engine. The learned ALFRED domains are parsed only for a task type's first plan, so a user's own HDDL "
        "never waits for them.",
        "",
        "| | runs | beyond p50 | beyond p90 | beyond max | wall max |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
        f"| all | {len(runs)} | {_pct(beyond, 0.5):.2f} s | {_pct(beyond, 0.9):.2f} s | {_pct(beyond, 1.0):.2f} s "
        f"| {max(r['wall_s'] for r in runs):.2f} s |",
        f"| search under {FAST_S * 1000:.0f} ms | {len(fast)} | {_pct([r['beyond_s'] for r in fast], 0.5):.2f} s "
        f"| {_pct([r['beyond_s'] for r in fast], 0.9):.2f} s | {_pct([r['beyond_s'] for r in fast], 1.0):.2f} s "
        f"| {max((r['wall_s'] for r in fast), default=float('nan')):.2f} s |",
        "",
        f"Runs whose search took under {FAST_S * 1000:.0f} ms and whose command took {QUICK_COMMAND_S:g} s or more: "
        f"{len(slow_fast)}. Runs that took longer than the deadline plus {QUICK_COMMAND_S:g} s: {len(late)}. "
        "Outcomes: " + ", ".join(f"{k} {v}" for k, v in sorted(Counter(r["outcome"] for r in runs).items())) + ".",
        "",
        "| domain | problem | outcome | search | wall | beyond |",
        "| --- | --- | --- | ---: | ---: | ---: |",
    ]
    for r in runs:
        lines.append(
            f"| {r['domain']} | {r['problem']} | {r['outcome']} | {r['search_s']:.3f} s | {r['wall_s']:.2f} s "
            f"| {r['beyond_s']:.2f} s |"
        )
    odd = [r for r in runs if r["said"]]
    if odd:
        lines += ["", "## Runs that printed no outcome", ""]
        lines += [f"- {r['domain']} {r['problem']}: {r['said'][-200:]!r}" for r in odd]
    headline = Headline(
        "planner: `htnlift plan` beyond its search",
        f"{_pct(beyond, 0.5):.2f} s median, {_pct(beyond, 1.0):.2f} s at most; {len(slow_fast)} of {len(fast)} "
        f"millisecond searches took {QUICK_COMMAND_S:g} s or more end to end",
        f"IPC 2020 total-order ({len(domains)} domains, {per_domain} problems each, {backend})",
    )
    publish(
        out,
        lines,
        [headline],
        runs=len(runs),
        beyond_p50_s=_pct(beyond, 0.5),
        beyond_max_s=_pct(beyond, 1.0),
        fast_runs=len(fast),
        fast_runs_over_s=len(slow_fast),
    )
    return {"runs": runs, "seconds": seconds}
