"""The names of ALFRED's classes, learned from the train split's goal sentences: a phrase (one to
three words, lower case, plurals folded) names a class when, over the annotations whose goal
sentence holds it, that class is one its demonstration touched (a role of its goal, or what the
expert picked up from or acted on) in nearly all. "candle" names Candle; "salt shaker" names
nothing, since annotators say it of pepper shakers as often as of salt shakers. parse-eval reads with it which
roles a sentence names plainly, and makes sentences of role-class pairs train never paired."""

from __future__ import annotations

import random
import re
from collections import Counter, defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from ..common.alfred.ids import class_of

ROLES = ("object", "parent", "mrecep", "toggle")
MAX_WORDS = 3
MIN_COUNT = 5  # sentences a phrase must appear in to name anything
MIN_SHARE = 0.9  # of those, the share whose demonstration touched the class
# a name neither begins nor ends with these: "to a desk" is where a desk is, "desk" is the name
FUNCTION_WORDS = frozenset(
    "a an the to from on onto in into inside of with and by at it them is are put place move take "
    "pick up down set carry bring get grab then two both some one".split()
)


def words(sentence: str) -> list[str]:
    """The sentence's words, lower case, a plural's "s" dropped ("candles" is "candle")."""
    ws = re.findall(r"[a-z]+", sentence.lower())
    return [w[:-1] if len(w) > 2 and w.endswith("s") and not w.endswith("ss") else w for w in ws]


def _spans(ws: Sequence[str]) -> Iterable[tuple[int, int, str]]:
    for k in range(1, MAX_WORDS + 1):
        for i in range(len(ws) - k + 1):
            yield i, i + k, " ".join(ws[i : i + k])


@dataclass(frozen=True)
class Lexicon:
    names: dict[str, str]  # phrase -> the class it names
    counts: dict[str, int]  # phrase -> sentences it appeared in

    def named(self, sentence: str) -> set[str]:
        """The classes the sentence names plainly."""
        return {self.names[g] for _, _, g in _spans(words(sentence)) if g in self.names}

    def spans_of(self, ws: Sequence[str], cls: str) -> list[tuple[int, int]]:
        """The longest phrases of ws naming cls, none inside another: (start, end) word indices."""
        found = sorted(((i, j) for i, j, g in _spans(ws) if self.names.get(g) == cls), key=lambda s: s[0] - s[1])
        kept: list[tuple[int, int]] = []
        for i, j in found:
            if all(j <= a or i >= b for a, b in kept):
                kept.append((i, j))
        return sorted(kept)

    def name_of(self, cls: str) -> str:
        """The phrase most often used for cls ("" when none names it)."""
        phrases = [g for g, c in self.names.items() if c == cls]
        return max(phrases, key=lambda g: (self.counts[g], -len(g), g)) if phrases else ""


def touched_classes(traj) -> set[str]:
    """The classes a demonstration's goal names and its expert's plan acts on or at (where it
    picks up from as well as where it puts down): what its goal sentence may name."""
    labels = {getattr(traj.pddl_params, f"{r}_target", "") for r in ("object", "parent", "mrecep", "toggle")}
    acted = set()
    for step in traj.high_pddl:
        pa = step.planner_action if isinstance(step.planner_action, dict) else {}
        for key in ("objectId", "receptacleObjectId"):
            if isinstance(pa.get(key), str):
                acted.add(class_of(pa[key]))
        for key in ("coordinateObjectId", "coordinateReceptacleObjectId"):  # [class, box]: sources too
            if isinstance(pa.get(key), list) and pa[key] and isinstance(pa[key][0], str):
                acted.add(pa[key][0])
    return {c for c in labels | acted if c}


def learn_lexicon(goals: Sequence[str], touched: Sequence[set[str]]) -> Lexicon:
    """The lexicon of these goal sentences and, for each, the classes its demonstration touched
    (touched_classes)."""
    seen: Counter[str] = Counter()
    with_class: dict[str, Counter[str]] = defaultdict(Counter)
    for goal, classes in zip(goals, touched):
        for g in {g for _, _, g in _spans(words(goal))}:
            seen[g] += 1
            with_class[g].update(classes)
    names = {}
    for g, n in seen.items():
        ws = g.split()
        if ws[0] in FUNCTION_WORDS or ws[-1] in FUNCTION_WORDS:
            continue
        if n >= MIN_COUNT and with_class[g]:
            (cls, k), *rest = with_class[g].most_common(2)
            # one class only: "two clock" goes with alarm clocks and the desks they go to alike
            if k / n >= MIN_SHARE and not (rest and rest[0][1] / n >= MIN_SHARE):
                names[g] = cls
    # a name is the fewest words that name the class: "put the apple" names Apple only by "apple"
    names = {g: c for g, c in names.items() if not any(names.get(sub) == c for sub in _sub_phrases(g))}
    return Lexicon(names, {g: seen[g] for g in names})


def _sub_phrases(g: str) -> list[str]:
    ws = g.split()
    return [" ".join(ws[i:j]) for i in range(len(ws)) for j in range(i + 1, len(ws) + 1) if j - i < len(ws)]


def never_paired_sentences(
    goals: Sequence[str],
    labels: Sequence[dict],
    lexicon: Lexicon,
    accepts,
    n: int,
    seed: int = 0,
) -> list[tuple[str, dict]]:
    """n (sentence, goal fields) of pick-and-place goals whose (object, parent) pair no training
    goal has, in any task type: train's own pick-and-place sentences with their object's and
    parent's names swapped for a pair's. `accepts(parent, object)` is the ontology's rule. A
    parser that learned which classes go together, not which words name which role, fails them."""
    patterns = []
    for goal, lab in zip(goals, labels):
        if lab.get("task_type") != "pick_and_place_simple":
            continue
        ws = words(goal)
        o, p = lexicon.spans_of(ws, lab["object"]), lexicon.spans_of(ws, lab["parent"])
        if len(o) == 1 and len(p) == 1 and (o[0][1] <= p[0][0] or p[0][1] <= o[0][0]):
            patterns.append((ws, o[0], p[0]))
    paired = {(lab.get("object"), lab.get("parent")) for lab in labels}
    objects = sorted({lab["object"] for lab in labels if lab.get("object")})
    parents = sorted({lab["parent"] for lab in labels if lab.get("parent")})
    pairs = [
        (o, p)
        for o in objects
        for p in parents
        if (o, p) not in paired and accepts(p, o) and lexicon.name_of(o) and lexicon.name_of(p)
    ]
    if not patterns or not pairs:
        raise ValueError("no pick-and-place sentence names its object and parent plainly, or no pair is unseen")
    rng = random.Random(seed)
    rng.shuffle(pairs)
    out = []
    for k in range(n):
        o, p = pairs[k % len(pairs)]
        ws, (oi, oj), (pi, pj) = rng.choice(patterns)
        slots = sorted([(oi, oj, lexicon.name_of(o)), (pi, pj, lexicon.name_of(p))])
        text, at = [], 0
        for i, j, name in slots:
            text += list(ws[at:i]) + [name]
            at = j
        text += list(ws[at:])
        truth = {"task_type": "pick_and_place_simple", "object": o, "parent": p, "mrecep": "", "toggle": ""}
        out.append((" ".join(text).capitalize() + ".", dict(truth, sliced=False)))
    return out
