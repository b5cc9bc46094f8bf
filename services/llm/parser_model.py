"""The learned parser's trained model and what it does at parse time: the views and features of
an instruction, one classifier per field of the formal goal (FieldModels), the mix of their
distributions with the goal encoder's, and the joint decoder that picks the most probable
consistent goal, possible in the scene when its classes are known. Training and the cache are
learned.py's; the files on disk parser_store.py's. Both import this module; it imports neither."""

from __future__ import annotations

import math
import re
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..common.alfred.hddl import KNIVES
from ..common.alfred.records import TASK_TYPES
from .goal_encoder import GoalEncoder

PICKUP = re.compile(r"\b(pick|take|grab|get|remove|lift|retrieve|collect)\b", re.I)
PUTDOWN = re.compile(r"\b(put|place|set|drop|insert|leave|deposit)\b", re.I)
COUNTED_FIELDS = ("object", "mrecep")  # movable things, whose instance count in a scene varies
MAX_COUNT = 4  # counts of 4 or more share one likelihood ratio
# The goal encoder's share of the (geometric) mix with the regression, per input, for the
# fine-tuned encoder and for heads on the pretrained one; chosen on the train split's held-out
# floor plans (docs/language-selection.md).
ENCODER_WEIGHT = {"finetuned": {"goal": 0.7, "goal+steps": 0.3}, "heads": {"goal": 0.5, "goal+steps": 0.2}}


def _views(goal: str, steps: Sequence[str], use_steps: bool, step_structure: bool = True) -> dict[str, str]:
    v = {"goal": goal, "goal_chars": goal}
    if use_steps and not step_structure:  # the version-3 views, kept for the selection report
        v.update(
            steps=" ".join(steps),
            pick=next((s for s in steps if PICKUP.search(s)), ""),
            last=steps[-1] if steps else "",
            second_last=steps[-2] if len(steps) > 1 else "",
        )
    elif use_steps:
        # A movable receptacle is the second thing picked up and the first thing put something
        # in; Pick Two picks up twice; so the pick-ups and put-downs are read on their own.
        picks = [s for s in steps if PICKUP.search(s)]
        puts = [s for s in steps if PUTDOWN.search(s)]
        v.update(
            steps=" ".join(steps),
            pick=picks[0] if picks else "",
            pick2=picks[1] if len(picks) > 1 else "",
            put1=puts[0] if puts else "",
            put2=puts[1] if len(puts) > 1 else "",
            last=steps[-1] if steps else "",
            second_last=steps[-2] if len(steps) > 1 else "",
            shape=f"npick{min(len(picks), 4)} nput{min(len(puts), 4)} nsteps{min(len(steps), 9)}",
        )
    return v


@dataclass
class FieldModels:
    """Vectorizers and one classifier per field, for one kind of input."""

    use_steps: bool
    vectorizers: dict
    classifiers: dict  # field -> LogisticRegression
    step_structure: bool = True

    def features(self, goals: Sequence[str], steps: Sequence[Sequence[str]]):
        from scipy.sparse import hstack

        views = [_views(g, s, self.use_steps, self.step_structure) for g, s in zip(goals, steps)]
        return hstack([vec.transform([v[k] for v in views]) for k, vec in self.vectorizers.items()]).tocsr()

    def probabilities(self, goals: Sequence[str], steps: Sequence[Sequence[str]]) -> list[dict[str, dict[str, float]]]:
        X = self.features(goals, steps)
        per_field = {f: (c.classes_, c.predict_proba(X)) for f, c in self.classifiers.items()}
        return [
            {f: dict(zip(cls, map(float, probs[i]))) for f, (cls, probs) in per_field.items()}
            for i in range(X.shape[0])
        ]


class ConstantField:
    """A field with one value in the training data."""

    def __init__(self, value: str) -> None:
        self.classes_ = np.array([value])

    def predict_proba(self, X) -> np.ndarray:
        return np.ones((X.shape[0], 1))


# Joint decoding -----------------------------------------------------------------------------


@dataclass(frozen=True)
class SceneClasses:
    """What is known of the scene: a count per class (one per instance seen)."""

    counts: Counter

    @classmethod
    def of(cls, classes: Iterable[str]) -> SceneClasses | None:
        c = Counter(x for x in classes if x)
        return cls(c) if c else None

    def has(self, cls: str, n: int = 1) -> bool:
        return self.counts.get(cls, 0) >= n


def _ranked(dist: dict[str, float], k: int, keep=lambda v: True) -> list[tuple[str, float]]:
    return [(v, p) for v, p in sorted(dist.items(), key=lambda kv: -kv[1]) if keep(v)][:k]


