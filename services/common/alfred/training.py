"""What every learned part trains on: the train split, less the floor plans held out.

The parser, the search prior, the simulator's receptacle priors and the domains all learn from
`<alfred_root>/json_2.1.0/train`. The floor-plan holdout protocol (`htnlift eval
--holdout-floorplans N --seed S`) leaves N of its floor plans out of all of them and runs the
episodes of those floor plans: scenes nothing was trained on, as the unseen splits are."""

from __future__ import annotations

import hashlib
import random
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from .loader import data_hash, find_trajectories, floor_plan_of, load_trajectory
from .records import Trajectory

TRAIN_SPLIT = Path("json_2.1.0") / "train"


@dataclass(frozen=True)
class TrainingSplit:
    directory: Path
    held_out: frozenset[str] = field(default_factory=frozenset)  # floor plans left out, e.g. "FloorPlan12"

    @staticmethod
    def of(alfred_root: Path | str, held_out=()) -> TrainingSplit:
        return TrainingSplit(Path(alfred_root) / TRAIN_SPLIT, frozenset(held_out))

    def trajectories(self) -> Iterator[Trajectory]:
        """Every trajectory of the split whose floor plan is not held out, in a stable order."""
        for path in find_trajectories(self.directory):
            if self.held_out and floor_plan_of(path) in self.held_out:
                continue  # not parsed: the holdout's 100 floor plans are most of train
            t = load_trajectory(path)
            if t.floor_plan not in self.held_out:
                yield t

    def key(self) -> str:
        """The cache key of anything learned from it: the data's hash, and which floor plans
        were left out."""
        key = data_hash(self.directory)[:16]
        if self.held_out:
            key += "-minus-" + hashlib.sha256(",".join(sorted(self.held_out)).encode()).hexdigest()[:8]
        return key


def floor_plans_to_hold_out(directory: Path, n: int, seed: int) -> tuple[str, ...]:
    """N of the split's floor plans, chosen by seed alone (the same N and seed, the same floor
    plans), sorted."""
    plans = sorted({floor_plan_of(p) for p in find_trajectories(directory)})
    if not 1 <= n < len(plans):
        raise ValueError(f"can hold out 1 to {len(plans) - 1} of the {len(plans)} floor plans, not {n}")
    random.Random(seed).shuffle(plans)
    return tuple(sorted(plans[:n]))
