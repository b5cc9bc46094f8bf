"""What the map and the targeting make of an estimated depth (`--perception noisy`): stray
points of a noisy floor do not wall the agent in, a real wall is still mapped, reach is not
judged by the nearest of many noisy points, and a mask that took in a neighbour is pointed at
where the map has the target. Synthetic frames through the project's camera model and its
noise model: the geometry is known exactly."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from htnlift.common.camera import CAMERA_HEIGHT_ABOVE_AGENT_M, Intrinsics, camera_axes
from htnlift.controller.policy.interaction import choose, seen_instances
from htnlift.sim.perception import NoisyPerception
from htnlift.vision.mapping import SemanticMap

INTR = Intrinsics()
AGENT_Y = 0.9  # ALFRED's agent; the floor is at y = 0
EYE_Y = AGENT_Y + CAMERA_HEIGHT_ABOVE_AGENT_M


def scene_depth(rotation: float, horizon: float, wall_m: float | None = None) -> np.ndarray:
    """z-depth of a flat floor at y = 0, and of a wall across the view wall_m ahead (horizon 0
    only) when given, seen from (0, EYE_Y, 0); the floor is cut off at 50 m."""
    w = INTR.rays @ camera_axes(rotation, horizon)  # world direction per unit of z-depth
    floor = np.where(w[..., 1] < -1e-6, EYE_Y / np.maximum(-w[..., 1], 1e-6), np.inf)
    if wall_m is None:
        return np.minimum(floor, 50.0).astype(np.float32)
    assert horizon == 0 and rotation == 0
    return np.minimum(floor, wall_m).astype(np.float32)  # forward is +z: the wall is wall_m of z-depth


def noisy(depth: np.ndarray, step: int) -> np.ndarray:
    p = NoisyPerception()
    return p._depth(np.random.default_rng([p.seed, step]), depth)


def obstacle_layer(m: SemanticMap) -> np.ndarray:
    return m.array()[len(m.classes)] > 0


def test_a_noisy_floor_is_not_an_obstacle_though_some_of_its_points_lie_in_the_band():
    m = SemanticMap([], (0.0, 0.0))
    step = 0
    for horizon in (30.0, 45.0, 60.0):
        for rotation in (0.0, 90.0, 180.0, 270.0):
            depth = noisy(scene_depth(rotation, horizon), step)
            m.update(depth, np.zeros(depth.shape, np.int64), {}, (0.0, AGENT_Y, 0.0, rotation, horizon))
            step += 1
    explored = m.array()[len(m.classes) + 1] > 0
    strays = (m.obstacle_n >= 1) & explored
    assert strays.sum() > 200, strays.sum()  # the noise does put floor points in the band...
    assert obstacle_layer(m).sum() < 0.1 * strays.sum(), (obstacle_layer(m).sum(), strays.sum())  # ...not walls


def test_a_wall_seen_with_noisy_depth_is_mapped_where_it_stands():
    wall_m = 2.0
    m = SemanticMap([], (0.0, 0.0))
    for step in range(3):
        depth = noisy(scene_depth(0.0, 0.0, wall_m), step)
        m.update(depth, np.zeros(depth.shape, np.int64), {}, (0.0, AGENT_Y, 0.0, 0.0, 0.0))
    obstacle = obstacle_layer(m)
    frame = m.spec
    cols = []
    for x in np.arange(-0.8, 0.81, 0.05):  # the wall's stretch within the 60 degree view at 2 m
        q = int((x - m.origin[0]) / frame.cell_m)
        rows = [int((z - m.origin[1]) / frame.cell_m) for z in np.arange(wall_m - 0.15, wall_m + 0.16, 0.05)]
        cols.append(obstacle[rows, q].any())
    assert np.mean(cols) >= 0.95, np.mean(cols)


def _patch_frame(depth_m: float, step: int):
    """A square patch ahead at depth_m before a far backdrop, horizon 0, all of it one mask of
    instance 1: the left half the object, the right half a neighbour the mask took in."""
    depth = np.full((INTR.height, INTR.width), 8.0, np.float32)
    ids = np.zeros(depth.shape, np.int64)
    depth[120:180, 110:190] = depth_m
    ids[120:180, 110:190] = 1
    pose = SimpleNamespace(x=0.0, y=AGENT_Y, z=0.0, rotation=0.0, horizon=0.0)
    return SimpleNamespace(depth=noisy(depth, step), instance_ids=ids, classes={1: "Apple"}, pose=pose)


def test_reach_is_judged_on_the_surface_not_the_nearest_noisy_pixel():
    obs = _patch_frame(1.6, step=5)
    seen = [s for s in seen_instances(obs, INTR) if s.object_class == "Apple"][0]
    # the patch's nearest point is 1.6 m ahead: the nearest of its ~4,800 noisy pixels is far nearer
    pts = (INTR.rays * obs.depth[..., None]) @ camera_axes(0.0, 0.0)
    raw = np.hypot(pts[..., 0], pts[..., 2])[(obs.instance_ids == 1) & (obs.depth > 0.05)].min()
    assert raw < 1.45  # what the nearest pixel says: in reach (it is not)
    assert 1.5 <= seen.distance <= 1.65, seen.distance
    assert choose([seen], "Apple", None, max_distance=1.45) is None  # out of reach: no interaction tried


def test_a_merged_mask_is_pointed_at_where_the_map_has_the_target():
    obs = _patch_frame(1.0, step=7)
    target_x = -0.08  # the left half's middle, 1 m ahead, where the map has the object
    seen = choose(seen_instances(obs, INTR), "Apple", (target_x, 1.0, 1.0), max_distance=1.45)
    assert seen is not None
    r, c = seen.pixel
    assert obs.instance_ids[r, c] == 1 and c < 150, seen.pixel  # the pixel nearest the mask's centre is not
    right = choose(seen_instances(obs, INTR), "Apple", (0.08, 1.0, 1.0), max_distance=1.45)
    assert right.pixel[1] >= 150, right.pixel  # and the other half when the map has it there
