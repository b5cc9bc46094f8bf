"""Where instance segmentation comes from: the simulator's ground truth, optionally through a
noise model (instances missed, merged into a neighbour, or given a wrong class, each at its own
rate, drawn per frame as a detector errs). A learned segmenter for real cameras would stand
behind the same interface; none is wired in yet (camera frames carry no RGB)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


class Segmenter(Protocol):
    def segment(
        self, rgb: np.ndarray | None, instance_ids: np.ndarray | None, classes: dict[int, str]
    ) -> tuple[np.ndarray, dict[int, str]]:
        """(instance ids, id -> class) of a frame. Ground-truth sources read the given ids;
        model sources read the RGB image."""
        ...


class GroundTruth:
    def segment(self, rgb, instance_ids, classes):
        if instance_ids is None:
            raise ValueError("ground-truth segmentation needs the simulator's instance ids")
        return instance_ids, classes


@dataclass
class NoiseModel:
    miss: float = 0.0  # an instance is not detected
    merge: float = 0.0  # an instance is labelled as a touching one
    misclassify: float = 0.0  # an instance gets a wrong class
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("miss", "merge", "misclassify"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"noise rate {name}={v} is outside [0, 1]")
        self._rng = np.random.default_rng(self.seed)

    @classmethod
    def parse(cls, text: str, seed: int = 0) -> NoiseModel:
        """ "miss=0.1,misclassify=0.05" -> NoiseModel."""
        kw = {}
        for part in filter(None, (p.strip() for p in (text or "").split(","))):
            key, _, value = part.partition("=")
            if key not in ("miss", "merge", "misclassify"):
                raise ValueError(f"unknown noise {key!r}; noises are miss, merge, misclassify")
            try:
                kw[key] = float(value)
            except ValueError:
                raise ValueError(f"noise {key} needs a number, got {value!r}") from None
        return cls(seed=seed, **kw)

    @property
    def active(self) -> bool:
        return self.miss > 0 or self.merge > 0 or self.misclassify > 0

    def apply(
        self, instance_ids: np.ndarray, classes: dict[int, str], vocabulary: list[str]
    ) -> tuple[np.ndarray, dict[int, str]]:
        ids = instance_ids.copy()
        out = dict(classes)
        present = [i for i in np.unique(ids) if i != 0 and i in classes]
        for inst in present:
            u = self._rng.random()
            if u < self.miss:
                ids[ids == inst] = 0
                out.pop(inst, None)
            elif u < self.miss + self.merge:
                mask = ids == inst
                ring = np.zeros_like(mask)
                ring[1:] |= mask[:-1]
                ring[:-1] |= mask[1:]
                ring[:, 1:] |= mask[:, :-1]
                ring[:, :-1] |= mask[:, 1:]
                neighbours = [n for n in np.unique(ids[ring & ~mask]) if n not in (0, inst) and n in out]
                if neighbours:
                    ids[mask] = neighbours[0]
                    out.pop(inst, None)
            elif u < self.miss + self.merge + self.misclassify:
                others = [c for c in vocabulary if c != classes[inst]]
                out[inst] = others[int(self._rng.integers(len(others)))]
        return ids, out


class Noisy:
    def __init__(self, noise: NoiseModel, vocabulary: list[str]) -> None:
        self.noise, self.vocabulary = noise, list(vocabulary)

    def segment(self, rgb, instance_ids, classes):
        return self.noise.apply(instance_ids, classes, self.vocabulary)
