"""What the simulator knows of a floor plan: fitted furniture boxes kept clear of where the
agent can stand."""

from __future__ import annotations

import math

import pytest

from htnlift.sim.knowledge import AGENT_CLEARANCE_M, BODY_HEIGHT_M, GRID_M, Box, clear_of_cells

from .alfred import knowledge, needs_alfred

COUNTER = Box((0.0, 0.0, 0.0), (2.0, 0.9, 0.6))


def _gap(box: Box, x: float, z: float) -> float:
    return math.hypot(max(box.lo[0] - x, 0.0, x - box.hi[0]), max(box.lo[2] - z, 0.0, z - box.hi[2]))


def test_a_cell_just_outside_pushes_the_near_side_back_by_what_it_lacks():
    cell = (1.0, 0.65)  # 0.05 m in front of the counter
    cleared = clear_of_cells(COUNTER, [cell])
    assert cleared.hi[2] == pytest.approx(0.65 - AGENT_CLEARANCE_M)
    assert (cleared.lo, cleared.hi[:2]) == (COUNTER.lo, COUNTER.hi[:2])
    assert _gap(cleared, *cell) == pytest.approx(AGENT_CLEARANCE_M)


def test_a_corner_cell_takes_the_cheaper_cut():
    cell = (2.05, 0.62)  # beyond the short side and the long side alike
    cleared = clear_of_cells(COUNTER, [cell])
    # pulling the end in by 0.15 m removes 0.075 of the footprint, the front by 0.18 m 0.3
    assert cleared.hi[0] == pytest.approx(2.05 - AGENT_CLEARANCE_M)
    assert cleared.hi[2] == COUNTER.hi[2]
    assert _gap(cleared, *cell) >= AGENT_CLEARANCE_M - 1e-9


def test_cells_far_enough_inside_or_overhead_leave_the_box_alone():
    far = (1.0, 0.6 + AGENT_CLEARANCE_M + 0.01)
    inside = (1.0, 0.3)  # an L-shaped counter's inner corner: one box cannot mend it
    assert clear_of_cells(COUNTER, [far, inside]) == COUNTER
    cabinet_overhead = Box((0.0, BODY_HEIGHT_M, 0.0), (1.0, 2.4, 0.4))
    assert clear_of_cells(cabinet_overhead, [(0.5, 0.45)]) == cabinet_overhead


def test_a_cell_that_would_leave_a_sliver_is_left():
    stool = Box((0.0, 0.0, 0.0), (0.3, 0.5, 0.3))
    # cells on both sides: clearing both would leave nothing of the stool
    cleared = clear_of_cells(stool, [(-0.05, 0.15), (0.35, 0.15)])
    assert cleared.hi[0] - cleared.lo[0] >= 0.1 - 1e-9


@needs_alfred
def test_real_floor_plans_keep_reachable_cells_clear_of_furniture():
    """On every valid_seen floor plan, a reachable cell outside a box that stands in the
    agent's way is at least the clearance from it, except where clearing it would shrink a side
    below the minimum; those are few."""
    checked = left = 0
    for know in knowledge().floor_plans.values():
        centres = [(cx * GRID_M, cz * GRID_M) for cx, cz in know.reachable]
        for s in know.statics.values():
            if s.box.lo[1] >= BODY_HEIGHT_M:
                continue
            for x, z in centres:
                g = _gap(s.box, x, z)
                if g == 0.0 or g >= 1.0:
                    continue
                checked += 1
                left += g < AGENT_CLEARANCE_M - 1e-6
    assert checked > 1000
    assert left / checked < 0.01
