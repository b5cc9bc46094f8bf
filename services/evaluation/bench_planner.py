"""`htnlift bench planner`: plan-eval on valid_seen with the learned domains for each backend,
and how search time grows with the number of methods and of objects (docs/planner.md)."""

from __future__ import annotations

import re
import statistics
import time
from pathlib import Path

import numpy as np

from ..common.alfred import TASK_TYPES, Trajectory, load_ontology
from ..common.contracts import Scene
from ..common.domain_store import resolve
from ..common.goal import FormalGoal
from ..planner.backends.aries import AriesBackend
from ..planner.backends.inprocess import InProcessBackend
from ..planner.backends.panda import find_panda
from ..planner.domains import parse_domain
from ..planner.engine import make_engine
from ..planner.problem import build_problem
from ..sim.knowledge import load_split
from ..sim.oracle import Oracle
from ..sim.world import World
from .plans import plan_eval
from .reports import Headline, publish

COMMAND = "htnlift bench planner --domains DIR --out docs/planner.md"
_RECIPE = re.compile(r"  \(:method (recipe\d+)\n(?:    .*\n)*?    :ordered-subtasks \(and .*\)\)\n")


def with_distractors(text: str, factor: int) -> str:
    """The domain with factor-1 plausible wrong copies of each recipe, tried first: the same
    steps, but the last put goes to ?loc1 (or the copy is dropped when there is none)."""
    if factor <= 1:
        return text
    recipes = [m.group(0) for m in _RECIPE.finditer(text)]
    extra = []
    for k in range(1, factor):
        for r in recipes:
            name = re.search(r":method (recipe\d+)", r).group(1)
            wrong = r.replace(f":method {name}", f":method {name}-d{k}")
            body_at = wrong.index(":ordered-subtasks")
            body = wrong[body_at:]
            cut = body.rfind("?parent)")
            if cut < 0 or "?loc1" not in wrong:
                continue
            extra.append(wrong[:body_at] + body[:cut] + "?loc1)" + body[cut + len("?parent)") :])
    first = text.index("  (:method recipe0")
    return text[:first] + "".join(extra) + text[first:]


def _problems(alfred_root: Path, cache: Path, per_type: int = 2) -> list[tuple[Trajectory, Scene]]:
    """Two trajectories of each task type (none sliced) from valid_seen, with their true scene."""
    data = alfred_root / "json_2.1.0" / "valid_seen"
    trajs, kb = load_split(data, alfred_root, cache)
    out: list[tuple[Trajectory, Scene]] = []
    for t in TASK_TYPES:
        for traj in [x for x in trajs if x.task_type == t and not x.pddl_params.object_sliced][:per_type]:
            w = World(traj, kb)
            out.append((traj, Oracle(w, FormalGoal.from_trajectory(traj)).scene_description()))
    return out


def scaling(
    domains: Path,
    alfred_root: Path,
    cache: Path,
    tmp: Path,
    factors=(1, 5, 10, 50),
    extras=(0, 20, 40),
    *,
    timeout_s: float,
) -> list[dict]:
    ontology = load_ontology(alfred_root)
    version = resolve(domains)
    problems = _problems(alfred_root, cache)
    backends = {"inprocess": InProcessBackend(), "aries": AriesBackend()}
    rows = []
    try:
        for factor in factors:
            parsed = {}
            for t in TASK_TYPES:
                src = version.domain_files(t)[0]
                path = tmp / f"x{factor}-{src.name}"
                path.write_text(with_distractors(src.read_text(), factor))
                parsed[t] = parse_domain(path, t, ontology)
            methods = sum(len(d.base.methods) for d in parsed.values()) / len(parsed)
            for extra in extras:
                for name, backend in backends.items():
                    if name == "aries" and (factor > 10 or extra > 0):
                        continue  # Aries is measured up to 10x without extra objects: beyond, searches run to the timeout
                    secs, outcomes = [], []
                    for traj, scene in problems:
                        dom = parsed[traj.task_type]
                        ir = build_problem(
                            FormalGoal.from_trajectory(traj),
                            scene,
                            dom.info,
                            ontology,
                            extra_objects=extra,
                            accepts=version.accepts,
                        )
                        res = backend.solve(dom, ir, timeout_s)
                        secs.append(res.seconds)
                        outcomes.append(res.outcome)
                    rows.append(
                        {
                            "backend": name,
                            "recipes_x": factor,
                            "methods": round(methods),
                            "extra_objects": extra,
                            "objects": len(ir.objects),
                            "p50": statistics.median(secs),
                            "p99": float(np.percentile(secs, 99)),
                            "max": max(secs),
                            "plans": outcomes.count("PLAN"),
                            "problems": len(outcomes),
                        }
                    )
    finally:
        for b in backends.values():
            b.close()
    return rows


def _plan_eval_all(config, domains: Path, backends) -> dict:
    """plan-eval of valid_seen with each backend on one domain store."""
    reports = {}
    for backend in backends:
        config.planner.domains = str(domains)
        engine = make_engine(config, strict=True)
        try:
            reports[backend] = plan_eval(
                engine,
                config.alfred_path / "json_2.1.0" / "valid_seen",
                config.alfred_path,
                config.cache_path,
                backend=backend,
                timeout_s=config.planner.timeout_s,
            )
        finally:
            engine.close()
    return reports


