"""What a semantic map is, without the torch that builds one: its size and cells, and the names
of its channels. The robot's controller reads maps through these alone (vision/client.py), so
a robot host imports no torch for them."""

from __future__ import annotations

from dataclasses import dataclass

OBSTACLE, EXPLORED = "obstacle", "explored"
CONFIRMED = "confirmed:"  # GetMap's channel "confirmed:<class>": SemanticMap.confirmed(<class>)


@dataclass(frozen=True)
class MapSpec:
    # M cells per side: 16 m at 5 cm, centred on the start pose. 12 m (FILM's 240) left objects
    # of 18 of 324 train trajectories (a living room's lamp, 6.6 m from the start) off the map
    size: int = 320
    cell_m: float = 0.05

    @property
    def extent_m(self) -> float:
        return self.size * self.cell_m
