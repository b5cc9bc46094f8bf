"""Approach and targeting: go by fast marching to where the target can be acted on, turn and
pitch toward it, and interact by a pixel of its mask in view (FILM's deterministic policy)."""

from __future__ import annotations

import logging
import math

import numpy as np

from ..common.camera import CAMERA_HEIGHT_ABOVE_AGENT_M
from ..common.contracts import SceneObject
from .acting import Actor, StepFailed
from .belief import Belief
from .policy.interaction import (
    SeenInstance,
    choose,
    eligible,
    heading_to,
    horizon_to,
    out_of_reach_offset,
    outside,
    pitch_actions,
    pointed_xz,
    pointing_away,
    seen_instances,
    turn_actions,
)
from .policy.navigation import ESCAPE_M, disk

log = logging.getLogger(__name__)
REACH_M = 1.3  # agent to target on the floor plane (ALFRED allows 1.5 to the nearest point of its box)
MIN_STANDOFF_M = 0.35
ALIGNED_DEG = 20.0  # the agent turns by 90 degrees and sees 30 to either side: stand where a
SMALL_TARGET_M = 0.6  # small target lies this near one of the four headings
# a re-approach stands at least this far from each place the target was not found from: the
# same standpoint again sees the same occluder or the same empty patch of the map
ELSEWHERE_M = 0.75
MISSES_KEPT = 8  # standpoints remembered per target
# when the target is not found from a standpoint beyond reach (the region around it could not
# be reached, so the approach stopped within its slack), step straight toward it this many
# times at most over floor the map shows free, then look again
CLOSE_IN_STEPS = 3
# the target seen beyond reach this near where the map has it is the target: when the straight
# step toward it is blocked, the agent walks around (fast marching) to within SEEN_REACH_M of
# where it was seen (its pixels' centroid). A noisy map's region of a floor lamp spreads toward
# where it was seen from, so the approach stood 1.7 m from the lamp, behind a side table
FAR_SIGHTING_M = 3.0
FAR_SIGHTING_NEAR_MAP_M = 1.5
SEEN_REACH_M = 1.0
INTERACT_M = 1.45  # agent to the nearest seen point of what it acts on (ALFRED's reach is 1.5)
# a thing this controller put inside a receptacle rests at its middle, not at the near side it was
# put through: to take it out again, step this near the receptacle's mapped position (a bread
# slice in a fridge's bottom was 1.84 m from where the agent put it in, out of ALFRED's reach)
PUT_INSIDE_REACH_M = 0.9
# the piece looked for in a receptacle it was put in is one seen this near the receptacle's
# mapped position: the other slices of a loaf, on the counter, are not it
IN_CONTAINER_M = 1.0
# a thing seen this near where this controller put down another of its class is that other one:
# the noisy map's duplicate of the first of two candles lies where the first was taken from,
# and the first, put down beside it, was taken again. Seen after the put, it is where it was
# seen; unseen (a detector misses small things), it lies near the point aimed at, not on it
PUT_DOWN_SEEN_M = 0.3
PUT_DOWN_UNSEEN_M = 0.6
# a pot, mug or box this controller put something in is the one seen this near where that went:
# taken when only it was seen, the pan beside the one a fork was put in (0.45 m away) went to
# the sink instead (holdout, noisy perception)
FILLED_M = 0.2
# a receptacle something was put in is approached at the part of its mapped region this near
# where that went (a map region of two cabinets side by side is one instance)
PUT_AGAIN_M = 0.5


