"""The learned parser: one classifier per field of the formal goal (task type, object, parent,
movable receptacle, toggle target, sliced), trained on the train split's annotations and their
`pddl_params`, then a joint decoder that picks the most probable *consistent* goal: the task
type fixes which fields are empty, and when the scene's classes are known the goal must be
possible there (the object present, twice for Pick Two; a knife for a sliced object; the
receptacles present). TF-IDF over words and characters of the goal sentence, and over the
steps (all of them, the pick-up step, the last two) when they are given; logistic regression.

Trained only on `<alfred-root>/json_2.1.0/train`, cached under the data's content hash and the
seed, so an evaluation never trains on what it reads."""
from __future__ import annotations

import hashlib
import logging
import math
import os
import pickle
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..common.alfred.loader import data_hash, iter_trajectories
from ..common.alfred.records import TASK_TYPES

log = logging.getLogger(__name__)
FIELDS = ("task_type", "object", "parent", "mrecep", "toggle", "sliced")
INPUTS = ("goal", "goal+steps")
MODEL_VERSION = 3  # bump when features or decoding change, so caches are rebuilt
KNIVES = ("Knife", "ButterKnife")
PICKUP = re.compile(r"\b(pick|take|grab|get|remove|lift|retrieve|collect)\b", re.I)


@dataclass(frozen=True)
class Example:
    goal: str
    steps: tuple[str, ...]
    labels: dict = field(default_factory=dict)  # field -> str ("True"/"False" for sliced)


def label_of(traj) -> dict:
    p = traj.pddl_params
    return {"task_type": traj.task_type, "object": p.object_target, "parent": p.parent_target,
            "mrecep": p.mrecep_target, "toggle": p.toggle_target, "sliced": str(bool(p.object_sliced))}


def train_examples(train_dir: Path) -> list[Example]:
    return [Example(a.task_desc, tuple(a.high_descs), label_of(t))
            for t in iter_trajectories(train_dir) for a in t.annotations]


def _views(goal: str, steps: Sequence[str], use_steps: bool) -> dict[str, str]:
    v = {"goal": goal, "goal_chars": goal}
    if use_steps:
        pick = next((s for s in steps if PICKUP.search(s)), "")
        v.update(steps=" ".join(steps), pick=pick, last=steps[-1] if steps else "",
                 second_last=steps[-2] if len(steps) > 1 else "")
    return v


@dataclass
class FieldModels:
    """Vectorizers and one classifier per field, for one kind of input."""
    use_steps: bool
    vectorizers: dict
    classifiers: dict  # field -> LogisticRegression

    def features(self, goals: Sequence[str], steps: Sequence[Sequence[str]]):
        from scipy.sparse import hstack
        views = [_views(g, s, self.use_steps) for g, s in zip(goals, steps)]
        return hstack([vec.transform([v[k] for v in views]) for k, vec in self.vectorizers.items()]).tocsr()

    def probabilities(self, goals: Sequence[str], steps: Sequence[Sequence[str]]) -> list[dict[str, dict[str, float]]]:
        X = self.features(goals, steps)
        per_field = {f: (c.classes_, c.predict_proba(X)) for f, c in self.classifiers.items()}
        return [{f: dict(zip(cls, map(float, probs[i]))) for f, (cls, probs) in per_field.items()} for i in range(X.shape[0])]


class ConstantField:
    """A field with one value in the training data."""

    def __init__(self, value: str) -> None:
        self.classes_ = np.array([value])

    def predict_proba(self, X) -> np.ndarray:
        return np.ones((X.shape[0], 1))


def fit_field_models(examples: Sequence[Example], use_steps: bool, seed: int = 0, C: float = 10.0,
                     n_jobs: int = 2) -> FieldModels:
    from joblib import Parallel, delayed
    from scipy.sparse import hstack
    from sklearn.feature_extraction.text import TfidfVectorizer
    from sklearn.linear_model import LogisticRegression
    views = [_views(e.goal, e.steps, use_steps) for e in examples]
    vectorizers = {}
    for k in views[0]:
        vectorizers[k] = (TfidfVectorizer(analyzer="char_wb", ngram_range=(2, 5), sublinear_tf=True, min_df=3)
                          if k == "goal_chars" else TfidfVectorizer(ngram_range=(1, 2), sublinear_tf=True, min_df=2))
    X = hstack([vec.fit_transform([v[k] for v in views]) for k, vec in vectorizers.items()]).tocsr()

    def fit(f: str):
        y = [e.labels[f] for e in examples]
        if len(set(y)) < 2:  # a field the data never varies
            return f, ConstantField(y[0])
        return f, LogisticRegression(C=C, max_iter=3000, random_state=seed).fit(X, y)
    fitted = Parallel(n_jobs=n_jobs, prefer="threads")(delayed(fit)(f) for f in FIELDS)
    return FieldModels(use_steps, vectorizers, dict(fitted))


# Joint decoding -----------------------------------------------------------------------------

@dataclass(frozen=True)
class Scene:
    """What is known of the scene: a count per class (one per instance seen)."""
    counts: Counter

    @classmethod
    def of(cls, classes: Iterable[str]) -> "Scene | None":
        c = Counter(x for x in classes if x)
        return cls(c) if c else None

    def has(self, cls: str, n: int = 1) -> bool:
        return self.counts.get(cls, 0) >= n