def weigh_by_counts(P: dict[str, dict[str, float]], scene: SceneClasses, ratios: dict[str, tuple[float, ...]]) -> dict:
    """The field distributions times each candidate's instance-count likelihood ratio, renormalized."""
    out = dict(P)
    for f, r in ratios.items():
        w = {v: p * (r[min(scene.counts.get(v, 0), MAX_COUNT)] if v else 1.0) for v, p in P[f].items()}
        z = sum(w.values()) or 1.0
        out[f] = {v: x / z for v, x in w.items()}
    return out


def joint_decode(
    P: dict[str, dict[str, float]],
    scene: SceneClasses | None = None,
    k: int = 8,
    count_ratios: dict[str, tuple[float, ...]] | None = None,
) -> tuple[dict, float]:
    """The most probable goal that is consistent with its task type and, given a scene, possible
    in it (candidates weighed by their instance counts when `count_ratios` are given). Returns
    the fields and the goal's score under the field models."""
    if scene is not None and count_ratios:
        P = weigh_by_counts(P, scene, count_ratios)

    def present(n: int = 1):
        return lambda v: scene is None or scene.has(v, n)

    lg = lambda p: math.log(max(p, 1e-12))  # noqa: E731
    best, best_score = None, -math.inf
    for tt, p_tt in _ranked(P["task_type"], len(TASK_TYPES)):
        look, movable = tt == "look_at_obj_in_light", tt == "pick_and_place_with_movable_recep"
        n_obj = 2 if tt == "pick_two_obj_and_place" else 1
        objs = _ranked(P["object"], k, present(n_obj))
        parents = (
            [("", P["parent"].get("", 0.0))] if look else _ranked(P["parent"], k, lambda v: v != "" and present()(v))
        )
        mreceps = (
            _ranked(P["mrecep"], k, lambda v: v != "" and present()(v)) if movable else [("", P["mrecep"].get("", 0.0))]
        )
        toggles = (
            _ranked(P["toggle"], 3, lambda v: v != "" and present()(v)) if look else [("", P["toggle"].get("", 0.0))]
        )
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
                                best = {
                                    "task_type": tt,
                                    "object": o,
                                    "parent": pa,
                                    "mrecep": mr,
                                    "toggle": tg,
                                    "sliced": sl,
                                }
    if best is None:  # nothing the scene allows: the scene list is incomplete, so decode without it
        return joint_decode(P, None, k) if scene is not None else ({}, 0.0)
    return best, math.exp(best_score)


# The trained model ---------------------------------------------------------------------------


@dataclass
class LearnedParserModel:
    data_hash: str
    seed: int
    by_inputs: dict  # "goal" | "goal+steps" -> FieldModels
    vocabulary: frozenset  # words of the training goals, for the English-ness check
    count_ratios: dict = field(default_factory=dict)  # count_likelihood_ratios of the training scenes
    goal_encoder: GoalEncoder | None = None

    def models(self, with_steps: bool) -> FieldModels:
        return self.by_inputs["goal+steps" if with_steps else "goal"]

    def probabilities(self, goals: Sequence[str], steps: Sequence[Sequence[str]], with_steps: bool) -> list[dict]:
        """Each instruction's field distributions: the regression's, mixed with the goal
        encoder's where it has a share."""
        P = self.models(with_steps).probabilities(goals, steps)
        if self.goal_encoder is None:
            return P
        w = ENCODER_WEIGHT["finetuned" if self.goal_encoder.finetuned else "heads"][
            "goal+steps" if with_steps else "goal"
        ]
        if w <= 0:
            return P
        return [mix_geometric(e, p, w) for e, p in zip(self.goal_encoder.probabilities(goals), P)]

    def decode(self, P: dict, scene: SceneClasses | None) -> tuple[dict, float]:
        return joint_decode(P, scene, count_ratios=self.count_ratios)


def mix_geometric(a: dict, b: dict, w: float) -> dict:
    """Per field, the normalized weighted geometric mean of two distributions (weight w on a)."""
    out = {}
    for f in b:
        values = set(a.get(f, {})) | set(b[f])
        m = {
            v: math.exp(
                w * math.log(max(a.get(f, {}).get(v, 0.0), 1e-9)) + (1 - w) * math.log(max(b[f].get(v, 0.0), 1e-9))
            )
            for v in values
        }
        z = sum(m.values())
        out[f] = {v: x / z for v, x in m.items()}
    return out