def _faithful(config, tmp: Path) -> tuple[Path, dict]:
    """The dissertation's unpruned domains (`htnlift learn --faithful`), learned from train."""
    from ..learner.pipeline import LearnOptions, learn

    store = tmp / "faithful"
    summary, _version = learn(
        config.alfred_path / "json_2.1.0" / "train",
        store,
        config.alfred_path,
        config.cache_path,
        LearnOptions(faithful=True, progress=False),
    )
    return store, summary


def _scaling_section(rows: list[dict]) -> list[str]:
    """The report's scaling table: search time as the domains and the problems grow."""
    lines = [
        "",
        "## Scaling",
        "",
        "Search time over 14 valid_seen problems (2 per task type) as the domains grow by plausible distractor "
        "recipes (copies whose last put goes to the wrong place, tried before the real ones) and the problems by "
        "unrelated scene objects. Timeout 5 s; Aries only up to 10x recipes and no extra objects (beyond that its "
        "searches run to the timeout).",
        "",
        "| backend | recipes | methods per domain | extra objects | objects | p50 | p99 | max | plans |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        lines.append(
            f"| {r['backend']} | {r['recipes_x']}x | {r['methods']} | {r['extra_objects']} | {r['objects']} | "
            f"{r['p50'] * 1000:.1f} ms | {r['p99'] * 1000:.1f} ms | {r['max'] * 1000:.0f} ms | {r['plans']}/{r['problems']} |"
        )
    return lines


def bench_planner(config, domains: Path, out: Path) -> None:
    t0 = time.time()
    backends = ("inprocess", "aries", "panda") if find_panda(config.planner.panda_bin_dir) else ("inprocess", "aries")
    reports = _plan_eval_all(config, domains, backends)
    tmp = config.run_path / "bench-planner"
    tmp.mkdir(parents=True, exist_ok=True)
    faithful_store, faithful_summary = _faithful(config, tmp)
    faithful = _plan_eval_all(config, faithful_store, backends)
    rows = scaling(domains, config.alfred_path, config.cache_path, tmp, timeout_s=config.planner.timeout_s)
    lines = [
        "# The planner: learned domains on valid_seen, and scaling",
        "",
        f"Regenerate with `{COMMAND}` (took {time.time() - t0:.0f} s on this machine: 2 cores).",
        "",
        f"Domains: version `{reports['inprocess']['domains_version']}` of `{domains}` (learned by `htnlift learn` on "
        "the train split). For each valid_seen trajectory the simulator's true scene and the ground-truth goal make "
        "the problem; the plan is executed in the simulator with navigation by teleport and scored.",
        "",
        "| backend | episodes | success | search p50 | p95 | p99 | max | timeouts | overruns |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for b, r in reports.items():
        s = r["search_seconds"]
        lines.append(
            f"| {b} | {r['episodes']} | {r['success_rate']:.1%} | {s['p50'] * 1000:.1f} ms | {s['p95'] * 1000:.1f} ms "
            f"| {s['p99'] * 1000:.1f} ms | {s['max'] * 1000:.0f} ms | {r['timeouts']} | {r['overruns']} |"
        )
    lines += [
        "",
        "Search time includes building the problem. Timeout 5 s; an overrun is a search that outlived its "
        "deadline by more than 1 s.",
        "",
        "| task type | " + " | ".join(reports) + " |",
        "| --- | " + " | ".join("---:" for _ in reports) + " |",
    ]
    for t in TASK_TYPES:
        lines.append(
            f"| {t} | "
            + " | ".join(
                f"{r['by_task_type'][t]['success_rate']:.1%} {r['by_task_type'][t]['outcomes']}"
                for r in reports.values()
            )
            + " |"
        )
    fails = [f for f in reports["inprocess"]["failures"]]
    lines += ["", f"Failures of the in-process backend ({len(fails)}):", ""]
    lines += [
        f"- `{Path(f['episode']).parent.parent.name}`: {f['outcome']} {f['reason'][:100]} {f['execution'] or ''}"
        for f in fails
    ]
    lines += [
        "",
        "## The dissertation's unpruned domains",
        "",
        f"`htnlift learn --faithful` keeps every recipe and common method the merge finds and names roles from NL2FL "
        f"of each annotation, as the dissertation did: {faithful_summary['recipes']} recipes and "
        f"{faithful_summary['common_methods']} common methods in 7 domains (the pruned ones above are counted in "
        "docs/learner.md). The same problems, the same timeout, every backend:",
        "",
        "| domains | backend | episodes | success | search p50 | p99 | max | timeouts | overruns |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for label, group in (("pruned", reports), ("faithful", faithful)):
        for b, r in group.items():
            s = r["search_seconds"]
            lines.append(
                f"| {label} | {b} | {r['episodes']} | {r['success_rate']:.1%} | {s['p50'] * 1000:.1f} ms "
                f"| {s['p99'] * 1000:.1f} ms | {s['max'] * 1000:.0f} ms | {r['timeouts']} | {r['overruns']} |"
            )
    lines += _scaling_section(rows)
    lines.append("")
    ip = reports["inprocess"]
    others = "; ".join(f"{b} {r['success_rate']:.1%}" for b, r in reports.items() if b != "inprocess")
    headline = Headline(
        "planner: learned domains from the true scene",
        f"{ip['success_rate']:.1%} of plans executed to success in-process, search p99 "
        f"{ip['search_seconds']['p99'] * 1000:.0f} ms; {others}",
        f"valid_seen ({ip['episodes']} trajectories)",
    )
    publish(
        out,
        lines,
        [headline],
        success_rate={b: r["success_rate"] for b, r in reports.items()},
        search_p99_s={b: r["search_seconds"]["p99"] for b, r in reports.items()},
        domains_version=ip["domains_version"],
    )
