"""World state and ALFRED's twelve primitive actions with their rules.

Interaction needs the target in view (inside the camera frustum), within 1.5 m of the camera
(to the nearest point of its box), and not inside a closed openable receptacle. Occlusion is
drawn by the renderer but not checked for actions, so that results do not depend on whether
frames are rendered."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from ..common.alfred import Ontology, Trajectory, class_of, format_id, pivot_of
from ..common.alfred.hddl import KNIVES
from ..common.alfred.ids import suffix_of
from ..common.camera import CAMERA_HEIGHT_ABOVE_AGENT_M, Intrinsics, camera_axes, project, world_to_camera
from ..common.goal import sliced_class
from .knowledge import GRID_M, Box, FloorPlanKnowledge, KnowledgeBase, grid_cell, receptacle_cost
from .shapes import CAPTURE_RADIUS_M, RECEPTACLE_KIND, SLICES, size_of

NAV_ACTIONS = ("MoveAhead", "RotateLeft", "RotateRight", "LookUp", "LookDown")
INTERACT_ACTIONS = (
    "PickupObject",
    "PutObject",
    "OpenObject",
    "CloseObject",
    "ToggleObjectOn",
    "ToggleObjectOff",
    "SliceObject",
)
ACTIONS = NAV_ACTIONS + INTERACT_ACTIONS
HORIZON_MIN, HORIZON_MAX = -30.0, 60.0


@dataclass
class WorldObject:
    id: str
    cls: str
    pos: np.ndarray  # box centre, metres
    size: np.ndarray  # full extents (x, y, z)
    id_pivot: np.ndarray  # the position its id encodes (a slice keeps its whole's)
    static: bool
    pivot: np.ndarray | None = None  # where it stands (a basin's own, not its sink's); default id_pivot
    pickupable: bool = False
    receptacle: bool = False
    openable: bool = False
    toggleable: bool = False
    sliceable: bool = False
    parent: str | None = None
    is_open: bool = False
    is_on: bool = False
    is_dirty: bool = False

    def __post_init__(self) -> None:
        if self.pivot is None:
            self.pivot = self.id_pivot

    # the box of the last pos and size it was asked for: rendering asks for every box every frame
    _box: tuple[bytes, Box] | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def box(self) -> Box:
        key = self.pos.tobytes() + self.size.tobytes()
        if self._box is None or self._box[0] != key:
            self._box = (key, Box.around(self.pos, self.size))
        return self._box[1]


@dataclass
class AgentState:
    x: float
    y: float
    z: float
    rotation: float
    horizon: float

    @property
    def eye(self) -> np.ndarray:
        return np.array([self.x, self.y + CAMERA_HEIGHT_ABOVE_AGENT_M, self.z])


@dataclass(frozen=True)
class ActionResult:
    action: str
    success: bool
    reason: str = ""  # why it failed, "" on success
    object_id: str = ""  # the object acted on


@dataclass
class WorldState:
    objects: dict[str, WorldObject]
    agent: AgentState
    holding: str | None = None
    cleaned: set[str] = field(default_factory=set)
    heated: set[str] = field(default_factory=set)
    cooled: set[str] = field(default_factory=set)
    sliced: set[str] = field(default_factory=set)  # ids of wholes that were sliced
    steps: int = 0
    failures: int = 0


class World:
    """One episode's world. `step` applies an action by object id; pixel targets are resolved
    by the agent interface through the renderer."""

    def __init__(self, traj: Trajectory, kb: KnowledgeBase, intrinsics: Intrinsics | None = None):
        self.ontology: Ontology = kb.ontology
        self.kb = kb
        self.know: FloorPlanKnowledge = kb.floor_plans[traj.floor_plan]
        self.intr = intrinsics or Intrinsics(self.ontology.frame_w, self.ontology.frame_h)
        self.traj = traj
        s = traj.scene.agent_start
        self.state = WorldState(objects={}, agent=AgentState(s.x, s.y, s.z, s.rotation % 360, s.horizon))
        self._build(traj)
        self.initial_parents = {oid: o.parent for oid, o in self.state.objects.items() if not o.static}

    # -- construction ---------------------------------------------------------------------
    def _flags(self, obj: WorldObject) -> WorldObject:
        o, c = self.ontology, obj.cls
        obj.pickupable = c in o.pickupable
        obj.receptacle = c in o.receptacles
        obj.openable = c in o.openable and obj.id not in self.know.doorless
        obj.toggleable = o.toggleable(c)
        obj.sliceable = o.can("Sliceable", c)
        return obj

    def _build(self, traj: Trajectory) -> None:
        objs = self.state.objects
        for s in self.know.statics.values():
            objs[s.id] = self._flags(
                WorldObject(
                    s.id, s.cls, s.box.center, s.box.half * 2, s.id_pivot.copy(), static=True, pivot=s.pivot.copy()
                )
            )
        for pose in traj.scene.object_poses:
            cls = pose.object_class
            oid = format_id(cls, pose.x, pose.y, pose.z)
            if oid in objs:  # two poses at one spot: keep the first
                continue
            p = np.array([pose.x, pose.y, pose.z])
            objs[oid] = self._flags(WorldObject(oid, cls, p, np.array(size_of(cls)), p.copy(), static=False))
        toggles = dict(traj.scene.object_toggles)
        for o in objs.values():
            if o.openable and not o.static:  # boxes stand open: experts put into them unopened
                o.is_open = True
            if o.cls in toggles:
                o.is_on = toggles[o.cls]
            if traj.scene.dirty_and_empty and self.ontology.can("Cleanable", o.cls):
                o.is_dirty = True
        for o in objs.values():
            if not o.static:
                o.parent = self._infer_parent(o)

    def support_region(self, r: WorldObject) -> Box:
        """Where an object lying in or on r can be."""
        b = r.box
        kind = RECEPTACLE_KIND.get(r.cls, "surface")
        if kind in ("surface", "shelf") and r.static:
            return Box((b.lo[0], b.hi[1] - 0.06, b.lo[2]), (b.hi[0], b.hi[1] + 0.45, b.hi[2]))
        if not r.static:  # movable receptacles: objects sit on or in them
            return Box(
                (b.lo[0] - 0.03, b.lo[1] - 0.04, b.lo[2] - 0.03), (b.hi[0] + 0.03, b.hi[1] + 0.2, b.hi[2] + 0.03)
            )
        return b

    def _infer_parent(self, o: WorldObject) -> str | None:
        best, cost = None, math.inf
        for r in self.state.objects.values():
            if r is o or not r.receptacle or not self.ontology.accepts(r.cls, o.cls):
                continue
            if r.static:
                c = receptacle_cost(
                    o.cls, o.pos, r.cls, r.pivot, self.support_region(r), self.kb.prior(r.cls), self.ontology
                )
                prior = self.kb.prior(r.cls)
                dy = o.pos[1] - r.pivot[1]
                c += 2 * (max(0.0, prior.dy_lo - dy) + max(0.0, dy - prior.dy_hi))
            else:
                # in a bowl, pot or plate only when well inside its footprint (it also lies
                # over the counter the bowl stands on: the bowl holds it)
                d = np.abs(o.pos - r.pos)
                radius = CAPTURE_RADIUS_M.get(r.cls, 0.4 * float(min(r.size[0], r.size[2])))
                inside = math.hypot(d[0], d[2]) <= radius and -0.04 <= o.pos[1] - r.box.lo[1] <= r.size[1] + 0.15
                c = -0.1 if inside else math.inf
            if c < cost and c < self.kb.max_cost(r.cls) + 0.1:
                best, cost = r.id, c
        return best

    # -- queries --------------------------------------------------------------------------
    def resolve(self, object_id: str) -> str | None:
        """The world object an id names; ids round positions, so near matches count."""
        objs = self.state.objects
        if object_id in objs:
            return object_id
        try:
            pivot = np.array(pivot_of(object_id))
        except ValueError:
            return None
        cls, suffix = class_of(object_id), suffix_of(object_id)
        best, dist = None, 0.06
        for o in objs.values():
            if o.cls != cls or suffix_of(o.id) != suffix:
                continue
            d = float(np.max(np.abs(o.id_pivot - pivot)))
            if d <= dist:
                best, dist = o.id, d
        return best

    def children(self, oid: str) -> list[WorldObject]:
        return [o for o in self.state.objects.values() if o.parent == oid]

    def descendants(self, oid: str) -> Iterable[WorldObject]:
        for c in self.children(oid):
            yield c
            yield from self.descendants(c.id)

    def hidden(self, o: WorldObject) -> bool:
        """Inside a closed openable receptacle (at any depth) or held."""
        if o.id == self.state.holding:
            return True
        p = o.parent
        while p is not None:
            r = self.state.objects.get(p)
            if r is None:
                return False
            if r.openable and not r.is_open:
                return True
            if r.id == self.state.holding:
                return True
            p = r.parent
        return False

    def camera(self) -> tuple[np.ndarray, np.ndarray]:
        a = self.state.agent
        return a.eye, camera_axes(a.rotation, a.horizon)

    def distance(self, o: WorldObject) -> float:
        """Horizontal distance from the agent to the nearest point of the object's footprint:
        ALFRED's 1.5 m reach is measured on the floor plane (experts pick things off the
        floor from 1.5 m away, 2.1 m from the camera)."""
        a = self.state.agent
        b = o.box
        dx = max(b.lo[0] - a.x, 0.0, a.x - b.hi[0])
        dz = max(b.lo[2] - a.z, 0.0, a.z - b.hi[2])
        return math.hypot(dx, dz)

    def in_view(self, o: WorldObject) -> bool:
        eye, axes = self.camera()
        b = o.box
        # the box's corners, centre and face centres: any in front and inside the frame
        lo, hi, c = np.array(b.lo), np.array(b.hi), b.center
        pts = [c] + [np.array([x, y, z]) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        pts += [np.where(np.arange(3) == i, v, c) for i in range(3) for v in (lo[i], hi[i])]
        cam = world_to_camera(np.array(pts), eye, axes)
        front = cam[:, 2] > 0.05
        if front.any():
            px = project(cam[front], self.intr)
            if np.any((px[:, 0] >= 0) & (px[:, 0] < self.intr.width) & (px[:, 1] >= 0) & (px[:, 1] < self.intr.height)):
                return True
        # a box larger than the view: does the optical axis pass through it?
        return _ray_hits_box(eye, axes[2], b, self.ontology.visibility_m * 2)

    def visible(self, o: WorldObject) -> bool:
        return (not self.hidden(o)) and self.distance(o) <= self.ontology.visibility_m and self.in_view(o)

    # -- actions --------------------------------------------------------------------------
    def step(self, action: str, object_id: str = "", receptacle_id: str = "") -> ActionResult:
        st = self.state
        st.steps += 1
        if action in NAV_ACTIONS:
            result = self._navigate(action)
        elif action in INTERACT_ACTIONS:
            target = receptacle_id if action == "PutObject" and receptacle_id else object_id
            oid = self.resolve(target) if target else None
            if oid is None:
                result = ActionResult(action, False, "unknown-object" if target else "no-target", target)
            else:
                result = getattr(self, f"_{action}")(st.objects[oid])
        else:
            result = ActionResult(action, False, "unknown-action")
        if not result.success:
            st.failures += 1
        return result

    def _navigate(self, action: str) -> ActionResult:
        a = self.state.agent
        if action == "MoveAhead":
            r = math.radians(a.rotation)
            nx, nz = a.x + GRID_M * math.sin(r), a.z + GRID_M * math.cos(r)
            if grid_cell(nx, nz) not in self.know.reachable:
                return ActionResult(action, False, "blocked")
            a.x, a.z = round(nx / GRID_M) * GRID_M, round(nz / GRID_M) * GRID_M
            held = self.state.holding
            if held:
                self._carry(held)
        elif action in ("RotateLeft", "RotateRight"):
            a.rotation = (a.rotation + (-90 if action == "RotateLeft" else 90)) % 360
        else:
            h = a.horizon + (
                self.ontology.horizon_step_deg if action == "LookDown" else -self.ontology.horizon_step_deg
            )
            if not HORIZON_MIN - 1e-6 <= h <= HORIZON_MAX + 1e-6:
                return ActionResult(action, False, "horizon-limit")
            a.horizon = h
        return ActionResult(action, True)

    def _check_visible(self, action: str, o: WorldObject) -> ActionResult | None:
        if self.hidden(o):
            return ActionResult(
                action, False, "inside-closed-receptacle" if o.id != self.state.holding else "held", o.id
            )
        if self.distance(o) > self.ontology.visibility_m:
            return ActionResult(action, False, "out-of-range", o.id)
        if not self.in_view(o):
            return ActionResult(action, False, "not-in-view", o.id)
        return None

    def _move_tree(self, o: WorldObject, new_pos: np.ndarray) -> None:
        delta = new_pos - o.pos
        o.pos = new_pos
        for d in self.descendants(o.id):
            d.pos = d.pos + delta

    def _carry(self, oid: str) -> None:
        a = self.state.agent
        r = math.radians(a.rotation)
        self._move_tree(
            self.state.objects[oid], np.array([a.x + 0.3 * math.sin(r), a.y + 0.3, a.z + 0.3 * math.cos(r)])
        )

    def _PickupObject(self, o: WorldObject) -> ActionResult:
        st = self.state
        if not o.pickupable:
            return ActionResult("PickupObject", False, "not-pickupable", o.id)
        if st.holding is not None:
            return ActionResult("PickupObject", False, "hand-full", o.id)
        fail = self._check_visible("PickupObject", o)
        if fail:
            return fail
        o.parent = None
        st.holding = o.id
        self._carry(o.id)
        return ActionResult("PickupObject", True, "", o.id)

    def _placement(self, r: WorldObject, o: WorldObject) -> np.ndarray:
        """Where a put object comes to rest: on the receptacle's top where the agent looks,
        or inside it."""
        b = r.box
        lo, hi = np.array(b.lo), np.array(b.hi)
        half = o.size / 2
        kind = RECEPTACLE_KIND.get(r.cls, "surface")
        eye, axes = self.camera()
        fwd = axes[2]
        if kind in ("surface", "shelf") and r.static:
            top = hi[1]
            t = (top - eye[1]) / fwd[1] if fwd[1] < -1e-3 else 0.8
            aim = eye + fwd * max(0.0, min(t, 1.5))
            x = np.clip(aim[0], lo[0] + half[0], max(lo[0] + half[0], hi[0] - half[0]))
            z = np.clip(aim[2], lo[2] + half[2], max(lo[2] + half[2], hi[2] - half[2]))
            return np.array([x, top + half[1], z])
        n = len(self.children(r.id))
        offset = np.array([((n % 3) - 1) * 0.05, 0.0, ((n // 3 % 3) - 1) * 0.05])
        c = b.center + offset * np.minimum(1.0, (hi - lo) / 0.3)
        return np.array([c[0], lo[1] + half[1] + 0.01, c[2]])

    def _PutObject(self, r: WorldObject) -> ActionResult:
        st = self.state
        if st.holding is None:
            return ActionResult("PutObject", False, "hand-empty", r.id)
        o = st.objects[st.holding]
        if not r.receptacle:
            return ActionResult("PutObject", False, "not-a-receptacle", r.id)
        if not self.kb.accepts(r.cls, o.cls):
            return ActionResult("PutObject", False, "receptacle-does-not-accept-object", r.id)
        if r.openable and not r.is_open:
            return ActionResult("PutObject", False, "receptacle-closed", r.id)
        fail = self._check_visible("PutObject", r)
        if fail:
            return fail
        st.holding = None
        o.parent = r.id
        self._move_tree(o, self._placement(r, o))
        return ActionResult("PutObject", True, "", o.id)

    def _OpenObject(self, o: WorldObject) -> ActionResult:
        if not o.openable:
            return ActionResult("OpenObject", False, "not-openable", o.id)
        if o.is_open:
            return ActionResult("OpenObject", False, "already-open", o.id)
        fail = self._check_visible("OpenObject", o)
        if fail:
            return fail
        o.is_open = True
        return ActionResult("OpenObject", True, "", o.id)

    def _CloseObject(self, o: WorldObject) -> ActionResult:
        if not o.openable:
            return ActionResult("CloseObject", False, "not-openable", o.id)
        if not o.is_open:
            return ActionResult("CloseObject", False, "already-closed", o.id)
        fail = self._check_visible("CloseObject", o)
        if fail:
            return fail
        o.is_open = False
        if o.cls == "Fridge":  # closing a fridge cools what is inside
            self.state.cooled |= {c.id for c in self.children(o.id)}
        return ActionResult("CloseObject", True, "", o.id)

    def _ToggleObjectOn(self, o: WorldObject) -> ActionResult:
        if not o.toggleable:
            return ActionResult("ToggleObjectOn", False, "not-toggleable", o.id)
        if o.is_on:
            return ActionResult("ToggleObjectOn", False, "already-on", o.id)
        fail = self._check_visible("ToggleObjectOn", o)
        if fail:
            return fail
        o.is_on = True
        st = self.state
        if o.cls == "Faucet":  # running water cleans what is in the nearest sink basin
            basins = [b for b in st.objects.values() if b.cls == "SinkBasin"]
            if basins:
                basin = min(basins, key=lambda b: float(np.linalg.norm(b.pivot - o.pivot)))
                for c in self.children(basin.id):
                    st.cleaned.add(c.id)
                    c.is_dirty = False
        elif o.cls == "Microwave":  # a running microwave heats what is inside
            st.heated |= {c.id for c in self.children(o.id)}
        return ActionResult("ToggleObjectOn", True, "", o.id)

    def _ToggleObjectOff(self, o: WorldObject) -> ActionResult:
        if not o.toggleable:
            return ActionResult("ToggleObjectOff", False, "not-toggleable", o.id)
        if not o.is_on:
            return ActionResult("ToggleObjectOff", False, "already-off", o.id)
        fail = self._check_visible("ToggleObjectOff", o)
        if fail:
            return fail
        o.is_on = False
        return ActionResult("ToggleObjectOff", True, "", o.id)

    def _SliceObject(self, o: WorldObject) -> ActionResult:
        st = self.state
        if not o.sliceable:
            return ActionResult("SliceObject", False, "not-sliceable", o.id)
        held = st.objects.get(st.holding) if st.holding else None
        if held is None or held.cls not in KNIVES:
            return ActionResult("SliceObject", False, "no-knife-in-hand", o.id)
        fail = self._check_visible("SliceObject", o)
        if fail:
            return fail
        pieces = SLICES.get(o.cls, 1)
        pcls = sliced_class(o.cls)
        psize = np.array(size_of(pcls))
        long_axis = 0 if o.size[0] >= o.size[2] else 2
        for k in range(pieces):
            pos = o.pos.copy()
            pos[long_axis] += (k - (pieces - 1) / 2) * min(psize[2], o.size[long_axis] / pieces)
            pid = f"{o.id}|{pcls}_{k}"
            piece = self._flags(WorldObject(pid, pcls, pos, psize, o.id_pivot.copy(), static=False, parent=o.parent))
            st.objects[pid] = piece
        del st.objects[o.id]
        st.sliced.add(o.id)
        for c in list(self.children(o.id)):
            c.parent = None
        return ActionResult("SliceObject", True, "", o.id)


def _ray_hits_box(origin: np.ndarray, direction: np.ndarray, b: Box, max_t: float) -> bool:
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / direction
        t1 = (np.array(b.lo) - origin) * inv
        t2 = (np.array(b.hi) - origin) * inv
    tmin = np.nanmax(np.minimum(t1, t2))
    tmax = np.nanmin(np.maximum(t1, t2))
    return bool(tmax >= max(tmin, 0.0) and tmin <= max_t)