class Approach:
    def __init__(self, actor: Actor, belief: Belief, checked: frozenset[str] = frozenset()) -> None:
        self.actor, self.belief = actor, belief
        # classes whose sighting in one frame is checked against the map's votes before acting on
        # it: the small things a detector mixes up (a laptop labelled a book in one frame of
        # seven tried was taken for it); furniture is not, since a drawer under a cabinet shares
        # the cabinet's cells, and the votes there are the cabinet's
        self.checked = checked
        self.missed_from: dict[str, list[tuple[float, float]]] = {}  # target -> where interacting failed

    def goto(self, sid: str) -> None:
        a = self.actor
        cls, pos = self.belief.target_of(sid)
        o = self.belief.container_of(sid) or self.belief.objects.get(sid.partition("|")[0])
        mv = a.mapview
        layer = mv.class_layer(o.object_class if o is not None else cls)  # a put thing is where its receptacle is
        r, c = mv.frame.cell(pos[0], pos[2])
        region = _component_near(layer, r, c) if layer.any() else np.zeros_like(layer)
        if region.any() and self.belief.put_into(sid):  # the part of it where the last one went
            part = region & disk(layer.shape, np.array([[r, c]]), PUT_AGAIN_M / mv.frame.cell_m)
            region = part if part.any() else region
        if not region.any():
            region[max(0, r - 1) : r + 2, max(0, c - 1) : c + 2] = True
        radius_m = REACH_M
        goal = disk(layer.shape, np.argwhere(region), radius_m / mv.frame.cell_m)
        goal &= ~disk(layer.shape, np.argwhere(region), MIN_STANDOFF_M / mv.frame.cell_m)
        goal = self._elsewhere(sid, goal)
        goals = [goal]
        rr_, cc_ = np.nonzero(region)
        if (max(np.ptp(rr_), np.ptp(cc_)) + 1) * mv.frame.cell_m <= SMALL_TARGET_M:
            goals.insert(0, goal & _aligned_cells(mv.frame, layer.shape, pos[0], pos[2]))
        for _ in range(3):  # re-plan the path after bumping into things
            blocked = False
            for goal, trav, dist in self._fields(goals):
                blocked = self._walk(sid, trav, dist)
                p = a.agent.last.pose
                rr, cc = mv.frame.cell(p.x, p.z)
                if blocked or (mv.frame.inside(rr, cc) and goal[rr, cc]):
                    break
                # stopped short of the goal: a field's way through a gap the 0.25 m moves cannot
                # follow (a wide berth left the agent in a pocket); the next field may not
            if not blocked:
                break
        p = a.agent.last.pose
        rr, cc = mv.frame.cell(p.x, p.z)
        if not (mv.frame.inside(rr, cc) and goal[rr, cc]):
            d = math.hypot(pos[0] - p.x, pos[2] - p.z)
            if d > radius_m + 0.5:
                raise StepFailed(f"could not reach {sid} ({d:.2f} m away)")
        self.face(_point(pos))

    def _fields(self, goals: list[np.ndarray]):
        """(goal, traversible, distance field) to walk by, most preferred first: a wide berth over
        seen floor, then the agent's own radius, then a narrow berth, each toward the in-line goal cells first; then
        through unknown space; then, walled in by the map, with obstacles relaxed. Each is made
        from where the agent stands when it is asked for, and given only when it reaches the
        goal from there, except a last one when none did (walked, it stops at once or edges
        toward the reachable part, and the caller reports the target out of reach)."""
        a, mv = self.actor, self.actor.mapview
        obstacle, explored = mv.layers()
        speed = a.nav.speed(obstacle)

        def here() -> tuple[tuple[float, float], tuple[int, int] | None]:
            p = a.agent.last.pose
            rc = mv.frame.cell(p.x, p.z)
            return (p.x, p.z), (rc if mv.frame.inside(*rc) else None)

        def reaches(dist: np.ndarray, rc: tuple[int, int] | None) -> bool:
            return rc is not None and bool(np.isfinite(dist[rc]))

        given = False
        for nav in (a.wide_nav, a.nav, a.narrow_nav):  # seen floor first, clear of furniture first
            for g in goals:  # in line with the target first, then anywhere near it
                xz, rc = here()
                trav = nav.traversible(obstacle, xz, explored)
                dist = nav.distance_field(trav, g, speed)
                if reaches(dist, rc):
                    given = True
                    yield g, trav, dist
        goal = goals[-1]
        xz, rc = here()
        trav = a.nav.traversible(obstacle, xz)  # then through unknown space
        dist = a.nav.distance_field(trav, goal, speed)
        if reaches(dist, rc):
            yield goal, trav, dist
        elif a.nav.boxed_in(trav, xz):  # walled in by the map
            trav = a.nav.traversible(obstacle, xz, relax_m=ESCAPE_M)
            yield goal, trav, a.nav.distance_field(trav, goal)
        elif not given:
            yield goal, trav, dist

    def _walk(self, sid: str, trav: np.ndarray, dist: np.ndarray) -> bool:
        """Down the field until its goal or a local minimum; True when a move was refused."""
        a = self.actor
        for _ in range(120):
            p = a.agent.last.pose
            act = a.nav.next_action(dist, trav, p.x, p.z, p.rotation)
            if act is None:
                return False
            obs = a.act(act, sid)
            if act == "MoveAhead" and not obs.success:
                return True
        return False

    def _elsewhere(self, sid: str, goal: np.ndarray) -> np.ndarray:
        """The goal cells away from where the target was not found from, when any are left."""
        frame = self.actor.mapview.frame
        misses = [frame.cell(x, z) for x, z in self.missed_from.get(sid, ())]
        misses = [rc for rc in misses if frame.inside(*rc)]
        if not misses:
            return goal
        away = goal & ~disk(goal.shape, np.array(misses), ELSEWHERE_M / frame.cell_m)
        if not away.any():
            return goal
        log.debug("re-approach %s away from %d standpoints", sid, len(misses))
        return away

    def face(self, o: SceneObject) -> None:
        a = self.actor
        p = a.agent.last.pose
        for act in turn_actions(p.rotation, heading_to(p.x, p.z, o.x, o.z)):
            a.act(act)
        p = a.agent.last.pose
        want = horizon_to(p.y + CAMERA_HEIGHT_ABOVE_AGENT_M, math.hypot(o.x - p.x, o.z - p.z), o.y)
        for act in pitch_actions(p.horizon, want):
            a.act(act)

    def interact(self, action: str, sid: str, closed_in: bool = False, out_of_reach_off: float = math.inf) -> bool:
        """Find the target in view (trying other pitches, then the neighbouring headings) and
        act on a pixel of its mask; from beyond reach, step closer and look once more (straight
        toward it, else around to where it was seen). out_of_reach_off carries, into the look
        after stepping closer, how near pos the nearest instance seen beyond reach lay."""
        a = self.actor
        cls, pos = self.belief.target_of(sid)
        container = self.belief.container_of(sid)
        avoid = self.belief.put_down_others(sid, cls) if action == "PickupObject" else []
        intr = a.agent.intrinsics
        tries = [(0, 0), (0, 15), (0, -15), (0, 30), (0, -30), (90, 0), (-90, 0)]
        base_h = a.agent.last.pose.horizon
        far: tuple[float, float, float] | None = None  # where the target was seen beyond reach
        within = IN_CONTAINER_M if container is not None else None
        contents = self.belief.put_into(sid) if action == "PickupObject" else []
        if contents:  # a pot or mug it put something in: that one, where the thing went
            within = FILLED_M
        for turn, dh in tries:
            if turn:
                a.act("RotateRight" if turn > 0 else "RotateLeft")
            want = min(max(base_h + dh, -30.0), 60.0)
            for act in pitch_actions(a.agent.last.pose.horizon, want):
                a.act(act)
            in_view = seen_instances(a.agent.last, intr)
            seen = self._choose_confirmed(in_view, cls, pos, within, avoid, out_of_reach_off)
            out_of_reach_off = min(
                out_of_reach_off, out_of_reach_offset(eligible(in_view, cls, pos, within, avoid), pos, INTERACT_M)
            )
            if seen is not None:
                if contents:
                    seen = pointing_away(seen, contents)
                obs = a.act(action, sid, pixel=seen.pixel)
                if obs.success and action == "PutObject":
                    self._remember_put_down(pointed_xz(seen), in_view)
                if obs.success or (action == "OpenObject" and obs.reason == "already-open"):
                    if action == "OpenObject":  # what goes in goes where it was opened
                        self.belief.opened_at[sid] = pointed_xz(seen)
                    return True  # open already (the map cannot tell): the plan goes on
                if obs.reason not in ("not-in-view", "out-of-range", "no-object-at-target"):
                    return False
            elif far is None:
                far = _far_sighting(in_view, cls, pos, avoid)
            if turn:
                a.act("RotateLeft" if turn > 0 else "RotateRight")
        if not closed_in and self.close_in(pos, PUT_INSIDE_REACH_M if container is not None else REACH_M):
            return self.interact(action, sid, closed_in=True, out_of_reach_off=out_of_reach_off)
        if not closed_in and far is not None and container is None and self.walk_up_to(sid, far):
            return self.interact(action, sid, closed_in=True, out_of_reach_off=out_of_reach_off)
        p = a.agent.last.pose
        self.missed_from[sid] = (self.missed_from.get(sid, []) + [(p.x, p.z)])[-MISSES_KEPT:]
        return False

    def walk_up_to(self, sid: str, seen: tuple[float, float, float]) -> bool:
        """Walk by fast marching to within SEEN_REACH_M of where sid was seen (not where the map
        has it) and face it; True when the agent got there."""
        a, frame = self.actor, self.actor.mapview.frame
        r, c = frame.cell(seen[0], seen[2])
        if not frame.inside(r, c):
            return False
        shape = a.mapview.layers()[0].shape
        at = np.array([[r, c]])
        goal = disk(shape, at, SEEN_REACH_M / frame.cell_m) & ~disk(shape, at, MIN_STANDOFF_M / frame.cell_m)
        for _goal, trav, dist in self._fields([goal]):
            if self._walk(sid, trav, dist):
                break
            p = a.agent.last.pose
            if math.hypot(seen[0] - p.x, seen[2] - p.z) <= SEEN_REACH_M:
                break
        p = a.agent.last.pose
        if math.hypot(seen[0] - p.x, seen[2] - p.z) > SEEN_REACH_M + 0.25:
            return False
        self.face(_point(seen))
        return True

    def _choose_confirmed(
        self,
        in_view: list[SeenInstance],
        cls: str,
        pos,
        within,
        avoid,
        out_of_reach_off: float = math.inf,
    ):
        """The instance to act on (policy.interaction.choose), but for one pointed at where the
        map saw an alike class far more often than cls: then the next such instance, or None."""
        confirmed = None
        for _ in range(len(in_view) + 1):
            seen = choose(
                in_view,
                cls,
                pos,
                INTERACT_M,
                within_m=within,
                avoid=avoid,
                out_of_reach_off=out_of_reach_off,
            )
            if seen is None or cls not in self.checked:
                return seen
            if confirmed is None:
                confirmed = self.actor.mapview.confirmed_layer(cls)
            frame = self.actor.mapview.frame
            r, c = frame.cell(*pointed_xz(seen))
            if not frame.inside(r, c) or confirmed[r, c]:
                return seen
            log.debug("%s in view at %s is outvoted on the map: not acted on", cls, pointed_xz(seen))
            in_view = [s for s in in_view if s.instance != seen.instance]
        return None

    def _remember_put_down(self, aimed: tuple[float, float], before: list[SeenInstance]) -> None:
        """Note where the thing in hand lies now it is put down (where_put_down)."""
        held = self.belief.holding
        if not held:
            return
        cls = self.belief.class_of(held)

        def seen(instances: list[SeenInstance]) -> list[tuple[float, float]]:
            return [(s.centroid[0], s.centroid[2]) for s in instances if s.object_class == cls]

        base = held.partition("|")[0]
        others = [(o.x, o.z) for o in self.belief.objects.values() if o.object_class == cls and o.id != base]
        after = seen_instances(self.actor.agent.last, self.actor.agent.intrinsics)
        self.belief.put_down[held] = where_put_down(aimed, seen(before), seen(after), others)

    def close_in(self, pos: tuple[float, float, float], reach_m: float = REACH_M) -> bool:
        """Step toward a target beyond reach_m while the map shows the way ahead free; True
        when the agent moved (then it faces the target again)."""
        a = self.actor
        moved = False
        for _ in range(CLOSE_IN_STEPS):
            p = a.agent.last.pose
            if math.hypot(pos[0] - p.x, pos[2] - p.z) <= reach_m:
                break
            for act in turn_actions(p.rotation, heading_to(p.x, p.z, pos[0], pos[2])):
                a.act(act)
            p = a.agent.last.pose
            obstacle, explored = a.mapview.layers()
            trav = a.nav.traversible(obstacle, (p.x, p.z), explored)
            if not a.nav.segment_free(trav, p.x, p.z, p.rotation) or not a.act("MoveAhead").success:
                break
            moved = True
        if moved:
            self.face(_point(pos))
        return moved


