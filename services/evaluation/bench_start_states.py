"""`htnlift bench start-states`: how much of what unseen scenes start from the learned domains
cover. On the floor-plan holdout (10 train floor plans, seed 0, domains learned without them),
every trajectory is planned from its recorded start and from each start state of
`start_states.START_STATES` its scene can have, executed by teleport and scored; written to
docs/start-states.md."""

from __future__ import annotations

import time
from pathlib import Path

from .bench_world import _machine
from .episode_tools import prepare_holdout
from .plans import plan_eval_holdout
from .reports import Headline, publish
from .start_states import RECORDED, START_STATES

COMMAND = "htnlift bench start-states"
HOLDOUT, SEED = 10, 0


def bench_start_states(config, out: Path, timeout_s: float | None = None) -> dict:
    t0 = time.time()
    holdout = prepare_holdout(config, HOLDOUT, SEED, episodes=False)
    report = plan_eval_holdout(config, holdout, timeout_s, start_states=True)
    states = report["start_states"]
    types = sorted({t for s in states.values() for t in s["by_task_type"]})
    lines = [
        "# Plans for every start state: the learned domains' coverage",
        "",
        f"Regenerate with `{COMMAND}` (took {time.time() - t0:.0f} s). Machine: {_machine()}.",
        "",
        f"The floor-plan holdout ({HOLDOUT} train floor plans held out with seed {SEED}: "
        f"{', '.join(holdout['floor_plans'])}), with the domains learned without them. Every trajectory of "
        "those floor plans is planned from the simulator's true scene for its ground-truth goal "
        f"(planner `{report['backend']}`, {report['timeout_s']:g} s deadline), executed by teleport and scored "
        "with ALFRED's goal conditions; `recorded` is the start the trajectory has, each other row a start "
        "made from that scene by the simulator's own actions (`services/evaluation/start_states.py`), "
        "counted over the trajectories whose scene can have it:",
        "",
        "- `inside_closed`: the goal's object inside the nearest closed cabinet, drawer or other openable "
        "receptacle that takes it (not an appliance, not the goal's own receptacle);",
        "- `inside_appliance`: the goal's object inside the nearest fridge or microwave that takes it, shut "
        "(not the task's own appliance or receptacle; not for Pick Two);",
        "- `appliance_open`: the microwave of a heat or the fridge of a cool, or the goal's receptacle when it "
        "opens, already open;",
        "- `light_on`: the lamp of a look-at already on;",
        "- `in_hand`: the goal's object (the whole, for a slice) already in hand;",
        "- `one_placed`: one of a Pick Two already in the receptacle, the object of a movable-receptacle task "
        "already in the container, a plain pick-and-place's object already where it goes.",
        "",
        "| start state | scenes | success | " + " | ".join(t.replace("_", " ") for t in types) + " |",
        "| --- | ---: | ---: | " + " | ".join("---:" for _ in types) + " |",
    ]
    for name in [RECORDED, *START_STATES]:
        s = states.get(name)
        if s is None:
            continue
        cells = [f"{s['by_task_type'][t]:.0%}" if t in s["by_task_type"] else "-" for t in types]
        lines.append(f"| `{name}` | {s['episodes']} | {s['success_rate']:.1%} | " + " | ".join(cells) + " |")
    lines += ["", "## Why plans failed, by start state (most common first)", ""]
    lines += ["| start state | cause | scenes |", "| --- | --- | ---: |"]
    for name in [RECORDED, *START_STATES]:
        for cause, n in list(states.get(name, {}).get("causes", {}).items())[:6]:
            lines.append(f"| `{name}` | {cause.replace('|', '/')} | {n} |")
    others = [n for n in START_STATES if n in states]
    worst = min(others, key=lambda n: states[n]["success_rate"]) if others else RECORDED
    headline = Headline(
        "planner: every start state",
        f"recorded starts {states[RECORDED]['success_rate']:.1%} planned and executed to success; "
        f"{len(others)} start states no demonstration recorded at least {states[worst]['success_rate']:.1%} "
        f"(the lowest: {worst})",
        f"train's {HOLDOUT} held-out floor plans (seed {SEED}), {states[RECORDED]['episodes']} trajectories",
    )
    publish(out, lines, [headline], success_rate={n: s["success_rate"] for n, s in states.items()})
    return report
