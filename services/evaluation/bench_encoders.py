"""`htnlift bench encoders`: docs/encoders.md, what the method encoder the learned domains are
clustered by does end to end. For each encoder (TF-IDF, the contrastive one) the floor-plan holdout's
domains are learned with it (10 train floor plans held out, seed 0: the parser, the priors and the
domains all learned without them); then plan-eval plans every held-out trajectory from its true
scene, and eval runs the same evenly spread episodes under ground-truth and noisy perception.
The report also lists each domain's common methods (the merge's output) and which of them other
domains share: what the clustering unified."""

from __future__ import annotations

import copy
import time
from pathlib import Path

from tqdm import tqdm

from ..common.domain_store import resolve
from ..controller.episode import EpisodeLimits
from ..learner.sentences import as_words
from ..sim.knowledge import load_split
from .bench_world import _machine
from .episode_tools import prepare_holdout, run_in_workers
from .episodes import episodes_of, summarize
from .plans import plan_eval_holdout
from .reports import Headline, publish

COMMAND = "htnlift bench encoders"
HOLDOUT, SEED = 10, 0
ENCODERS = ("tfidf", "contrastive")
PERCEPTIONS = ("gt", "noisy")
EPISODES, WORKERS = 400, 2


def common_methods(version_dir: Path) -> dict[str, dict]:
    """Per task type its domain's cluster, recipes (with their total support) and common methods
    (name: body), read from the general methods a learned version holds."""
    import json

    version = resolve(version_dir)
    out: dict[str, dict] = {}
    for task_type in sorted(version.manifest.get("domains", {})):
        for hddl in version.domain_files(task_type):
            body = json.loads(hddl.with_suffix(".json").read_text())
            recipes = body.get("recipes", {})
            out[task_type] = {
                "cluster": body.get("cluster"),
                "recipes": len(recipes),
                "support": sum(int(r.get("support", 0)) for r in recipes.values()),
                "commons": {n: tuple(c.get("subtasks", [])) for n, c in body.get("common_methods", {}).items()},
            }
            commons = out[task_type]["commons"]
            out[task_type]["bodies"] = [tuple(r.get("subtasks", [])) for r in recipes.values()] + list(commons.values())
    return out


def _contains(seq: tuple, run: tuple) -> bool:
    n = len(run)
    return any(seq[i : i + n] == run for i in range(len(seq) - n + 1))


def shared_bodies(domains: dict[str, dict]) -> dict[tuple, list[str]]:
    """Each common-method body that another domain also carries out: as a contiguous run of one
    of its recipes or common methods (parameters are named by role and class, so equal text is the
    same sub-task). Each body with every domain it occurs in, its own first."""
    where: dict[tuple, list[str]] = {}
    for task_type, d in domains.items():
        for b in d["commons"].values():
            others = [t for t, o in domains.items() if t != task_type and any(_contains(x, b) for x in o["bodies"])]
            if others:
                where.setdefault(b, [task_type]).extend(t for t in others if t not in where.get(b, []))
    return where


def _episodes(cfg, eps: list, domains: Path, perception: str, workers: int) -> tuple:
    data = cfg.training_split.directory
    t0 = time.perf_counter()
    with tqdm(total=len(eps), desc=f"eval {cfg.learner.encoder} {perception}", unit="ep") as bar:
        rows = run_in_workers(eps, workers, cfg, domains, data, EpisodeLimits(), perception, lambda _r: bar.update(1))
    return rows, summarize(rows, time.perf_counter() - t0)


