"""Rendered frames: depth agrees with the box geometry, frames agree between poses, and a
pixel-targeted interaction acts on the object under that pixel."""

from __future__ import annotations

import numpy as np

from htnlift.common.camera import camera_axes, depth_to_points
from htnlift.sim.agent import AgentInterface
from htnlift.sim.render import Renderer, topdown

from .alfred import face, first_of, needs_alfred, world_of

pytestmark = needs_alfred


def _on_box_surface(points, box, tol=2e-3):
    lo, hi = np.array(box.lo), np.array(box.hi)
    inside = np.all((points >= lo - tol) & (points <= hi + tol), axis=1)
    on_face = np.any((np.abs(points - lo) <= tol) | (np.abs(points - hi) <= tol), axis=1)
    return inside & on_face


def test_depth_lands_on_the_boxes_it_labels():
    w = world_of(first_of("pick_heat_then_place_in_recep"))
    r = Renderer(w)
    frame = r.render()
    assert frame.depth.shape == (300, 300) and frame.depth.dtype == np.float32
    assert frame.instance_ids.shape == (300, 300) and set(frame.classes) == set(np.unique(frame.instance_ids)) - {0}
    eye, axes = w.camera()
    pts = depth_to_points(frame.depth, eye, axes, w.intr)
    checked = 0
    for inst, cls in frame.classes.items():
        obj = w.state.objects[r.object_of_instance(inst)]
        assert obj.cls == cls
        mask = frame.instance_ids == inst
        ok = _on_box_surface(pts[mask], obj.box)
        assert ok.mean() > 0.999, (cls, ok.mean())
        checked += 1
    assert checked >= 3
    low = (frame.instance_ids == 0) & (pts[..., 1] < 0.01)
    assert (np.abs(pts[low][:, 1]) < 1e-4).mean() > 0.95  # structure pixels this low are the floor plane


def test_frames_are_consistent_between_poses():
    w = world_of(first_of("pick_and_place_simple"))
    r = Renderer(w)
    counter = next(o for o in w.state.objects.values() if o.static and o.receptacle and face(w, o, max_range=1.5))
    seen = []
    for _ in range(2):
        f = r.render()
        inst = r.instance_id(counter.id)
        eye, axes = w.camera()
        pts = depth_to_points(f.depth, eye, axes, w.intr)[f.instance_ids == inst]
        seen.append(pts)
        w.step("LookDown" if w.state.agent.horizon < 60 else "LookUp")
    for pts in seen:  # from either pose the counter's pixels back-project onto its box
        assert len(pts) > 50 and _on_box_surface(pts, counter.box).mean() > 0.999


def test_a_synthetic_box_projects_where_expected():
    w = world_of(first_of("pick_and_place_simple"))
    r = Renderer(w)
    a = w.state.agent
    obj = next(o for o in w.state.objects.values() if o.pickupable and not w.hidden(o))
    # place the object 1 m straight ahead at eye height: it must appear at the image centre
    a.horizon = 0
    fwd = camera_axes(a.rotation, 0)[2]
    obj.pos = a.eye + fwd * 1.0
    obj.parent = None
    f = r.render()
    assert f.instance_ids[150, 150] == r.instance_id(obj.id)
    near_face = 1.0 - float(np.abs(fwd) @ (obj.size / 2))
    assert abs(float(f.depth[150, 150]) - near_face) < 1e-3


def test_pixel_targeted_pickup_takes_the_object_under_the_pixel():
    w = world_of(first_of("pick_and_place_simple"))
    target = next(o for o in w.state.objects.values() if o.pickupable and not w.hidden(o))
    assert face(w, target)
    agent = AgentInterface(w, render=True)
    obs = agent.last
    inst = next(i for i, c in obs.classes.items() if c == target.cls)
    rows, cols = np.nonzero(obs.instance_ids == inst)
    pixel = (int(np.median(rows)), int(np.median(cols)))
    obs = agent.act("PickupObject", pixel=pixel)
    assert obs.success and obs.holding
    assert w.state.objects[w.state.holding].cls == target.cls
    miss = agent.act("PutObject", pixel=(0, 0))  # the ceiling corner: nothing there
    assert not miss.success and miss.reason in (
        "no-object-at-target",
        "not-a-receptacle",
        "out-of-range",
        "not-in-view",
    )


def test_agent_interface_hides_the_world():
    w = world_of(first_of("pick_and_place_simple"))
    agent = AgentInterface(w, render=False)
    public = {n for n in dir(agent) if not n.startswith("_")}
    assert public == {"act", "last", "steps", "failures", "render", "intrinsics"}
    obs = agent.act("RotateLeft")
    assert obs.success and obs.depth is None and obs.step == 1


