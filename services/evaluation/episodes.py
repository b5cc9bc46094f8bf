"""`htnlift eval`: every annotation of every trajectory under a directory is one episode (ALFRED's
protocol): the simulator loads the trajectory's scene, the controller gets the annotation's
goal sentence and steps and acts through the agent interface, and the oracle scores the world
afterwards (controller/scoring.py: task success, goal-condition success, their
path-length-weighted versions, and the first stage that went wrong). Here: the episodes of a
split, the causes of their failures, the summary and report.md."""

from __future__ import annotations

import json
import re
from collections import Counter, defaultdict
from dataclasses import asdict
from pathlib import Path

from ..controller.scoring import EpisodeReport
from .reports import Headline, publish

STAGES = ("language", "vision", "planning", "control", "none")
CAUSES_SHOWN = 6  # per stage in report.md; summary.json has them all


def episodes_of(trajs, limit: int | None = None) -> list[tuple[object, int]]:
    eps = [(t, i) for t in trajs for i in range(len(t.annotations))]
    if limit is not None and limit < len(eps):
        stride = len(eps) / limit  # evenly spread over the split, so every task type is in
        eps = [eps[int(i * stride)] for i in range(limit)]
    return eps


_OBJECT_ID = re.compile(r"\b[A-Z][A-Za-z]*_\d+(?:\|[A-Za-z]+)?")
_NUMBER = re.compile(r"\d+(?:\.\d+)?")


def cause_of(r: EpisodeReport) -> str:
    """What went wrong in a failed episode, in words shared by like failures (object names and
    figures taken out): for language, which of the goal's fields were wrong."""
    if r.failure_stage == "language" and r.goal:
        wrong = [f for f in r.truth if r.goal.get(f) != r.truth.get(f)]
        return "wrong " + ", ".join(wrong) if wrong else "a goal of the wrong shape"
    if r.failure_stage == "vision" and r.reparsed_from:
        return "what the right parse needs was not mapped, so it was reparsed to what was"
    if r.failure_stage == "planning" and r.plan and r.reason == "plan executed":
        return "the plan ran and missed the goal"
    reason = r.reason if r.failure_stage != "language" else f"no goal: {r.reason}"
    return _NUMBER.sub("N", _OBJECT_ID.sub("<object>", reason))[:100]


def summarize(reports: list[EpisodeReport], seconds: float) -> dict:
    n = len(reports)
    by_type = _by(reports, lambda r: r.task_type)

    def mean(xs) -> float:
        xs = list(xs)
        return round(sum(xs) / len(xs), 4) if xs else 0.0

    stages = Counter(r.failure_stage for r in reports)
    return {
        "episodes": n,
        "success_rate": mean(r.success for r in reports),
        "goal_condition_rate": mean(r.goal_condition for r in reports),
        "plw_success_rate": mean(r.plw_success for r in reports),
        "plw_goal_condition_rate": mean(r.plw_goal_condition for r in reports),
        "by_task_type": {
            t: {
                "episodes": len(rs),
                "success_rate": mean(r.success for r in rs),
                "goal_condition_rate": mean(r.goal_condition for r in rs),
            }
            for t, rs in sorted(by_type.items())
        },
        "failure_stage": {s: stages.get(s, 0) for s in STAGES},
        "failure_causes": {
            s: dict(Counter(cause_of(r) for r in reports if r.failure_stage == s).most_common())
            for s in STAGES
            if s != "none" and stages.get(s)
        },
        "episodes_per_hour": round(n / seconds * 3600, 1) if seconds > 0 else None,
        "mean_steps": mean(r.steps for r in reports),
        # episodes that gave a failing target up for another instance of its class, and how
        # many of those succeeded
        "retargeted": {
            "episodes": sum(1 for r in reports if r.retargeted),
            "succeeded": sum(1 for r in reports if r.retargeted and r.success),
        },
        # how each goal was grounded in the map (EpisodeOutcome.grounding), and how those ended
        "grounding": {
            path: {"episodes": len(rs), "succeeded": sum(r.success for r in rs)}
            for path, rs in sorted(_by(reports, lambda r: r.grounding).items())
            if path
        },
        "seconds": round(seconds, 1),
    }


