"""The map's grid: world (x, z) metres to (row, col) cells and back, shared by the semantic
map (vision) and navigation (controller)."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class GridFrame:
    """The map's geometry: world (x, z) metres to (row, col) cells and back."""

    origin_x: float
    origin_z: float
    cell_m: float
    size: int

    def cell(self, x: float, z: float) -> tuple[int, int]:
        return int(math.floor((z - self.origin_z) / self.cell_m)), int(math.floor((x - self.origin_x) / self.cell_m))

    def world(self, r: float, c: float) -> tuple[float, float]:
        return self.origin_x + (c + 0.5) * self.cell_m, self.origin_z + (r + 0.5) * self.cell_m

    def inside(self, r: int, c: int) -> bool:
        return 0 <= r < self.size and 0 <= c < self.size
