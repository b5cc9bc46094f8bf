"""Exploration for mapping. `random`: the dissertation's first steps of random moves. `frontier`:
look around, then repeatedly go to the nearest reachable frontier (explored free cells beside
unexplored ones) by fast marching and look around there. Both act through the agent interface
and feed every frame to a map (`MapView`), so they run the same against the in-process map or
the vision service."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import cv2
import numpy as np

from ...common.grid import GridFrame
from .navigation import ESCAPE_M, Navigator, disk

EXPLORATIONS = ("random", "frontier")
SCAN_HORIZON = 30.0  # look down this much while exploring: tables and counters in view
NEAR_HORIZON = 60.0  # and at first this much: the floor around the agent, so it can move on seen floor
MIN_FRONTIER_M = 0.75  # frontiers nearer than this are already seen from here
MIN_FRONTIER_CELLS = 8  # smaller frontier fragments are noise
CLOSE_LOOK_M = 1.5  # floor farther than this from the path was only seen from afar
EXPLORE_RADIUS_M = 0.3  # keep well clear of furniture: a bump is a failure, and frontiers need no closeness


class MapView(Protocol):
    frame: GridFrame

    def update(self, obs) -> None: ...

    def layers(self) -> tuple[np.ndarray, np.ndarray]:
        """(obstacle, explored) as boolean M x M arrays."""
        ...


@dataclass
class ExplorationTrace:
    steps: int = 0
    coverage: list[tuple[int, float]] = field(default_factory=list)  # (step, share of the measure)
    positions: list[tuple[float, float]] = field(default_factory=list)


def _act(agent, view: MapView, action: str, trace: ExplorationTrace, nav: Navigator | None = None):
    before = agent.last.pose
    obs = agent.act(action)
    view.update(obs)
    trace.steps += 1
    trace.positions.append((obs.pose.x, obs.pose.z))
    if nav is not None:
        nav.record(before, action, obs)
    return obs


def _to_horizon(agent, view, trace, horizon: float, budget: int) -> None:
    while budget - trace.steps > 0 and abs(agent.last.pose.horizon - horizon) > 1e-3:
        obs = _act(agent, view, "LookDown" if agent.last.pose.horizon < horizon else "LookUp", trace)
        if not obs.success:
            return


def explore_random(
    agent, view: MapView, budget: int, seed: int = 0, on_step: Callable[[ExplorationTrace], None] | None = None
) -> ExplorationTrace:
    rng = np.random.default_rng(seed)
    trace = ExplorationTrace()
    view.update(agent.last)
    _to_horizon(agent, view, trace, SCAN_HORIZON, budget)
    while trace.steps < budget:
        action = rng.choice(["MoveAhead", "RotateLeft", "RotateRight"], p=[0.6, 0.2, 0.2])
        _act(agent, view, str(action), trace)
        if on_step:
            on_step(trace)
    return trace


def frontier_cells(obstacle: np.ndarray, explored: np.ndarray) -> np.ndarray:
    free = explored & ~obstacle
    unknown = ~explored
    near_unknown = cv2.dilate(unknown.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    return free & near_unknown


def _goto_region(
    agent,
    view: MapView,
    nav: Navigator,
    goal: np.ndarray,
    trace: ExplorationTrace,
    budget: int,
    on_step,
    relax_m: float = 0.0,
    max_moves: int = 40,
    max_bumps: int = 3,
) -> None:
    """Descend the distance field to the goal region, re-planning after a bump."""

    def field():
        obstacle, explored = view.layers()
        pose = agent.last.pose
        trav = nav.traversible(obstacle, (pose.x, pose.z), explored, relax_m)
        return trav, nav.distance_field(trav, goal)

    trav, dist = field()
    moved = bumps = 0
    while trace.steps < budget and moved < max_moves and bumps < max_bumps:
        pose = agent.last.pose
        action = nav.next_action(dist, trav, pose.x, pose.z, pose.rotation)
        if action is None:
            return
        obs = _act(agent, view, action, trace, nav)
        moved += 1
        if on_step:
            on_step(trace)
        if action == "MoveAhead" and not obs.success:
            bumps += 1
            trav, dist = field()


def _nearest(
    nav: Navigator, trav: np.ndarray, here_cell: tuple[int, int], targets: np.ndarray, min_m: float
) -> tuple[int, int] | None:
    here = np.zeros_like(trav)
    here[here_cell] = True
    from_agent = nav.distance_field(trav, here)
    cand = np.where(targets & (from_agent >= min_m), from_agent, np.inf)
    if not np.isfinite(cand).any():
        return None
    r, c = np.unravel_index(np.argmin(cand), cand.shape)
    return int(r), int(c)


def _components(mask: np.ndarray, min_cells: int) -> np.ndarray:
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    keep = np.zeros_like(mask)
    for k in range(1, n):
        if stats[k, cv2.CC_STAT_AREA] >= min_cells:
            keep |= labels == k
    return keep


def explore_frontier(
    agent, view: MapView, budget: int, seed: int = 0, on_step: Callable[[ExplorationTrace], None] | None = None
) -> ExplorationTrace:
    """Two phases. Frontiers: go to the nearest reachable edge of the seen floor and look
    around, until none is left. Close looks: the explored channel counts floor seen from 5 m
    away, where a cup is a few pixels or hidden behind a counter's edge, so then go to the
    nearest seen floor farther than CLOSE_LOOK_M from everywhere the agent has been and look
    around there, until the floor is covered or the budget is spent."""
    trace = ExplorationTrace()
    wide = Navigator(view.frame, radius_m=EXPLORE_RADIUS_M)
    narrow = Navigator(view.frame, collisions=wide.collisions, visited=wide.visited)  # narrow passages
    wide.note(agent.last.pose.x, agent.last.pose.z)
    view.update(agent.last)

    def scan() -> None:
        for _ in range(4):
            if trace.steps >= budget:
                return
            _act(agent, view, "RotateRight", trace, wide)
            if on_step:
                on_step(trace)

    _to_horizon(agent, view, trace, NEAR_HORIZON, budget)
    scan()
    _to_horizon(agent, view, trace, SCAN_HORIZON, budget)
    scan()
    scanned: list[tuple[int, int]] = []

    escapes = 0

    def pick(target_of) -> tuple[Navigator, float, np.ndarray, tuple[int, int]] | None:
        nonlocal escapes
        obstacle, explored = view.layers()
        pose = agent.last.pose
        here = view.frame.cell(pose.x, pose.z)
        tries = [(wide, 0.0), (narrow, 0.0)]
        if escapes < 2 and narrow.boxed_in(narrow.traversible(obstacle, (pose.x, pose.z), explored), (pose.x, pose.z)):
            tries.append((narrow, ESCAPE_M))  # the map walls the agent in where it stands: doubt it
        for nav, relax in tries:
            trav = nav.traversible(obstacle, (pose.x, pose.z), explored, relax)
            targets = target_of(obstacle, explored) & trav
            for r, c in scanned:  # do not go back to where a scan has been done
                targets[max(0, r - 10) : r + 11, max(0, c - 10) : c + 11] = False
            targets = _components(targets, MIN_FRONTIER_CELLS)
            best = _nearest(nav, trav, here, targets, MIN_FRONTIER_M)
            if best is not None:
                escapes += relax > 0
                return nav, relax, trav, best
        return None

    def far_from_path(obstacle, explored):
        xz = trace.positions or [(agent.last.pose.x, agent.last.pose.z)]
        been = np.unique(np.array([view.frame.cell(x, z) for x, z in xz]), axis=0)  # scans repeat a cell
        near = disk(explored.shape, been[[view.frame.inside(r, c) for r, c in been]], CLOSE_LOOK_M / view.frame.cell_m)
        return explored & ~obstacle & ~near

    for target_of in (frontier_cells, far_from_path):
        while trace.steps < budget:
            chosen = pick(target_of)
            if chosen is None:
                break
            nav, relax, trav, (tr, tc) = chosen
            goal = np.zeros(trav.shape, dtype=bool)
            goal[max(0, tr - 6) : tr + 7, max(0, tc - 6) : tc + 7] = True  # within 0.3 m of the target
            _goto_region(agent, view, nav, goal, trace, budget, on_step, relax)
            scanned.append(view.frame.cell(agent.last.pose.x, agent.last.pose.z))
            scanned.append((tr, tc))
            scan()
    return trace


def explore(kind: str, agent, view: MapView, budget: int, seed: int = 0, on_step=None) -> ExplorationTrace:
    if kind == "random":
        return explore_random(agent, view, budget, seed, on_step)
    if kind == "frontier":
        return explore_frontier(agent, view, budget, seed, on_step)
    raise ValueError(f"unknown exploration {kind!r}; explorations are {', '.join(EXPLORATIONS)}")