def _by(reports, key) -> dict[str, list[EpisodeReport]]:
    groups: dict[str, list[EpisodeReport]] = defaultdict(list)
    for r in reports:
        groups[key(r)].append(r)
    return groups


PUBLISHED = [  # the dissertation's table 5.10 and the systems it compares with, ALFRED test splits (AI2-THOR)
    ("Dissertation (HTN, unseen test)", 20.0, None),
    ("FILM (unseen test)", 27.8, 38.5),
    ("Prompter (unseen test)", 45.7, 58.8),
    ("EPO (unseen test)", 62.4, None),
]


GROUNDING_NOTE = (
    "*agreed*: the parse grounded in the mapped classes is the parse without them; *grounded*: it "
    "differs, and the parse without them was doubtful or had its classes mapped; *searched, found* "
    "and *searched, not found*: a confident parse without the map named what the map lacked, which "
    "was searched for before grounding again."
)


def _grounding_lines(rows: dict[str, dict], names: list[str]) -> list[str]:
    """The report's table of grounding paths, a column pair per perception (none without them)."""
    if not any(rows[p].get("grounding") for p in names):
        return []
    lines = ["", "## How goals were grounded in the map", "", GROUNDING_NOTE, ""]
    lines += ["| path | " + " | ".join(f"{p} episodes | {p} succeeded" for p in names) + " |"]
    lines += ["| --- |" + " ---: | ---: |" * len(names)]
    for path in sorted({k for p in names for k in rows[p].get("grounding", {})}):
        cells = []
        for p in names:
            g = rows[p].get("grounding", {}).get(path, {"episodes": 0, "succeeded": 0})
            cells.append(f"{g['episodes']} | {g['succeeded']}")
        lines.append(f"| {path} | " + " | ".join(cells) + " |")
    return lines