def measure_encoder(config, encoder: str, limit: int = EPISODES, workers: int = WORKERS) -> dict:
    """One encoder end to end on the floor-plan holdout: its domains, plan-eval and eval."""
    cfg = copy.deepcopy(config)
    cfg.learner.encoder = encoder
    t0 = time.time()
    holdout = prepare_holdout(cfg, HOLDOUT, SEED)  # learns the domains with this encoder (cached)
    domains, held = Path(holdout["domains"]).resolve(), frozenset(holdout["floor_plans"])
    version = resolve(domains)
    plans = plan_eval_holdout(cfg, holdout)
    result = {
        "floor_plans": holdout["floor_plans"],
        "clustering": version.manifest.get("metrics", {}).get("clustering", {}),
        "plan_eval": {k: plans[k] for k in ("episodes", "success_rate", "by_task_type", "search_seconds", "timeouts")},
        "hierarchy": common_methods(version.directory),
        "eval": {},
        "actions": {},
    }
    trajs, _kb = load_split(cfg.training_split.directory, cfg.alfred_path, cfg.cache_path, held_out=held)
    eps = episodes_of(trajs, limit)  # loaded once: the same episodes under every perception
    for perception in PERCEPTIONS:
        rows, summary = _episodes(cfg, eps, domains, perception, workers)
        result["eval"][perception] = summary
        result["actions"][perception] = [r.actions for r in rows]
    result["seconds"] = round(time.time() - t0, 1)
    return result


def verdict(results: dict[str, dict]) -> tuple[str, str]:
    """(the encoder the figures favour, why): the contrastive one only if it is at least as good
    as TF-IDF on plan-eval and on task success under every perception."""
    base, new = results["tfidf"], results["contrastive"]
    worse = [
        f"{p} task success {new['eval'][p]['success_rate']:.1%} < {base['eval'][p]['success_rate']:.1%}"
        for p in PERCEPTIONS
        if new["eval"][p]["success_rate"] < base["eval"][p]["success_rate"]
    ]
    if new["plan_eval"]["success_rate"] < base["plan_eval"]["success_rate"]:
        worse.append(f"plan-eval {new['plan_eval']['success_rate']:.1%} < {base['plan_eval']['success_rate']:.1%}")
    if worse:
        return "tfidf", "the contrastive encoder's domains are worse: " + "; ".join(worse)
    return "contrastive", "the contrastive encoder's domains are at least as good on plan-eval and every perception"


def _hierarchy_lines(name: str, domains: dict[str, dict]) -> list[str]:
    shared = shared_bodies(domains)
    lines = [
        f"### {name}",
        "",
        f"{sum(len(d['commons']) for d in domains.values())} common methods in {len(domains)} domains; "
        f"{len(shared)} common-method bodies are carried out by more than one domain (as a run of another domain's recipe or "
        "common method; `also in`).",
        "",
        "| domain (task type) | cluster | recipes | support | common method: body | also in |",
        "| --- | ---: | ---: | ---: | --- | --- |",
    ]
    for task_type, d in domains.items():
        for k, (n, b) in enumerate(d["commons"].items()):
            also = [as_words(t) for t in shared.get(b, []) if t != task_type]
            head = [as_words(task_type), str(d["cluster"]), str(d["recipes"]), str(d["support"])]
            cells = head if k == 0 else ["", "", "", ""]
            lines.append(f"| {' | '.join(cells)} | `{n}`: {', '.join(b)} | {', '.join(also) or '-'} |")
        if not d["commons"]:
            lines.append(f"| {as_words(task_type)} | {d['cluster']} | {d['recipes']} | {d['support']} | - | - |")
    return [*lines, ""]


def _same_actions(results: dict[str, dict], perception: str) -> int:
    a, b = (results[e]["actions"][perception] for e in ENCODERS)
    return sum(x == y for x, y in zip(a, b))


