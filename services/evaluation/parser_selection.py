"""`htnlift bench language-selection`: docs/language-selection.md, how the learned parser's parts
were chosen, measured only on held-out parts of the train split (valid_seen never chooses):

- *trials*: 15% of the train trajectories held out, as valid_seen relates to train (the same
  tasks in the same floor plans, other trials and other annotators);
- *floor plans*: 15% of the floor plans held out, as the unseen splits relate to it.

For each, the parts are trained on the rest and added one at a time: the steps' pick-ups and
put-downs read on their own, the scene's instance counts, the fine-tuned goal encoder at several
shares of the mix, and heads trained on the pretrained encoder (the default) at several shares. It
takes about half an hour (two encoder fine-tunings)."""

from __future__ import annotations

import random
import time
from collections import defaultdict
from pathlib import Path

from ..common.alfred.loader import iter_trajectories
from ..llm import learned, parser_model
from ..llm.goal_encoder import train_goal_encoder
from .reports import publish

COMMAND = "htnlift bench language-selection"
HELD_SHARE = 0.15
MIXES = (0.3, 0.5, 0.7)
STEP_MIXES = (0.1, 0.2, 0.3)  # with the steps the regression carries most: smaller shares


def holdouts(groups: list[tuple[str, str, list]], seed: int = 0) -> dict[str, tuple[list, list]]:
    """(train, held) example lists by trial and by floor plan; groups are (trial, floor plan, examples)."""
    out = {}
    for name, key in (("trials", 0), ("floor plans", 1)):
        keys = sorted({g[key] for g in groups})
        random.Random(seed).shuffle(keys)
        held = set(keys[: max(1, int(len(keys) * HELD_SHARE))])
        out[name] = (
            [e for g in groups if g[key] not in held for e in g[2]],
            [e for g in groups if g[key] in held for e in g[2]],
        )
    return out


def score(held: list, P: list, ratios: dict | None) -> dict:
    """Exact match over all annotations, on movable receptacles and on the worst task type."""
    by_type = defaultdict(list)
    for e, p in zip(held, P):
        got, _ = parser_model.joint_decode(p, parser_model.SceneClasses.of(e.scene), count_ratios=ratios)
        by_type[e.labels["task_type"]].append(all(got.get(f) == e.labels[f] for f in learned.FIELDS))
    rate = {t: sum(v) / len(v) for t, v in by_type.items()}
    worst = min(rate, key=rate.get)
    return {
        "exact_match": sum(sum(v) for v in by_type.values()) / len(held),
        "movable": rate.get("pick_and_place_with_movable_recep", float("nan")),
        "worst": rate[worst],
        "worst_type": worst,
    }


