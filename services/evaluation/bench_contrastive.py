"""`htnlift bench contrastive`: docs/contrastive.md, how the contrastive method encoder's
positives, temperature, steps and heads were chosen, on a floor-plan holdout of the train split
only (valid_seen never chooses). Each setting is trained on the methods of the other floor plans,
then k-means (k=7) clusters the methods of the trained-on floor plans and, apart, those of the
held-out ones; ARI, NMI and purity against the true task types, which training never sees.

MiniLM's token states of every text are computed once and shared by the settings (the
transformer is frozen: `llm/method_encoder.py`), so a setting takes a minute or two."""

from __future__ import annotations

import itertools
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..common.alfred.training import floor_plans_to_hold_out
from ..learner import cluster as clu
from ..learner.contrastive import ContrastiveOptions, batches, capped, positive_pairs
from ..learner.pipeline import LearnOptions, Stages, construct_all
from ..learner.sentences import as_words, sentence
from ..llm import method_encoder
from .reports import Headline, publish

COMMAND = "htnlift bench contrastive --out docs/contrastive.md"
HELD_FLOOR_PLANS, SEED = 10, 0
VARIATIONS = ("relevant", "full", "neither")
DEFAULT = ContrastiveOptions()
SETTINGS: tuple[tuple[str, ContrastiveOptions], ...] = (
    ("default", DEFAULT),
    ("temperature 0.02 (the seed's)", replace(DEFAULT, temperature=0.02)),
    ("temperature 0.1", replace(DEFAULT, temperature=0.1)),
    ("1000 steps", replace(DEFAULT, steps=1000)),
    ("4 heads", replace(DEFAULT, heads=4)),
    ("64 pairs of a kind per key", replace(DEFAULT, max_pairs=64)),
    ("every pair", replace(DEFAULT, max_pairs=1_000_000)),
    ("positives: steps, variations", replace(DEFAULT, positives="steps,variations")),
    ("positives: variations", replace(DEFAULT, positives="variations")),
)


def _scores(vectors: np.ndarray, truth: np.ndarray) -> clu.ClusterScores:
    return clu.scores(vectors, clu.kmeans(vectors, 7, SEED), list(truth), sample=2000)


def bench_contrastive(config, out: Path) -> dict:
    t0 = time.time()
    train = config.alfred_path / "json_2.1.0" / "train"
    held = frozenset(floor_plans_to_hold_out(train, HELD_FLOOR_PLANS, SEED))
    _o, trajs, methods = construct_all(
        train, config.alfred_path, config.cache_path, LearnOptions(progress=False), Stages(False)
    )
    plan_of = {t.path: t.floor_plan for t in trajs} | {t.task_id: t.floor_plan for t in trajs}
    is_held = np.array([plan_of.get(m.trajectory) in held for m in methods])
    inside = [m for m, h in zip(methods, is_held) if not h]
    truth = np.array([m.task_type for m in methods])
    texts = {v: [as_words(sentence(m, v)) for m in methods] for v in VARIATIONS}
    pairs = {o.positives: positive_pairs(inside, o.positives) for _n, o in SETTINGS}
    every = sorted(
        {t for ps in pairs.values() for p in ps for t in (p.anchor, p.positive)} | set(itertools.chain(*texts.values()))
    )
    ts = time.time()
    states = dict(zip(every, method_encoder.token_states(every, DEFAULT.max_tokens, progress=True)))
    states_s = time.time() - ts
    rows, figures = [], {}
    for name, opts in tqdm(SETTINGS, desc="settings", unit="setting"):
        bs = [
            [(p.anchor, p.positive) for p in b]
            for b in batches(
                capped(pairs[opts.positives], opts.max_pairs, opts.seed), opts.steps, opts.batch_size, opts.seed
            )
        ]
        tt = time.time()
        pooling, losses = method_encoder.train(
            bs, opts.temperature, opts.learning_rate, opts.max_tokens, opts.seed, False, states=states, heads=opts.heads
        )
        took = time.time() - tt
        cells, fig = [], {"train_s": round(took, 1), "loss": round(float(np.mean(losses[-100:])), 4)}
        for v in VARIATIONS:
            X = clu.embed(texts[v], lambda uniq, pool=pooling: method_encoder.pooled(pool, [states[u] for u in uniq]))
            for part, mask in (("trained on", ~is_held), ("held out", is_held)):
                s = _scores(X[mask], truth[mask])
                cells.append(f"{s.ari:.3f} / {s.purity:.3f}")
                fig[f"{v} {part}"] = {"ari": round(s.ari, 4), "nmi": round(s.nmi, 4), "purity": round(s.purity, 4)}
        figures[name] = fig
        rows.append(f"| {name} | {took:.0f} | {fig['loss']:.3f} | " + " | ".join(cells) + " |")
    base = []
    for v in VARIATIONS:
        X = clu.embed(texts[v], clu.minilm_encoder)
        for mask in (~is_held, is_held):
            s = _scores(X[mask], truth[mask])
            base.append(f"{s.ari:.3f} / {s.purity:.3f}")
    best = figures["default"]
    lines = [
        "# The contrastive method encoder: choosing its training on a floor-plan holdout",
        "",
        f"Regenerate with `{COMMAND}` (took {time.time() - t0:.0f} s on this machine: 2 cores).",
        "",
        f"The train split's {len(trajs)} demonstrations ({len(methods)} methods); {HELD_FLOOR_PLANS} of its floor "
        f"plans held out (seed {SEED}): {int(is_held.sum())} methods of demonstrations the encoder never sees, "
        f"{len(inside)} to train on. Each setting below is the default with one thing changed. k-means (k=7) "
        "clusters each part's methods on their own; every cell is ARI / purity against the true task types, which "
        "neither training nor clustering sees. MiniLM's token states of the "
        f"{len(every)} distinct texts took {states_s:.0f} s once and are shared by the settings; a setting's "
        "seconds are its training steps alone.",
        "",
        f"The default: {', '.join(f'{k} {v}' for k, v in asdict(DEFAULT).items())}.",
        "",
        "| setting | train s | final loss | relevant, trained on | relevant, held out | full, trained on | full, "
        "held out | neither, trained on | neither, held out |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        *rows,
        "| all-MiniLM-L6-v2, untrained | - | - | " + " | ".join(base) + " |",
        "",
        "`neither` has no arguments, so two objects of one class put in one place and an object put in a box "
        "put in place read alike (pick up, put, pick up, put): no encoder of that sentence can tell pick-two from "
        "a movable receptacle.",
    ]
    headline = Headline(
        "learner: contrastive encoder on unseen floor plans",
        f"held-out methods cluster at purity {best['full held out']['purity']:.3f} (full sentences) and "
        f"{best['relevant held out']['purity']:.3f} (relevant)",
        f"train, {HELD_FLOOR_PLANS} floor plans held out ({int(is_held.sum())} methods)",
    )
    publish(out, lines, [headline], settings=figures)
    return figures
