"""Where the map's instance segmentation comes from: the seam a learned RGB segmenter for real
cameras would stand behind (none is wired in yet: camera frames carry no RGB). Today the only
source is the ground truth of the frame as observed; a perception model's errors
(sim/perception.py, `--perception noisy`) are already in that frame when it gets here."""

from __future__ import annotations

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
