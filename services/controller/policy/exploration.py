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

from .navigation import GridFrame, Navigator

EXPLORATIONS = ("random", "frontier")
SCAN_HORIZON = 30.0          # look down this much while exploring: tables and counters in view
NEAR_HORIZON = 60.0          # and at first this much: the floor around the agent, so it can move on seen floor
MIN_FRONTIER_M = 0.75        # frontiers nearer than this are already seen from here
MIN_FRONTIER_CELLS = 8       # smaller frontier fragments are noise
EXPLORE_RADIUS_M = 0.3       # keep well clear of furniture: a bump is a failure, and frontiers need no closeness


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
    if nav is not None and action == "MoveAhead" and not obs.success:
        nav.mark_blocked(before.x, before.z, before.rotation)
    return obs


def _to_horizon(agent, view, trace, horizon: float, budget: int) -> None:
    while budget - trace.steps > 0 and abs(agent.last.pose.horizon - horizon) > 1e-3:
        obs = _act(agent, view, "LookDown" if agent.last.pose.horizon < horizon else "LookUp", trace)
        if not obs.success:
            return


def explore_random(agent, view: MapView, budget: int, seed: int = 0,
                   on_step: Callable[[ExplorationTrace], None] | None = None) -> ExplorationTrace:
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


def explore_frontier(agent, view: MapView, budget: int, seed: int = 0,
                     on_step: Callable[[ExplorationTrace], None] | None = None) -> ExplorationTrace:
    trace = ExplorationTrace()
    nav = Navigator(view.frame, radius_m=EXPLORE_RADIUS_M)
    view.update(agent.last)

    def scan() -> None:
        for _ in range(4):
            if trace.steps >= budget:
                return
            _act(agent, view, "RotateRight", trace, nav)
            if on_step:
                on_step(trace)
    _to_horizon(agent, view, trace, NEAR_HORIZON, budget)
    scan()
    _to_horizon(agent, view, trace, SCAN_HORIZON, budget)
    scan()
    visited: list[tuple[int, int]] = []
    while trace.steps < budget:
        obstacle, explored = view.layers()
        pose = agent.last.pose
        trav = nav.traversible(obstacle, (pose.x, pose.z), explored)
        front = frontier_cells(obstacle, explored) & trav
        n, labels, stats, _ = cv2.connectedComponentsWithStats(front.astype(np.uint8), connectivity=8)
        keep = np.zeros_like(front)
        for k in range(1, n):
            if stats[k, cv2.CC_STAT_AREA] >= MIN_FRONTIER_CELLS:
                keep |= labels == k
        for r, c in visited:  # do not go back to where a scan has been done
            keep[max(0, r - 10):r + 11, max(0, c - 10):c + 11] = False
        if not keep.any():
            break
        here = np.zeros_like(front)
        r0, c0 = view.frame.cell(pose.x, pose.z)
        here[r0, c0] = True
        from_agent = nav.distance_field(trav, here)
        cand = np.where(keep & (from_agent >= MIN_FRONTIER_M), from_agent, np.inf)
        if not np.isfinite(cand).any():
            break
        tr, tc = np.unravel_index(np.argmin(cand), cand.shape)
        goal = np.zeros_like(front)
        goal[max(0, tr - 6):tr + 7, max(0, tc - 6):tc + 7] = True  # within 0.3 m of the frontier
        dist = nav.distance_field(trav, goal)
        moved = 0
        while trace.steps < budget and moved < 40:
            pose = agent.last.pose
            action = nav.next_action(dist, trav, pose.x, pose.z, pose.rotation)
            if action is None:
                break
            obs = _act(agent, view, action, trace, nav)
            moved += 1
            if on_step:
                on_step(trace)
            if action == "MoveAhead" and not obs.success:
                obstacle, explored = view.layers()
                trav = nav.traversible(obstacle, (obs.pose.x, obs.pose.z), explored)
                dist = nav.distance_field(trav, goal)
        visited.append(view.frame.cell(agent.last.pose.x, agent.last.pose.z))
        visited.append((int(tr), int(tc)))
        scan()
    return trace


def explore(kind: str, agent, view: MapView, budget: int, seed: int = 0, on_step=None) -> ExplorationTrace:
    if kind == "random":
        return explore_random(agent, view, budget, seed, on_step)
    if kind == "frontier":
        return explore_frontier(agent, view, budget, seed, on_step)
    raise ValueError(f"unknown exploration {kind!r}; explorations are {', '.join(EXPLORATIONS)}")
