"""The contrastive method encoder's training data (dissertation 2.3, equations 2.5-2.6): positive
pairs made from the demonstrations themselves, never from task-type labels, and batches whose
in-batch negatives are no one's positive.

Positives (`ContrastiveOptions.positives`):
- `variations`: a method's sentence in one of the dissertation's variations and the same
  method's `relevant` sentence (one demonstration, read two ways), so a long `full` sentence
  lands where the steps that matter put it;
- `annotators`: the methods that different annotators' goal sentences give one demonstration
  (the same steps under other names and arguments);
- `both`: the two.

A pair's key is the demonstration's `relevant` sentence: two pairs with one key are each other's
positives, so a batch holds one pair per key (batches sample keys uniformly, which also gives
a rare kind of demonstration its share of the steps)."""

from __future__ import annotations

import hashlib
import json
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from .construct import HierarchicalMethod
from .sentences import sentence

POSITIVES = ("variations", "annotators", "both")
MAX_STEPS = 100_000  # a bound on a run asked for by mistake (300 take minutes here)
ANCHOR_VARIATIONS = ("full", "no_arguments", "no_subtasks", "neither", "structure", "relevant")


@dataclass(frozen=True)
class ContrastiveOptions:
    """How the encoder is trained; every field is part of its cache key."""

    positives: str = "both"
    temperature: float = 0.05  # InfoNCE's tau (the seed's SFR used 0.02)
    steps: int = 300  # optimizer steps (a batch each)
    batch_size: int = 32
    learning_rate: float = 3e-5
    max_tokens: int = 128  # a sentence's word pieces kept (a `full` sentence runs to ~200)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.positives not in POSITIVES:
            raise ValueError(f"unknown positives {self.positives!r}; positives are {', '.join(POSITIVES)}")
        if not 0 < self.temperature <= 1:
            raise ValueError(f"temperature {self.temperature} is outside (0, 1]")
        if not 1 <= self.steps <= MAX_STEPS:
            raise ValueError(f"steps {self.steps} is outside 1..{MAX_STEPS}")
        if not 2 <= self.batch_size <= 1024 or not 8 <= self.max_tokens <= 512:
            raise ValueError("batch_size must be 2..1024 and max_tokens 8..512")

    def key(self) -> str:
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:12]


@dataclass(frozen=True)
class Pair:
    anchor: str
    positive: str
    key: str  # pairs sharing a key are each other's positives: never negatives in one batch


def _text(s: str) -> str:
    return s.replace("_", " ")  # as the MiniLM rows embed them: word pieces, not one token


def positive_pairs(methods: Sequence[HierarchicalMethod], positives: str = "both") -> list[Pair]:
    """Every positive pair the demonstrations give (deduplicated, in a stable order)."""
    if positives not in POSITIVES:
        raise ValueError(f"unknown positives {positives!r}; positives are {', '.join(POSITIVES)}")
    relevant = [_text(sentence(m, "relevant")) for m in methods]
    out: dict[tuple[str, str], str] = {}
    if positives in ("variations", "both"):
        for m, rel in zip(methods, relevant):
            for v in ANCHOR_VARIATIONS[:-1]:
                out.setdefault((_text(sentence(m, v)), rel), rel)
    if positives in ("annotators", "both"):
        by_demo: dict[str, list[int]] = defaultdict(list)
        for i, m in enumerate(methods):
            by_demo[m.trajectory].append(i)
        for idx in by_demo.values():
            for a in idx:
                for b in idx:
                    if a != b:
                        out.setdefault(
                            (_text(sentence(methods[a], "full")), _text(sentence(methods[b], "full"))), relevant[a]
                        )
    return [Pair(a, p, k) for (a, p), k in sorted(out.items())]


def batches(pairs: Sequence[Pair], steps: int, batch_size: int, seed: int = 0) -> list[list[Pair]]:
    """`steps` batches, each of up to batch_size pairs with distinct keys: keys drawn uniformly
    without replacement, then one of each key's pairs at random."""
    if not pairs:
        raise ValueError("no positive pairs: the demonstrations gave none")
    by_key: dict[str, list[Pair]] = defaultdict(list)
    for p in pairs:
        by_key[p.key].append(p)
    keys = sorted(by_key)
    size = min(batch_size, len(keys))
    if size < 2:
        raise ValueError("every pair has one key: in-batch negatives need at least two kinds of demonstration")
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        chosen = rng.choice(len(keys), size=size, replace=False)
        out.append([by_key[keys[k]][int(rng.integers(len(by_key[keys[k]])))] for k in chosen])
    return out


def pairs_digest(pairs: Sequence[Pair]) -> str:
    """The training data's hash: with the options, the trained encoder's cache key."""
    h = hashlib.sha256()
    for p in pairs:
        h.update(f"{p.anchor}\x1f{p.positive}\x1f{p.key}\x1e".encode())
    return h.hexdigest()[:16]


def contrastive_encoder(
    methods: Sequence[HierarchicalMethod], cache_dir, opts: ContrastiveOptions, progress: bool = True
):
    """The method encoder trained on methods' pairs (from the cache when trained before on the
    same pairs with the same options): (texts -> vectors, where the model is)."""
    from ..llm.client import trained_method_encoder

    pairs = positive_pairs(methods, opts.positives)
    digest = f"{pairs_digest(pairs)}-{opts.key()}"

    def make_batches():
        return [[(p.anchor, p.positive) for p in b] for b in batches(pairs, opts.steps, opts.batch_size, opts.seed)]

    return trained_method_encoder(
        cache_dir, digest, make_batches, opts.temperature, opts.learning_rate, opts.max_tokens, opts.seed, progress
    )