def write_report(report_dir: Path, summary: dict, reports: list[EpisodeReport], label: str, command: str = "") -> None:
    """report.md in the dissertation's table 5.10 shape: a row per perception the episodes ran
    under (ground truth and noisy, as FILM reports both), then by task type, by the stage that
    failed first and by cause."""
    report_dir.mkdir(parents=True, exist_ok=True)
    with (report_dir / "episodes.jsonl").open("w") as fh:
        for r in reports:
            fh.write(json.dumps(asdict(r)) + "\n")
    rows = summary.get("by_perception") or {summary.get("perception", "gt"): summary}
    names = list(rows)
    first = rows[names[0]]
    lines = [
        "# Episodes: instruction to scored outcome",
        "",
        (f"Regenerate with `{command}`. " if command else "")
        + f"{first['episodes']} episodes (annotations of trajectories) of `{label}`, under "
        + ", ".join(f"{p} perception ({rows[p]['episodes_per_hour']} episodes/hour)" for p in names)
        + " on this machine (2 cores"
        + (f", {summary['workers']} worker processes" if summary.get("workers", 1) > 1 else "")
        + "). Each episode: parse the goal sentence and steps (learned parser, grounded in the mapped receptacles), "
        "frontier exploration, the map's inventory, an HTN plan from the learned domains, execution by fast "
        "marching and pixel-targeted interaction; scored by the simulator's oracle afterwards. *gt* perception is "
        "the simulator's depth and segmentation; *noisy* is the model of a learned segmenter and depth estimator in "
        "docs/perception.md.",
        "",
        "| method | perception | SR | GC | PLW SR | PLW GC | mean steps |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for p in names:
        v = rows[p]
        lines.append(
            f"| htnlift, this simulator | {p} | {v['success_rate']:.1%} | {v['goal_condition_rate']:.1%} | "
            f"{v['plw_success_rate']:.1%} | {v['plw_goal_condition_rate']:.1%} | {v['mean_steps']:.1f} |"
        )
    for name, sr, gc in PUBLISHED:
        lines.append(
            f"| {name}, AI2-THOR (published) | learned | {sr:.1f}% | {f'{gc:.1f}%' if gc is not None else '-'} "
            "| - | - | - |"
        )
    head = " | ".join(f"SR {p} | GC {p}" for p in names)
    lines += [
        "",
        "Published figures are from AI2-THOR on ALFRED's test splits, not this simulator: a comparison of scale, "
        "not a like-for-like one.",
        "",
        "## By task type",
        "",
        f"| task type | episodes | {head} |",
        "| --- | ---: |" + " ---: | ---: |" * len(names),
    ]
    for t, v in first["by_task_type"].items():
        cells = " | ".join(
            f"{rows[p]['by_task_type'][t]['success_rate']:.1%} | {rows[p]['by_task_type'][t]['goal_condition_rate']:.1%}"
            for p in names
        )
        lines.append(f"| {t} | {v['episodes']} | {cells} |")
    lines += ["", "## Where failed episodes went wrong first", ""]
    lines += ["| stage | " + " | ".join(names) + " |", "| --- |" + " ---: |" * len(names)]
    lines += [f"| {st} | " + " | ".join(str(rows[p]["failure_stage"][st]) for p in names) + " |" for st in STAGES]
    if any("retargeted" in rows[p] for p in names):
        lines += [
            "",
            "Episodes that gave up a target nothing of its class was found at (or could not be reached) "
            "for another mapped instance of the class: "
            + "; ".join(
                f"{p} {rows[p]['retargeted']['episodes']} ({rows[p]['retargeted']['succeeded']} succeeded)"
                for p in names
                if "retargeted" in rows[p]
            )
            + ".",
        ]
    lines += _grounding_lines(rows, names)
    for p in names:
        causes = rows[p].get("failure_causes", {})
        if causes:
            lines += ["", f"## Causes, by stage ({p} perception; the most common of each)", ""]
            lines += ["| stage | cause | episodes |", "| --- | --- | ---: |"]
            for st, counted in causes.items():
                lines += [f"| {st} | {c.replace('|', '/')} | {n} |" for c, n in list(counted.items())[:CAUSES_SHOWN]]
    lines += [
        "",
        "![task success and goal conditions by task type, every perception](by_task_type.png)",
        "",
        "Per-episode logs: `episodes.jsonl`.",
        "",
    ]
    rates = " / ".join(f"{rows[p]['success_rate']:.1%} {p}" for p in names)
    plw = " / ".join(f"{rows[p]['plw_success_rate']:.1%}" for p in names)
    headline = Headline(
        "episodes: instruction to scored outcome",
        f"task success {rates} perception (path-length weighted {plw})",
        f"{label} ({first['episodes']} episodes)",
    )
    publish(report_dir / "report.md", lines, [headline], **summary)
    _bars(rows, report_dir / "by_task_type.png")


def _bars(rows: dict[str, dict], path: Path) -> None:
    """Task success (solid) and goal conditions (light) by task type, a bar of each per perception."""
    import matplotlib

    matplotlib.use("Agg")  # files only: no display
    import matplotlib.pyplot as plt
    import numpy as np

    names = list(rows)
    types = list(rows[names[0]]["by_task_type"])
    y = np.arange(len(types))
    height = 0.8 / len(names)
    fig, ax = plt.subplots(figsize=(8, 1.2 + 0.55 * len(types) * len(names)))
    for k, p in enumerate(names):
        by = rows[p]["by_task_type"]
        at = y + (k - (len(names) - 1) / 2) * height
        colour = plt.get_cmap("tab10")(k)
        gc = [by[t]["goal_condition_rate"] for t in types]
        sr = [by[t]["success_rate"] for t in types]
        ax.barh(at, gc, height * 0.9, color=colour, alpha=0.3)
        bars = ax.barh(at, sr, height * 0.9, color=colour, label=f"{p}: task success (light: goal conditions)")
        ax.bar_label(bars, labels=[f"{v:.0%}" for v in sr], padding=3, fontsize=8)
    ax.set_yticks(y, [t.replace("_", " ") for t in types], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(0, 1.08)
    ax.xaxis.set_major_formatter(matplotlib.ticker.PercentFormatter(1.0))
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title("Episodes by task type", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
