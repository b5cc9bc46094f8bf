"""`htnlift bench perception`: what the noisy perception (sim/perception.py) does to real frames
of the simulator, measured against the ground truth of the same frames: detection recall by
apparent size, how often a found instance takes another class, and depth error and missing
depth by distance. Its parameters, and where each comes from, head the report."""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import fields
from pathlib import Path

import numpy as np

from ..common.alfred.confusable import alike
from ..sim.agent import AgentInterface
from ..sim.knowledge import KnowledgeBase
from ..sim.perception import SPLIT_ID_OFFSET, NoisyPerception
from ..sim.world import World
from .reports import publish

COMMAND = "htnlift bench perception"
TRAJECTORIES = 40  # evenly spread over the train split
SIZE_BINS = (0, 100, 1000, 5000, 10**9)  # pixels of a 300x300 frame
DEPTH_BINS = (0.0, 1.0, 2.0, 3.0, 5.0)  # metres
VIEWS = ("", "RotateRight", "RotateRight", "RotateRight", "LookDown", "RotateRight", "RotateRight", "RotateRight")

SOURCES = {  # where each default comes from
    "max_recall": "assumption: a Mask R-CNN trained on ALFRED's frames finds nearly every large, unoccluded object",
    "size_px": "assumption: small objects are missed most (COCO-style detectors' AP falls steeply below 32x32 px)",
    "confusion": "assumption: alike classes (the groups in sim/perception.py) are confused one detection in ten",
    "merge": "assumption",
    "split": "assumption",
    "boundary_px": "assumption: masks are off by a pixel or two",
    "depth_sigma_m": "assumption",
    "depth_sigma_per_m": "assumption: a monocular estimate errs by a few % of range",
    "missing_depth": "assumption",
    "missing_per_m": "assumption",
    "seed": "the noise's seed (per episode step)",
}


def _bin(value: float, edges) -> int:
    return int(np.searchsorted(edges, value, side="right") - 1)


def bench_perception(config, out: Path) -> dict:
    t0 = time.perf_counter()
    split = config.training_split
    trajs = list(split.trajectories())
    picked = [trajs[int(i * len(trajs) / TRAJECTORIES)] for i in range(TRAJECTORIES)]
    kb = KnowledgeBase(split.directory, config.alfred_path, _ontology(config), config.cache_path, trajectories=picked)
    p = NoisyPerception()
    found, total = defaultdict(int), defaultdict(int)
    confusable_found = confused = 0
    err, miss, pix = defaultdict(list), defaultdict(int), defaultdict(int)
    frames = 0
    for traj in picked:
        agent = AgentInterface(World(traj, kb), render=True)
        for view in VIEWS:
            obs = agent.act(view) if view else agent.last
            frames += 1
            depth, ids, classes = p.sense(obs.step + 1000 * frames, obs.depth, obs.instance_ids, obs.classes)
            for inst, cls in obs.classes.items():
                mask = obs.instance_ids == inst
                n = int(mask.sum())
                if n == 0:
                    continue
                b = _bin(n, SIZE_BINS)
                total[b] += 1
                labels = {int(i) for i in np.unique(ids[mask])} - {0}
                own = [classes[i] for i in sorted(labels) if i in (inst, inst + SPLIT_ID_OFFSET)]
                if labels:
                    found[b] += 1
                if own and alike(cls):
                    confusable_found += 1
                    confused += own[0] != cls
            for k in range(len(DEPTH_BINS) - 1):
                sel = (obs.depth >= DEPTH_BINS[k]) & (obs.depth < DEPTH_BINS[k + 1])
                if not sel.any():
                    continue
                pix[k] += int(sel.sum())
                miss[k] += int((depth[sel] == 0).sum())
                ok = sel & (depth > 0)
                err[k].append(np.abs(depth[ok] - obs.depth[ok]))
    took = round(time.perf_counter() - t0)
    lines = [
        "# Perception: the noisy model of a learned segmenter and depth estimator",
        "",
        f"Regenerate with `{COMMAND}` (took {took} s on this machine). `--perception noisy` (eval, run, map-eval) "
        "puts every frame the robot sees through this model before the map, the targeting or the vision service "
        "sees it; the world still resolves an interaction's pixel to what is really there. The errors are drawn "
        "per frame from the step and the seed, so an episode stays a function of its inputs. No published "
        "per-class figures of a detector on ALFRED were at hand here: every default below is an assumption, "
        "said so, and measured below for what it does to frames; `docs/eval/report.md` and "
        "`docs/eval-holdout/report.md` give what it does to episodes (the noisy rows).",
        "",
        "| parameter | default | source |",
        "| --- | ---: | --- |",
    ]
    for f in fields(NoisyPerception):
        lines.append(f"| `{f.name}` | {getattr(p, f.name)} | {SOURCES.get(f.name, 'assumption')} |")
    lines += [
        "",
        f"## Measured on {frames} frames ({TRAJECTORIES} train trajectories, 8 views from each start)",
        "",
        "| apparent size (pixels) | instances | labelled (as itself, or merged into or covered by a neighbour) |",
        "| --- | ---: | ---: |",
    ]
    for b in range(len(SIZE_BINS) - 1):
        hi = "and more" if SIZE_BINS[b + 1] > 10**8 else f"to {SIZE_BINS[b + 1]}"
        if total[b]:
            lines.append(f"| {SIZE_BINS[b]} {hi} | {total[b]} | {found[b] / total[b]:.1%} |")
    lines += [
        "",
        f"Found instances of a confusable class labelled as another of its group: {confused} of {confusable_found} "
        f"({confused / max(confusable_found, 1):.1%}).",
        "",
        "| true depth (m) | pixels | median abs error (m) | p90 abs error (m) | no depth |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for k in range(len(DEPTH_BINS) - 1):
        if pix[k]:
            e = np.concatenate(err[k]) if err[k] else np.zeros(1)
            lines.append(
                f"| {DEPTH_BINS[k]:.0f} to {DEPTH_BINS[k + 1]:.0f} | {pix[k]} | {np.median(e):.3f} | "
                f"{np.percentile(e, 90):.3f} | {miss[k] / pix[k]:.1%} |"
            )
    # a model's parameters, not a result: no line of the README's results table
    publish(out, lines, [], frames=frames, parameters={f.name: getattr(p, f.name) for f in fields(NoisyPerception)})
    return {"frames": frames, "seconds": took}


def _ontology(config):
    from ..common.alfred import load_ontology

    return load_ontology(config.alfred_path)
