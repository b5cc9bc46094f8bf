"""FILM's deterministic navigation: fast marching (scikit-fmm) over the map's obstacle channel
to a goal region, and the discrete action that descends the distance field. The agent moves
on ALFRED's 0.25 m grid and turns by 90 degrees; the map has 5 cm cells. Unknown cells count as
free (optimism finds paths through unexplored space); cells where a move was blocked are
marked as obstacles, so the agent routes around what it bumped into, and cells it has stood on
are free whatever the depth says (a counter's overhang or a box's bounding volume can cover
floor the robot stands on)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import skfmm

from ...common.grid import GridFrame

STEP_M = 0.25
AGENT_RADIUS_M = 0.15  # obstacles are grown by this much before planning (bumps are marked as they happen)
ESCAPE_M = 1.0  # when boxed in by the map, obstacles this near are doubted (the agent got here)
HEADINGS = (0, 90, 180, 270)


def heading_vector(rotation: float) -> tuple[float, float]:
    r = math.radians(rotation)
    return math.sin(r), math.cos(r)


@dataclass
class Navigator:
    frame: GridFrame
    collisions: np.ndarray = field(default=None)  # cells marked blocked by failed moves
    radius_m: float = AGENT_RADIUS_M
    visited: np.ndarray = field(default=None)  # cells the agent has stood on

    def __post_init__(self) -> None:
        if self.collisions is None:
            self.collisions = np.zeros((self.frame.size, self.frame.size), dtype=bool)
        if self.visited is None:
            self.visited = np.zeros((self.frame.size, self.frame.size), dtype=bool)

    def note(self, x: float, z: float) -> None:
        """The agent is at (x, z): the cells within 0.15 m are free (squares of 7 cells, so
        the squares of two positions a step apart touch)."""
        r, c = self.frame.cell(x, z)
        if self.frame.inside(r, c):
            self.visited[max(0, r - 3) : r + 4, max(0, c - 3) : c + 4] = True

    def traversible(
        self,
        obstacle: np.ndarray,
        agent_xz: tuple[float, float],
        explored: np.ndarray | None = None,
        relax_m: float = 0.0,
    ) -> np.ndarray:
        """Free cells: not within the agent's radius of an obstacle, not bumped into, and, when
        `explored` is given, seen (unknown space is then not trusted: a bump costs a failure).
        Cells stood on are free; with relax_m, so are obstacles that near the agent."""
        grow = max(1, int(round(self.radius_m / self.frame.cell_m)))
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow + 1, 2 * grow + 1))
        r, c = self.frame.cell(*agent_xz)
        obstacle = obstacle > 0
        if relax_m > 0:
            k = int(round(relax_m / self.frame.cell_m))
            obstacle = obstacle.copy()
            obstacle[max(0, r - k) : r + k + 1, max(0, c - k) : c + k + 1] = False
        blocked = cv2.dilate(obstacle.astype(np.uint8), kernel) > 0
        if explored is not None:
            blocked |= ~explored
        k = 2  # the agent stands where it stands, whatever the dilation says; bumps still count
        blocked[max(0, r - k) : r + k + 1, max(0, c - k) : c + k + 1] = False
        blocked &= ~self.visited
        blocked |= self.collisions
        return ~blocked

    def boxed_in(self, trav: np.ndarray, agent_xz: tuple[float, float], min_cells: int = 400) -> bool:
        """The agent's free component is smaller than min_cells (1 m^2 at 5 cm cells)."""
        r, c = self.frame.cell(*agent_xz)
        if not self.frame.inside(r, c) or not trav[r, c]:
            return True
        _n, labels = cv2.connectedComponents(trav.astype(np.uint8), connectivity=8)
        return int((labels == labels[r, c]).sum()) < min_cells

    def distance_field(self, traversible: np.ndarray, goal: np.ndarray, speed: np.ndarray | None = None) -> np.ndarray:
        """Geodesic distance in metres from every traversible cell to the goal cells (inf where
        unreachable); with a speed field, travel time instead (metres at speed 1)."""
        goal = goal & traversible
        if not goal.any():
            return np.full(goal.shape, np.inf)
        if not (traversible & ~goal).any():  # everything free is goal: no front to march
            return np.where(goal, 0.0, np.inf)
        phi = np.ma.MaskedArray(np.where(goal, -1.0, 1.0), mask=~traversible)
        try:
            if speed is None:
                d = skfmm.distance(phi, dx=self.frame.cell_m)
            else:
                d = skfmm.travel_time(phi, np.ma.MaskedArray(speed, mask=~traversible), dx=self.frame.cell_m)
        except ValueError:  # goal and free space do not touch
            return np.where(goal, 0.0, np.inf)
        out = np.asarray(d.filled(np.inf), dtype=np.float64)
        out[goal] = 0.0
        return out

    def speed(self, obstacle: np.ndarray, clearance_m: float = 0.5, slowest: float = 0.3) -> np.ndarray:
        """A speed field that prefers the middle of the floor and the cells already stood on:
        full speed on visited cells and clearance_m or more from obstacles and bumps, down to
        `slowest` beside them. The path is then a little longer and bumps much rarer."""
        blocked = ((obstacle > 0) | self.collisions).astype(np.uint8)
        clear_m = cv2.distanceTransform(1 - blocked, cv2.DIST_L2, 5) * self.frame.cell_m
        speed = np.clip(slowest + (1 - slowest) * clear_m / clearance_m, slowest, 1.0)
        speed[self.visited & ~self.collisions] = 1.0
        return speed

    def record(self, before, action: str, obs) -> None:
        """What one action taught: a refused move marks the cells ahead, and where the agent
        ended up is free. `before` is the pose it acted from (None when unknown)."""
        if action == "MoveAhead" and not obs.success and before is not None:
            self.mark_blocked(before.x, before.z, before.rotation)
        self.note(obs.pose.x, obs.pose.z)

    def mark_blocked(self, x: float, z: float, rotation: float) -> None:
        """A MoveAhead from (x, z) failed: the cells just ahead are an obstacle."""
        hx, hz = heading_vector(rotation)
        for t in np.linspace(0.15, STEP_M, 4):
            r, c = self.frame.cell(x + hx * t, z + hz * t)
            if self.frame.inside(r, c):
                self.collisions[max(0, r - 1) : r + 2, max(0, c - 1) : c + 2] = True

    def segment_free(self, trav: np.ndarray, x: float, z: float, rotation: float) -> bool:
        hx, hz = heading_vector(rotation)
        for t in np.linspace(0.05, STEP_M, 6):
            r, c = self.frame.cell(x + hx * t, z + hz * t)
            if not self.frame.inside(r, c) or not trav[r, c]:
                return False
        return True

    def next_action(self, dist: np.ndarray, trav: np.ndarray, x: float, z: float, rotation: float) -> str | None:
        """The action that brings the agent closer along the field; None at the goal or when no
        move helps (a local minimum: the caller re-plans or gives up)."""
        r, c = self.frame.cell(x, z)
        here = dist[r, c] if self.frame.inside(r, c) else np.inf
        if here <= 0:
            return None
        best, best_h = here - 1e-6, None
        for h in HEADINGS:
            hx, hz = heading_vector(h)
            nr, nc = self.frame.cell(x + hx * STEP_M, z + hz * STEP_M)
            if not self.frame.inside(nr, nc) or not self.segment_free(trav, x, z, h):
                continue
            if dist[nr, nc] < best:
                best, best_h = dist[nr, nc], h
        if best_h is None:
            return None
        turn = (best_h - rotation) % 360
        return {0: "MoveAhead", 90: "RotateRight", 270: "RotateLeft", 180: "RotateRight"}[int(round(turn)) % 360]


def disk(shape: tuple[int, int], cells: np.ndarray, radius_cells: float) -> np.ndarray:
    """Cells within radius of any of the given (row, col) cells."""
    m = np.zeros(shape, dtype=np.uint8)
    for r, c in cells:
        m[int(r), int(c)] = 1
    if radius_cells <= 0:
        return m > 0
    d = cv2.distanceTransform((1 - m).astype(np.uint8), cv2.DIST_L2, 5)
    return d <= radius_cells