def _point(xyz: tuple[float, float, float]) -> SceneObject:
    """A place to face, as face takes it: a scene object there (no id, no class)."""
    return SceneObject("", "", float(xyz[0]), float(xyz[1]), float(xyz[2]))


def where_put_down(
    aimed: tuple[float, float],
    before: list[tuple[float, float]],
    after: list[tuple[float, float]],
    others: list[tuple[float, float]],
) -> tuple[float, float, float]:
    """Where a thing just put down lies (x, z, radius), from the point aimed at and the sightings
    of its class before and after the put: the one the put brought into view (nearest the aim
    when several did); else the one seen nearest the aim; else the aim itself, less sure (inside
    a box). A thing put on a surface need not come to rest at the pixel aimed at. A sighting at
    another thing of its class the map has (`others`, not the one put down) is not it, since the
    put can bring one into view (the second spray bottle beside the garbage can the first went
    into was noted as the first, and avoided); nor does the radius reach halfway to such a thing."""

    def gap(p: tuple[float, float], q: tuple[float, float]) -> float:
        return math.hypot(p[0] - q[0], p[1] - q[1])

    def noted(p: tuple[float, float], radius: float) -> tuple[float, float, float]:
        return (p[0], p[1], min([radius] + [gap(p, q) / 2 for q in others]))

    now = [p for p in after if all(gap(p, q) > PUT_DOWN_SEEN_M for q in others)]
    new = [p for p in now if all(gap(p, q) > PUT_DOWN_SEEN_M for q in before)]
    if new:
        return noted(min(new, key=lambda p: gap(p, aimed)), PUT_DOWN_SEEN_M)
    near = min(now, key=lambda p: gap(p, aimed), default=None)
    if near is not None and gap(near, aimed) <= PUT_DOWN_UNSEEN_M:
        return noted(near, PUT_DOWN_SEEN_M)
    return noted(aimed, PUT_DOWN_UNSEEN_M)


