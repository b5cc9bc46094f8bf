"""What the robot's perception makes of a rendered frame, before anything else sees it.

`gt` passes the simulator's depth and instance segmentation through. `noisy` models a learned
instance segmenter and a monocular depth estimator, the way FILM's agent sees ALFRED: what it
gets wrong is drawn per frame, from a generator seeded by the perception's seed and the step, so
an episode stays a function of its inputs. The robot's interactions still point at a pixel, and
the world resolves the pixel to whatever is really there: a confused class or a dilated mask
sends the action to the wrong object, as it would on a robot.

Every figure below is an assumption unless its comment names a source; docs/perception.md
lists them and the command that measures what they do to episodes."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from ..common.alfred.confusable import alike
from ..common.camera import depth_wire_unit

PERCEPTIONS = ("gt", "noisy")
SPLIT_ID_OFFSET = 1 << 20  # ids of the second halves of split instances: clear of the scene's ids


@dataclass(frozen=True)
class NoisyPerception:
    # detection: recall = max_recall * (1 - exp(-pixels / size_px)); small things are missed most
    max_recall: float = 0.95  # large, unoccluded instances (assumption)
    size_px: float = 80.0  # an instance of 80 pixels in a 300x300 frame is found 60% of the time (assumption)
    confusion: float = 0.10  # a found instance of a alike class (common/alfred/confusable.py) is labelled as another
    merge: float = 0.03  # a found instance is labelled as the instance it touches (assumption)
    split: float = 0.03  # a found instance becomes two, its mask halved across its longer side (assumption)
    boundary_px: int = 2  # each mask is eroded or dilated by up to this many pixels (assumption)
    # depth: sigma = depth_sigma_m + depth_sigma_per_m * d; missing = missing_depth + missing_per_m * d
    depth_sigma_m: float = 0.02
    depth_sigma_per_m: float = 0.04  # monocular estimates err by a few percent of the range (assumption)
    missing_depth: float = 0.01  # share of pixels with no depth at all (assumption)
    missing_per_m: float = 0.01
    seed: int = 0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("seed", "boundary_px"):
                if not 0 <= v <= (1 << 31 if f.name == "seed" else 8):
                    raise ValueError(f"perception {f.name}={v} is out of range")
            elif not (math.isfinite(v) and 0.0 <= v <= (1e4 if f.name == "size_px" else 1.0)):
                raise ValueError(f"perception {f.name}={v} is out of range")

    @classmethod
    def overridable(cls) -> tuple[str, ...]:
        """The fields an override may replace: all but the seed, which the command's --seed sets."""
        return tuple(f.name for f in fields(cls) if f.name != "seed")

    def with_overrides(self, text: str) -> NoisyPerception:
        """ "max_recall=0.9,confusion=0.05" -> this perception with those fields replaced. An unknown
        name, a name given twice or a value that is not a number is a ValueError naming the valid
        fields; a value out of its range is refused by __post_init__."""
        valid = self.overridable()
        types = {f.name: f.type for f in fields(self)}
        changes: dict[str, float | int] = {}
        for part in filter(None, (p.strip() for p in (text or "").split(","))):
            key, eq, value = (x.strip() for x in part.partition("="))
            if key not in valid:
                raise ValueError(f"unknown perception parameter {key!r}; the parameters are {', '.join(valid)}")
            if not eq:
                raise ValueError(f"perception parameter {key} needs a value: {key}=<number>")
            if key in changes:
                raise ValueError(f"perception parameter {key} is given twice")
            whole = types[key] in (int, "int")
            try:
                changes[key] = int(value) if whole else float(value)
            except ValueError:
                kind = "a whole number" if whole else "a number"
                raise ValueError(
                    f"perception parameter {key} needs {kind}, got {value!r}; the parameters are {', '.join(valid)}"
                ) from None
        return replace(self, **changes)

    @property
    def depth_unit_m(self) -> float:
        """The unit its depth is sent in: half its smallest error (2 cm by default: 1 cm)."""
        return depth_wire_unit(self.depth_sigma_m)

    def recall(self, pixels: int) -> float:
        return self.max_recall * (1.0 - math.exp(-pixels / self.size_px)) if self.size_px > 0 else self.max_recall

    def sense(self, step: int, depth: np.ndarray, instance_ids: np.ndarray, classes: dict[int, str]):
        """(depth, instance ids, id -> class) as the robot's networks would give them."""
        rng = np.random.default_rng([self.seed, step])
        ids = self._segment(rng, instance_ids, classes)
        out_classes = {}
        for inst in np.unique(ids):
            inst = int(inst)
            if inst == 0:
                continue
            base = inst - SPLIT_ID_OFFSET if inst >= SPLIT_ID_OFFSET else inst
            out_classes[inst] = classes[base]
        for inst, cls in sorted(out_classes.items()):
            others = sorted(alike(cls))
            if others and rng.random() < self.confusion:
                out_classes[inst] = others[int(rng.integers(len(others)))]
        return self._depth(rng, depth), ids, out_classes

    def _segment(self, rng, instance_ids: np.ndarray, classes: dict[int, str]) -> np.ndarray:
        import cv2  # here, not at the top: the CLI reads PERCEPTIONS without loading OpenCV

        ids = np.zeros_like(instance_ids)
        present = [int(i) for i in np.unique(instance_ids) if i != 0 and int(i) in classes]
        kernel = np.ones((3, 3), np.uint8)
        merged_into: dict[int, int] = {}
        for inst in present:
            mask = instance_ids == inst
            n = int(mask.sum())
            if rng.random() >= self.recall(n):
                continue  # missed
            k = int(rng.integers(-self.boundary_px, self.boundary_px + 1)) if self.boundary_px else 0
            if k:
                m8 = mask.astype(np.uint8)
                grown = cv2.dilate(m8, kernel, iterations=k) if k > 0 else cv2.erode(m8, kernel, iterations=-k)
                mask = grown.astype(bool) if grown.any() else mask
            label = inst
            u = rng.random()
            if u < self.merge:
                ring = cv2.dilate(mask.astype(np.uint8), kernel).astype(bool) & ~mask
                touching = sorted(int(t) for t in np.unique(instance_ids[ring]) if t != 0 and int(t) in classes)
                if touching:
                    other = touching[int(rng.integers(len(touching)))]
                    label = merged_into.get(other, other)  # two merged into each other are one, not a swap
                    merged_into[inst] = label
            ids[mask] = label  # a dilated mask covers the rim of its neighbours
            if label == inst and self.merge <= u < self.merge + self.split and n >= 2:
                rr, cc = np.nonzero(mask)
                if np.ptp(cc) >= np.ptp(rr):
                    half = mask & (np.arange(mask.shape[1])[None, :] > np.median(cc))
                else:
                    half = mask & (np.arange(mask.shape[0])[:, None] > np.median(rr))
                ids[half & (ids == inst)] = inst + SPLIT_ID_OFFSET
        return ids

    def _depth(self, rng, depth: np.ndarray) -> np.ndarray:
        d = depth.astype(np.float32, copy=True)
        sigma = self.depth_sigma_m + self.depth_sigma_per_m * d
        d += (rng.standard_normal(d.shape).astype(np.float32) * sigma).astype(np.float32)
        missing = rng.random(d.shape) < (self.missing_depth + self.missing_per_m * d)
        d[missing] = 0.0  # no return: the map and the targeting skip it
        return np.maximum(d, 0.0)


def perception_of(name: str, seed: int = 0) -> NoisyPerception | None:
    """The perception by name: None for the ground truth, the documented default noise for noisy."""
    if name == "gt":
        return None
    if name == "noisy":
        return NoisyPerception(seed=seed)
    raise ValueError(f"unknown perception {name!r}; perceptions are {', '.join(PERCEPTIONS)}")


def perception_with(name: str, overrides: str = "", seed: int = 0) -> NoisyPerception | None:
    """The perception by name with some of its parameters replaced ("max_recall=0.9,confusion=0.05",
    NoisyPerception.with_overrides). Only the noisy perception has parameters: overrides of gt are
    a ValueError."""
    base = perception_of(name, seed)
    if not (overrides or "").strip():
        return base
    if base is None:
        raise ValueError(f"perception {name} has no parameters to override; overrides are of the noisy perception")
    return base.with_overrides(overrides)
