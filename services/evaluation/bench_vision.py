"""`htnlift bench vision`: how long a semantic-map frame update takes on this machine
(docs/vision.md). Frames are rendered along the expert's path of valid_seen episodes."""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path

import numpy as np

from ..common.alfred import load_ontology
from ..sim.knowledge import load_split
from ..sim.render import Renderer
from ..sim.world import World
from ..vision.mapping import SemanticMap
from ..vision.spec import MapSpec
from .reports import Headline, publish

COMMAND = "htnlift bench vision --out docs/vision.md"
RANDOM_SAMPLE = 60  # random exploration is a baseline; its runs take the full budget, so a sample
HARSH = "max_recall=0.85,confusion=0.2,merge=0.06,split=0.06"  # the defaults, errors doubled, recall 0.85


def _map_row(label: str, r: dict) -> str:
    return (
        f"| {label} | {r['episodes']} | {r['targets_found_rate']:.1%} | {r['targets_located_rate']:.1%} | "
        f"{r['position_error_m']['p50']:.3f} | "
        f"{r['position_error_m']['p90']:.3f} | {r['coverage']:.1%} | {r['frame_ms']['p50']:.1f} / {r['frame_ms']['p95']:.1f} |"
    )


def map_accuracy(config, data: Path) -> tuple[list[str], dict]:
    from .maps import map_eval

    runs = {
        "frontier, ground truth": dict(explore_kind="frontier"),
        "frontier, noisy perception": dict(explore_kind="frontier", perception="noisy"),
        f"frontier, noisy perception {HARSH.replace(',', ' ')}": dict(explore_kind="frontier", noise=HARSH),
        f"random, ground truth (sample of {RANDOM_SAMPLE})": dict(explore_kind="random", limit=RANDOM_SAMPLE),
    }
    results = {k: map_eval(data, config.alfred_path, config.cache_path, steps=300, **kw) for k, kw in runs.items()}
    lines = [
        "## Map accuracy (`htnlift map-eval --data <valid_seen> --explore frontier|random --steps 300 "
        "[--perception noisy] [--noise ...]`)",
        "",
        "Each valid_seen trajectory is an episode: the agent starts at the episode's start and explores for at most 300 "
        "actions through the agent interface (random: the dissertation's random moves; frontier: look around, then "
        "fast marching to the nearest reachable frontier and look around again until no frontier is left, then close "
        "looks: go to the nearest seen floor more than 1.5 m from everywhere the agent has been and look around, "
        "until none is left; objects inside closed receptacles stay unseen, since exploring opens nothing). "
        "*Targets found*: the goal object and the goal receptacle (and the movable receptacle or the lamp) are in the "
        "map's inventory, the dissertation's measure. *Located*: besides, each has a mapped instance within 0.5 m of a "
        "true object of its class, so a misclassified instance elsewhere does not count. Position error: each mapped instance to the nearest true object "
        "of its class, on the floor plane. Coverage: the share of the reachable floor grid seen. *Noisy perception*: "
        "every frame goes through the model of a learned segmenter and depth estimator (docs/perception.md) with "
        "its defaults, or with the parameters named in the row replaced (`--noise`).",
        "",
        "| exploration, perception | episodes | targets found | located | position error p50 (m) | p90 (m) | "
        "coverage | frame ms p50 / p95 |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    lines += [_map_row(k, r) for k, r in results.items()]
    lines += [
        "",
        "The dissertation's mapping found the needed objects in 30% of its episodes.",
        "",
        "### Coverage and targets found against steps",
        "",
        "| step | " + " | ".join(f"{k}: coverage, found" for k in results) + " |",
        "| ---: | " + " | ".join("---:" for _ in results) + " |",
    ]
    steps = sorted({int(s) for r in results.values() for s in r["by_step"]})
    for s in steps:
        cells = []
        for r in results.values():
            row = r["by_step"].get(s)
            cells.append(f"{row['coverage']:.1%}, {row['targets_found_rate']:.1%}" if row else "")
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "A frontier run stops when no frontier and no close look is left; its map then stays as it is in later rows.",
        "",
        "### What was missed (frontier, ground truth)",
        "",
        "| class | episodes |",
        "| --- | ---: |",
    ]
    lines += [f"| {c} | {n} |" for c, n in results["frontier, ground truth"]["most_missed"].items()]
    lines.append("")
    return lines, results


def bench_vision(config, out: Path, episodes: int = 20) -> dict:
    t0 = time.time()  # the whole command: loading, frame updates and the map-accuracy runs
    root = config.alfred_path
    data = root / "json_2.1.0" / "valid_seen"
    ont = load_ontology(root)
    trajs, kb = load_split(data, root, config.cache_path)
    classes = sorted(ont.world_classes)
    times = []
    for traj in trajs[:: max(1, len(trajs) // episodes)][:episodes]:
        w = World(traj, kb)
        r = Renderer(w)
        a = w.state.agent
        m = SemanticMap(classes, (a.x, a.z))
        for la in traj.low_actions:
            f = r.render()
            s = time.perf_counter()
            m.update(f.depth, f.instance_ids, f.classes, (a.x, a.y, a.z, a.rotation, a.horizon))
            times.append(time.perf_counter() - s)
            w.step(la.action, la.object_id, la.receptacle_object_id)
    ms = np.array(times) * 1000
    result = {
        "frames": len(ms),
        "p50_ms": float(np.median(ms)),
        "p95_ms": float(np.percentile(ms, 95)),
        "max_ms": float(ms.max()),
    }
    accuracy, maps = map_accuracy(config, data)
    lines = [
        "# Vision: semantic-map frame updates",
        "",
        f"Regenerate with `{COMMAND}` (took {time.time() - t0:.0f} s). Machine: {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores; numpy on the CPU.",
        "",
        f"One update projects a 300x300 z-depth frame with its instance segmentation into the "
        f"{len(classes) + 2} x {MapSpec().size} x {MapSpec().size} map (5 cm cells). Frames rendered along the expert paths of {episodes} "
        "valid_seen episodes; the time is the update alone.",
        "",
        "| frames | p50 | p95 | max |",
        "| ---: | ---: | ---: | ---: |",
        f"| {result['frames']} | {result['p50_ms']:.1f} ms | {result['p95_ms']:.1f} ms | {result['max_ms']:.1f} ms |",
        "",
        "Target: at most 30 ms at the median.",
        "",
    ]
    gt, noisy = maps["frontier, ground truth"], maps["frontier, noisy perception"]
    headline = Headline(
        "vision: semantic map after exploring",
        f"goal object and receptacle located {gt['targets_located_rate']:.1%} (noisy perception "
        f"{noisy['targets_located_rate']:.1%}); a frame update {result['p50_ms']:.1f} ms at the median",
        f"valid_seen ({gt['episodes']} episodes, 300 steps of frontier exploration)",
    )
    publish(
        out,
        lines + accuracy,
        [headline],
        frame_ms_p50=result["p50_ms"],
        located={k: r["targets_located_rate"] for k, r in maps.items()},
        found={k: r["targets_found_rate"] for k, r in maps.items()},
    )
    return result