def _far_sighting(in_view: list[SeenInstance], cls: str, pos, avoid) -> tuple[float, float, float] | None:
    """The centroid of the instance of cls in view beyond reach, within FAR_SIGHTING_M of the
    agent and FAR_SIGHTING_NEAR_MAP_M of the mapped position pos (the nearest pos of such, and
    not where an avoided disc (x, z, radius) is); None when there is none."""
    near_map = [
        s
        for s in in_view
        if s.object_class == cls
        and INTERACT_M < s.distance <= FAR_SIGHTING_M
        and math.hypot(s.centroid[0] - pos[0], s.centroid[2] - pos[2]) <= FAR_SIGHTING_NEAR_MAP_M
        and outside(s, avoid)
    ]
    if not near_map:
        return None
    s = min(near_map, key=lambda s: math.hypot(s.centroid[0] - pos[0], s.centroid[2] - pos[2]))
    return float(s.centroid[0]), float(s.centroid[1]), float(s.centroid[2])


def _aligned_cells(frame, shape: tuple[int, int], x: float, z: float) -> np.ndarray:
    """Cells from which (x, z) lies within ALIGNED_DEG of a heading the agent can face."""
    rows, cols = np.indices(shape)
    wx = frame.origin_x + (cols + 0.5) * frame.cell_m
    wz = frame.origin_z + (rows + 0.5) * frame.cell_m
    ang = np.degrees(np.arctan2(x - wx, z - wz)) % 90.0
    return np.minimum(ang, 90.0 - ang) <= ALIGNED_DEG


def _component_near(layer: np.ndarray, r: int, c: int) -> np.ndarray:
    import cv2

    n, labels = cv2.connectedComponents(layer.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros_like(layer)
    rr, cc = np.nonzero(labels)
    k = int(np.argmin((rr - r) ** 2 + (cc - c) ** 2))
    return labels == labels[rr[k], cc[k]]