def bench_encoders(config, out: Path, limit: int = EPISODES, workers: int = WORKERS) -> dict:
    t0 = time.time()
    results = {e: measure_encoder(config, e, limit, workers) for e in ENCODERS}
    choice, why = verdict(results)
    first = results[ENCODERS[0]]
    command = COMMAND if limit == EPISODES else f"{COMMAND} --episodes {limit}"
    lines = [
        "# The method encoder end to end: TF-IDF against the contrastive encoder",
        "",
        f"Regenerate with `{command}` (took {time.time() - t0:.0f} s). Machine: {_machine()}, {workers} worker "
        "processes.",
        "",
        f"The floor-plan holdout: {HOLDOUT} train floor plans held out with seed {SEED} "
        f"({', '.join(first['floor_plans'])}), left out of the parser, the priors and the domains. For each "
        "encoder the domains are learned with `learner.encoder` set to it (everything else the same); plan-eval "
        "plans every held-out trajectory from its true scene for its ground-truth goal and executes the plan by "
        f"teleport; eval runs the same {first['eval']['gt']['episodes']} evenly spread episodes (parse, explore, map, "
        "plan, act) under each perception.",
        "",
        "| encoder | clustering ARI | purity | plan-eval | SR gt | GC gt | PLW SR gt | SR noisy | GC noisy | "
        "PLW SR noisy | mean steps gt |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for e in ENCODERS:
        r, c = results[e], results[e]["clustering"]
        g, n = r["eval"]["gt"], r["eval"]["noisy"]
        lines.append(
            f"| {e} | {c.get('ari', 0):.3f} | {c.get('purity', 0):.3f} | {r['plan_eval']['success_rate']:.1%} "
            f"({r['plan_eval']['episodes']}) | {g['success_rate']:.1%} | {g['goal_condition_rate']:.1%} | "
            f"{g['plw_success_rate']:.1%} | {n['success_rate']:.1%} | {n['goal_condition_rate']:.1%} | "
            f"{n['plw_success_rate']:.1%} | {g['mean_steps']:.1f} |"
        )
    same = {p: _same_actions(results, p) for p in PERCEPTIONS}
    lines += [
        "",
        "Clustering is scored on the methods the holdout's domains were learned from (against their true task "
        "types, which the learner never sees). Episodes whose actions are identical under both encoders: "
        + ", ".join(f"{same[p]} of {first['eval'][p]['episodes']} ({p})" for p in PERCEPTIONS)
        + ".",
        "",
        f"**Verdict: {choice}**: {why}.",
        "",
        "## By task type (task success)",
        "",
        "| task type | plan-eval tfidf | plan-eval contrastive | SR gt tfidf | SR gt contrastive | SR noisy tfidf | "
        "SR noisy contrastive |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for t in sorted(first["eval"]["gt"]["by_task_type"]):
        cells = [
            f"{results[e]['plan_eval']['by_task_type'].get(t, {}).get('success_rate', 0):.1%}" for e in ENCODERS
        ] + [f"{results[e]['eval'][p]['by_task_type'][t]['success_rate']:.1%}" for p in PERCEPTIONS for e in ENCODERS]
        lines.append(f"| {as_words(t)} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## The unified hierarchy: each domain's common methods",
        "",
        "A domain is one cluster's general method: its recipes (the ways the demonstrations did the task, each with "
        "its preconditions and how many demonstrations it covers) call the common methods, the sub-sequences the "
        "longest-common-subsequence merge found in them. A body in more than one domain is a sub-task the "
        "hierarchies share.",
        "",
    ]
    for e in ENCODERS:
        lines += _hierarchy_lines(e, results[e]["hierarchy"])
    figures = {
        e: {k: v for k, v in r.items() if k not in ("actions", "hierarchy")}
        | {
            "eval": {
                p: {k: s[k] for k in ("success_rate", "goal_condition_rate", "plw_success_rate", "episodes")}
                for p, s in r["eval"].items()
            }
        }
        for e, r in results.items()
    }
    best = results[choice]
    headline = Headline(
        "learner: method encoder end to end",
        f"{choice}'s domains: task success {best['eval']['gt']['success_rate']:.1%} gt, "
        f"{best['eval']['noisy']['success_rate']:.1%} noisy; plan-eval {best['plan_eval']['success_rate']:.1%}",
        f"train, {HOLDOUT} floor plans held out ({first['eval']['gt']['episodes']} episodes)",
    )
    publish(out, lines, [headline], encoders=figures, verdict={"encoder": choice, "why": why}, same_actions=same)
    return results
