"""`htnlift bench vision`: how long a semantic-map frame update takes on this machine
(docs/vision.md). Frames are rendered along the expert's path of valid_seen episodes."""
from __future__ import annotations

import os
import platform
import time
from pathlib import Path

import numpy as np

from ..common.alfred import load_ontology
from ..controller.sim.knowledge import load_split
from ..controller.sim.render import Renderer
from ..controller.sim.world import World
from .mapping import SemanticMap

COMMAND = "htnlift bench vision --out docs/vision.md"


def bench_vision(config, out: Path, episodes: int = 20) -> dict:
    root = config.alfred_path
    data = root / "json_2.1.0" / "valid_seen"
    ont = load_ontology(root)
    trajs, kb = load_split(data, root, config.cache_path)
    classes = sorted(ont.world_classes)
    times = []
    t0 = time.time()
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
    result = {"frames": len(ms), "p50_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)),
              "max_ms": float(ms.max()), "device": str(m.device)}
    lines = ["# Vision: semantic-map frame updates", "",
             f"Regenerate with `{COMMAND}` (took {time.time() - t0:.0f} s). Machine: {platform.processor() or platform.machine()}, "
             f"{os.cpu_count()} cores; torch on {result['device']}.", "",
             f"One update projects a 300x300 z-depth frame with its instance segmentation into the "
             f"{len(classes) + 2} x 240 x 240 map (5 cm cells). Frames rendered along the expert paths of {episodes} "
             "valid_seen episodes; the time is the update alone.", "",
             "| frames | p50 | p95 | max |", "| ---: | ---: | ---: | ---: |",
             f"| {result['frames']} | {result['p50_ms']:.1f} ms | {result['p95_ms']:.1f} ms | {result['max_ms']:.1f} ms |", "",
             "Target: at most 30 ms at the median.", "",
             "Not measured yet: map accuracy with exploration (`htnlift map-eval`, random and frontier exploration, the "
             "noise model) — issue 6 continues.", ""]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines))
    return result