def _ranked(dist: dict[str, float], k: int, keep=lambda v: True) -> list[tuple[str, float]]:
    return [(v, p) for v, p in sorted(dist.items(), key=lambda kv: -kv[1]) if keep(v)][:k]


def joint_decode(P: dict[str, dict[str, float]], scene: Scene | None = None, k: int = 8) -> tuple[dict, float]:
    """The most probable goal that is consistent with its task type and, given a scene, possible
    in it. Returns the fields and the goal's probability under the field models."""
    def present(n: int = 1):
        return lambda v: scene is None or scene.has(v, n)
    lg = lambda p: math.log(max(p, 1e-12))  # noqa: E731
    best, best_score = None, -math.inf
    for tt, p_tt in _ranked(P["task_type"], len(TASK_TYPES)):
        look, movable = tt == "look_at_obj_in_light", tt == "pick_and_place_with_movable_recep"
        n_obj = 2 if tt == "pick_two_obj_and_place" else 1
        objs = _ranked(P["object"], k, present(n_obj))
        parents = [("", P["parent"].get("", 0.0))] if look else _ranked(P["parent"], k, lambda v: v != "" and present()(v))
        mreceps = (_ranked(P["mrecep"], k, lambda v: v != "" and present()(v)) if movable
                   else [("", P["mrecep"].get("", 0.0))])
        toggles = (_ranked(P["toggle"], 3, lambda v: v != "" and present()(v)) if look
                   else [("", P["toggle"].get("", 0.0))])
        knife = scene is None or any(scene.has(c) for c in KNIVES)
        slices = [(v, p) for v, p in P["sliced"].items() if v == "False" or knife]
        base = lg(p_tt)
        for o, p_o in objs:
            for pa, p_pa in parents:
                for mr, p_mr in mreceps:
                    if mr and mr == o:
                        continue
                    for tg, p_tg in toggles:
                        for sl, p_sl in slices:
                            s = base + lg(p_o) + lg(p_pa) + lg(p_mr) + lg(p_tg) + lg(p_sl)
                            if s > best_score:
                                best_score = s
                                best = {"task_type": tt, "object": o, "parent": pa, "mrecep": mr, "toggle": tg,
                                        "sliced": sl}
    if best is None:  # nothing the scene allows: the scene list is incomplete, so decode without it
        return joint_decode(P, None, k) if scene is not None else ({}, 0.0)
    return best, math.exp(best_score)


# The trained model, cached ------------------------------------------------------------------

@dataclass
class LearnedParserModel:
    data_hash: str
    seed: int
    by_inputs: dict  # "goal" | "goal+steps" -> FieldModels
    vocabulary: frozenset  # words of the training goals, for the English-ness check

    def models(self, with_steps: bool) -> FieldModels:
        return self.by_inputs["goal+steps" if with_steps else "goal"]


def train_learned_parser(train_dir: Path, seed: int = 0, examples: Sequence[Example] | None = None,
                         progress: bool = False) -> LearnedParserModel:
    examples = list(examples) if examples is not None else train_examples(train_dir)
    if not examples:
        raise ValueError(f"no training annotations under {train_dir}")
    by_inputs = {}
    for inputs in INPUTS:
        if progress:
            log.info("training the learned parser (%s) on %d annotations", inputs, len(examples))
        by_inputs[inputs] = fit_field_models(examples, use_steps=inputs == "goal+steps", seed=seed)
    vocab = frozenset(w for e in examples for w in re.findall(r"[a-z]+", e.goal.lower()))
    digest = hashlib.sha256(repr([(e.goal, e.steps, sorted(e.labels.items())) for e in examples]).encode()).hexdigest()
    return LearnedParserModel(digest, seed, by_inputs, vocab)


def load_learned_parser(alfred_root: Path, cache_dir: Path | None, seed: int = 0, progress: bool = False) -> LearnedParserModel:
    """The parser trained on `<alfred_root>/json_2.1.0/train`, from the cache when the data's
    hash, the seed and the model version match; trained (about two minutes) otherwise."""
    train_dir = Path(alfred_root) / "json_2.1.0" / "train"
    if not train_dir.is_dir():
        raise FileNotFoundError(f"the learned parser trains on {train_dir}, which does not exist")
    key = f"{data_hash(train_dir)[:16]}-s{seed}-v{MODEL_VERSION}"
    path = Path(cache_dir) / f"parser-{key}.pkl" if cache_dir else None
    if path is not None and path.exists():
        with path.open("rb") as fh:
            return pickle.load(fh)
    model = train_learned_parser(train_dir, seed, progress=progress)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        with tmp.open("wb") as fh:
            pickle.dump(model, fh, protocol=pickle.HIGHEST_PROTOCOL)
        tmp.replace(path)
    return model


def english_share(text: str, vocabulary: frozenset) -> float:
    """The share of the text's words seen in training goals (0 for no words)."""
    ws = re.findall(r"[^\W\d_]+", text.lower())
    return sum(w in vocabulary for w in ws) / len(ws) if ws else 0.0
