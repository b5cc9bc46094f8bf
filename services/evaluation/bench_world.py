"""`htnlift bench world`: the simulator's measured results, written to docs/world.md."""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path

from .replay import replay
from .reports import Headline, publish

COMMAND = "htnlift bench world --out docs/world.md"


def _machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


def _table(report: dict) -> list[str]:
    rows = ["| task type | episodes | success |", "| --- | ---: | ---: |"]
    for t, v in report["by_task_type"].items():
        rows.append(f"| {t} | {v['episodes']} | {v['success_rate']:.1%} |")
    rows.append(f"| **all** | **{report['episodes']}** | **{report['success_rate']:.1%}** |")
    return rows


def _failures(report: dict) -> list[str]:
    if not report["failures"]:
        return ["No failures."]
    rows = ["| episode | step | action | cause |", "| --- | ---: | --- | --- |"]
    for f in report["failures"]:
        ep = Path(f["episode"]).parent
        rows.append(f"| `{ep.parent.name}/{ep.name}` | {f['step']} | {f['action']} | {f['reason']} |")
    return rows


def bench_world(
    alfred_root: Path, cache_dir: Path, out: Path, train_sample: int = 1000, render_episodes: int = 20
) -> dict:
    splits = alfred_root / "json_2.1.0"
    t0 = time.time()
    vs = replay(splits / "valid_seen", alfred_root, cache_dir)
    tr = replay(splits / "train", alfred_root, cache_dir, sample=train_sample, seed=0)
    rend = replay(splits / "valid_seen", alfred_root, cache_dir, limit=render_episodes, render=True)
    lines = [
        "# The world: expert replay and simulator speed",
        "",
        f"Regenerate with `{COMMAND}` (took {time.time() - t0:.0f} s). Machine: {_machine()}.",
        "",
        "Every trajectory's expert `low_actions` are replayed in the simulator (`services/sim/`)",
        "and scored with ALFRED's goal conditions. The simulator is this project's own, not AI2-THOR.",
        "",
        f"## valid_seen: all {vs['episodes']} trajectories",
        "",
        *_table(vs),
        "",
        f"Goal-condition success {vs['goal_condition_rate']:.1%}. Failures:",
        "",
        *_failures(vs),
        "",
        f"## train: a random sample of {tr['episodes']} trajectories (seed 0)",
        "",
        *_table(tr),
        "",
        f"Goal-condition success {tr['goal_condition_rate']:.1%}. Failures:",
        "",
        *_failures(tr),
        "",
        "## Where objects start",
        "",
        "The world infers each object's starting receptacle from geometry: class-level priors learned from",
        "the train split's expert plans, and receptacle boxes fitted to the objects the floor plan's",
        "trajectories place. Agreement with the receptacle the expert plan picks each object from (first",
        "pickups of whole objects):",
        "",
        "| data | pickups checked | agreement |",
        "| --- | ---: | ---: |",
        f"| valid_seen | {vs['receptacle_inference']['checked']} | {vs['receptacle_inference']['agreement']:.1%} |",
        f"| train sample | {tr['receptacle_inference']['checked']} | {tr['receptacle_inference']['agreement']:.1%} |",
        "",
        "The train figure is optimistic at the class level: the priors were learned on train.",
        "",
        "## Speed",
        "",
        "| mode | primitive steps per second |",
        "| --- | ---: |",
        f"| no rendering (valid_seen, {vs['primitive_steps']} steps) | {vs['steps_per_second']:,.0f} |",
        f"| no rendering (train sample, {tr['primitive_steps']} steps) | {tr['steps_per_second']:,.0f} |",
        f"| rendering 300x300 depth + segmentation every step ({rend['primitive_steps']} steps) | {rend['steps_per_second']:,.1f} |",
        "",
        "Targets: 2,000 steps/s without rendering, 50 frames/s with it.",
        "",
    ]
    headlines = [
        Headline(
            "world: expert demonstrations replayed",
            f"{vs['success_rate']:.1%} reach their goal (train sample {tr['success_rate']:.1%}); "
            f"{tr['steps_per_second']:,.0f} steps/s, {rend['steps_per_second']:,.0f} rendered frames/s",
            f"valid_seen (all {vs['episodes']}), train (a sample of {tr['episodes']})",
        )
    ]
    publish(
        out,
        lines,
        headlines,
        valid_seen_success=vs["success_rate"],
        train_success=tr["success_rate"],
        steps_per_second=tr["steps_per_second"],
        frames_per_second=rend["steps_per_second"],
    )
    return {"valid_seen": vs, "train_sample": tr, "render": rend}