def bench_language_selection(config, out: Path, seed: int = 0) -> dict:
    t0 = time.time()
    root = config.alfred_path
    groups = [
        (t.path, t.floor_plan, learned.examples_of(t, root)) for t in iter_trajectories(root / "json_2.1.0" / "train")
    ]
    results: dict[str, list] = {}
    sizes: dict[str, tuple[int, int]] = {}
    for split, (train, held) in holdouts(groups, seed).items():
        rows = results[split] = []
        sizes[split] = (len(train), len(held))
        ratios = learned.count_likelihood_ratios(train)
        goals, steps = [e.goal for e in held], [e.steps for e in held]
        encoder = train_goal_encoder(
            [e.goal for e in train], [e.labels for e in train], learned.FIELDS, seed=seed, progress=True
        )
        P_enc = encoder.probabilities(goals)
        heads = train_goal_encoder(
            [e.goal for e in train], [e.labels for e in train], learned.FIELDS, seed=seed, finetune=False
        )
        P_heads = heads.probabilities(goals)
        P_goal = learned.fit_field_models(train, use_steps=False, seed=seed).probabilities(goals, steps)
        rows.append(("goal", "regression", score(held, P_goal, None)))
        rows.append(("goal", "regression, counts", score(held, P_goal, ratios)))
        rows.append(("goal", "encoder alone, counts", score(held, P_enc, ratios)))
        for w in MIXES:
            mixed = [parser_model.mix_geometric(a, b, w) for a, b in zip(P_enc, P_goal)]
            rows.append(("goal", f"regression and encoder ({w:.0%} encoder), counts", score(held, mixed, ratios)))
        rows.append(("goal", "encoder heads alone, counts", score(held, P_heads, ratios)))
        for w in MIXES:
            mixed = [parser_model.mix_geometric(a, b, w) for a, b in zip(P_heads, P_goal)]
            rows.append(("goal", f"regression and encoder heads ({w:.0%}), counts", score(held, mixed, ratios)))
        P_v3 = learned.fit_field_models(train, use_steps=True, seed=seed, step_structure=False).probabilities(
            goals, steps
        )
        rows.append(("goal+steps", "regression, version-3 step views", score(held, P_v3, None)))
        rows.append(("goal+steps", "regression, version-3 step views, counts", score(held, P_v3, ratios)))
        P_steps = learned.fit_field_models(train, use_steps=True, seed=seed).probabilities(goals, steps)
        rows.append(("goal+steps", "regression, pick-ups and put-downs, counts", score(held, P_steps, ratios)))
        w = MIXES[0]  # the steps carry most of it: only the smallest share is tried
        mixed = [parser_model.mix_geometric(a, b, w) for a, b in zip(P_enc, P_steps)]
        rows.append(
            ("goal+steps", f"pick-ups and put-downs and encoder ({w:.0%} encoder), counts", score(held, mixed, ratios))
        )
        for w in STEP_MIXES:
            mixed = [parser_model.mix_geometric(a, b, w) for a, b in zip(P_heads, P_steps)]
            rows.append(
                (
                    "goal+steps",
                    f"pick-ups and put-downs and encoder heads ({w:.0%}), counts",
                    score(held, mixed, ratios),
                )
            )
    took = round(time.time() - t0)
    lines = [
        "# Language: how the learned parser's parts were chosen",
        "",
        f"Regenerate with `{COMMAND}` (took {took} s on this machine: 2 cores, no GPU). Only the train split is "
        f"read: {HELD_SHARE:.0%} of its trajectories (*trials*: the same tasks and floor plans as the rest, as "
        f"valid_seen relates to train) or of its floor plans (*floor plans*: as the unseen splits relate to it) "
        "are held out, the parser's parts are trained on the rest, and each held-out annotation is decoded "
        "against its own scene's classes. Exact match means all six fields right. `counts` weighs each "
        "candidate object and movable receptacle by how many instances of it the scene holds "
        "(`learned.count_likelihood_ratios`); `encoder` is the fine-tuned goal encoder (`goal_encoder.py`), "
        "mixed geometrically with the regression; `encoder heads` are heads trained on the pretrained encoder "
        "(`finetune=False`; the whole first training then takes about two minutes, against about fifteen with "
        "fine-tuning: `docs/language.md`), the default since the first parse should not wait on fine-tuning; "
        "fine-tuning is the option `llm.finetune_goal_encoder`. What the parser uses is set in "
        "`learned.ENCODER_WEIGHT`, chosen on the floor plans.",
        "",
    ]
    for split in ("trials", "floor plans"):
        n_train, n_held = sizes[split]
        lines += [
            f"## Held out: {split} ({n_held} annotations held out, {n_train} trained on)",
            "",
            "| inputs | parts | exact match | movable receptacle | worst task type |",
            "| --- | --- | ---: | ---: | --- |",
        ]
        lines += [
            f"| {inputs} | {name} | {r['exact_match']:.1%} | {r['movable']:.1%} | {r['worst']:.1%} ({r['worst_type']}) |"
            for inputs, name, r in results[split]
        ]
        lines.append("")
    # how the parser's parts were chosen, on held-out parts of train: no line of the README's table
    publish(out, lines, [], sizes=sizes)
    return results