def test_topdown_picture_labels_the_plans_objects_and_has_a_legend():
    from htnlift.sim.render import PLAN_BGR, RECEPTACLE_BGR, _legend

    w = world_of(first_of("pick_and_place_simple"))
    path = [(w.state.agent.x, w.state.agent.z), (w.state.agent.x + 0.5, w.state.agent.z)]
    plain = topdown(w, path=path)
    assert plain.ndim == 3 and plain.shape[2] == 3 and plain.shape[0] > 50 and (plain != 255).any()

    def pixels(img, bgr) -> int:
        return int((img == np.array(bgr, np.uint8)).all(-1).sum())

    assert pixels(plain, PLAN_BGR) == 0
    legend = _legend(plain.shape[1], with_plan=False)  # under the map, a swatch (13 x 11 inside its border) per colour
    assert (plain[-len(legend) :] == legend).all() and pixels(legend, RECEPTACLE_BGR) >= 143
    obj = next(o for o in w.state.objects.values() if not o.static)
    labelled = topdown(w, path=path, labels={"Thing_0": (obj.pos[0], obj.pos[2])})
    with_plan = _legend(plain.shape[1], with_plan=True)
    assert (labelled[-len(with_plan) :] == with_plan).all() and pixels(with_plan, PLAN_BGR) >= 143
    assert pixels(labelled[: -len(with_plan)], PLAN_BGR) > 60  # the ring and the name on the map


def test_topdown_command(tmp_path):
    import subprocess
    import sys

    import cv2

    from .helpers import PROJECT_ROOT

    traj = first_of("pick_two_obj_and_place")
    out = tmp_path / "scene.png"
    p = subprocess.run(
        [sys.executable, "-m", "htnlift.cli", "topdown", "--scene", traj.path, "--out", str(out), "--after-expert"],
        cwd=PROJECT_ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 0, p.stderr[-1500:]
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 100


def _enclosed_fixtures():
    """A world with drawers, cabinets or basins whose boxes lie inside a counter's or desk's
    bounding box, and those fixtures."""
    from .alfred import valid_seen

    for t in valid_seen()[::7]:
        w = world_of(t)
        found = [
            o
            for o in w.state.objects.values()
            if o.cls in ("Drawer", "Cabinet", "SinkBasin")
            and o.static
            and any(
                q.cls in ("CounterTop", "Desk")
                and np.all(np.array(q.box.lo) <= np.array(o.box.lo) + 0.02)
                and np.all(np.array(q.box.hi) >= np.array(o.box.hi) - 0.02)
                for q in w.state.objects.values()
            )
        ]
        if len(found) >= 3:
            return w, found
    return None, []


def test_fixtures_inside_a_counters_bounding_box_are_drawn():
    w, fixtures = _enclosed_fixtures()
    assert fixtures, "no drawers inside a counter's box in valid_seen"
    r = Renderer(w)
    drawn = 0
    for o in fixtures:
        if face(w, o, max_range=1.5):
            drawn += (r.render().instance_ids == r.instance_id(o.id)).sum() > 20
    assert drawn >= len(fixtures) / 2, (drawn, len(fixtures))  # on the counter's faces, not behind its box


def test_picture_labels_from_a_report_keep_only_short_names_at_finite_places():
    from htnlift.controller.commands import MAX_LABELS, picture_labels

    hostile = {
        "Apple_0": [1.0, 2.5],
        "": [0, 0],
        "x" * 65: [0, 0],
        "Nan_1": [float("nan"), 0],
        "Far_1": [1e9, 0],
        "Word_1": ["a", 0],
        "Bool_1": [True, 0],
        "Three_1": [1, 2, 3],
    }
    assert picture_labels(hostile) == {"Apple_0": (1.0, 2.5)}
    assert picture_labels(["not", "a", "dict"]) == {}
    assert len(picture_labels({f"O_{i}": [0, 0] for i in range(10_000)})) == MAX_LABELS


def test_each_boxs_rectangle_holds_every_pixel_that_sees_it():
    """The renderer ray-casts a box only inside its projected rectangle: a pixel whose ray hits
    the box outside it would be lost, boxes reaching behind the camera included."""
    w = world_of(first_of("pick_and_place_simple"))
    r = Renderer(w)
    rng = np.random.default_rng(0)
    eye, axes = w.camera()
    rays = w.intr.rays @ axes
    centres = eye + rng.uniform(-1.5, 1.5, (300, 3))
    sizes = rng.uniform(0.05, 2.0, (300, 3))
    lo, hi = centres - sizes / 2, centres + sizes / 2
    rects = r._rects(lo, hi, eye, axes)
    straddling = 0
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / rays
        for (r0, r1, c0, c1), blo, bhi in zip(rects, lo, hi):
            a, b = (blo - eye) * inv, (bhi - eye) * inv
            tmin = np.minimum(a, b).max(axis=-1)
            tmax = np.maximum(a, b).min(axis=-1)
            hit = (tmax >= tmin) & (tmin > 0.02)
            inside = np.zeros_like(hit)
            inside[r0:r1, c0:c1] = True
            assert not (hit & ~inside).any()
            corners = np.array([[(bhi if k & m else blo)[i] for i, m in enumerate((1, 2, 4))] for k in range(8)])
            straddling += bool(hit.any()) and bool(((corners - eye) @ axes[2] < 0.02).any())
    assert straddling >= 5  # boxes with corners behind the near plane were among them
