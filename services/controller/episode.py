"""One episode on the robot side (dissertation 4.8): language -> exploration and mapping ->
inventory -> plan -> execution by FILM's deterministic policy, with re-planning.

The runner acts only through the agent interface (actions in; frames, pose, results out) and
talks to language, vision and planning through small interfaces, so the same code runs with
the in-process engines or the running services (remote.py)."""
from __future__ import annotations

import logging
import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..common.alfred.hddl import BASINS, COOLERS, FAUCETS, HEATERS, KNIVES
from ..common.camera import CAMERA_HEIGHT_ABOVE_AGENT_M
from ..common.pb import common_pb2
from ..llm.parsers import Instruction
from .policy.exploration import explore
from .policy.interaction import choose, heading_to, horizon_to, pitch_actions, seen_instances, turn_actions
from .policy.navigation import ESCAPE_M, Navigator, disk
from .policy.search import SearchPrior

log = logging.getLogger(__name__)
REACH_M = 1.3             # agent to target on the floor plane (ALFRED allows 1.5 to the nearest point of its box)
MIN_STANDOFF_M = 0.35
WIDE_BERTH_M = 0.3
FIXTURE_HOSTS = ("CounterTop", "SinkBasin", "DiningTable", "Desk")  # where appliances and taps stand
ALIGNED_DEG = 20.0        # the agent turns by 90 degrees and sees 30 to either side: stand where a
SMALL_TARGET_M = 0.6      # small target lies this near one of the four headings
PLAN_TIMEOUT_S = 5.0


@dataclass
class EpisodeLimits:
    max_steps: int = 1000
    max_failures: int = 10
    explore_steps: int = 300
    replans: int = 3
    search_receptacles: int = 4
    explore: str = "frontier"


@dataclass
class ActionRecord:
    action: str
    target: str
    success: bool
    reason: str = ""


@dataclass
class EpisodeOutcome:
    goal: common_pb2.FormalGoal | None = None
    plan: list[tuple[str, tuple[str, ...]]] = field(default_factory=list)
    actions: list[ActionRecord] = field(default_factory=list)
    stage: str = "language"          # the stage the episode ended in
    reason: str = ""
    plan_outcome: str = ""
    plan_completed: bool = False
    mapped_classes: set[str] = field(default_factory=set)
    path: list[tuple[float, float]] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    replans: int = 0


class BudgetExceeded(Exception):
    pass


class StepFailed(Exception):
    pass


@dataclass
class Runtime:
    """What an episode uses: language.parse, a map view (update, layers, class_layer,
    inventory), planner.plan, the search prior and the ontology's class sets."""
    language: object
    mapview: object
    planner: object
    prior: SearchPrior
    openable: frozenset[str]
    pickupable: frozenset[str]
    parser: str = ""


class EpisodeRunner:
    def __init__(self, agent, runtime: Runtime, limits: EpisodeLimits | None = None,
                 on_event: Callable[[str, dict], None] | None = None) -> None:
        self.agent, self.rt = agent, runtime
        self.limits = limits or EpisodeLimits()
        self.nav = Navigator(runtime.mapview.frame)
        # wide berth first: the floor near furniture is where moves are refused (a bump is a failure)
        self.wide_nav = Navigator(runtime.mapview.frame, collisions=self.nav.collisions, visited=self.nav.visited,
                                  radius_m=WIDE_BERTH_M)
        self.out = EpisodeOutcome()
        self.on_event = on_event or (lambda kind, data: None)
        self.holding: str = ""
        self.opened: set[str] = set()
        self.placed: dict[str, str] = {}  # object -> receptacle it was put in: the map keeps where it was
        self.objects: dict[str, common_pb2.SceneObject] = {}

    # acting ------------------------------------------------------------------------------------
    def act(self, action: str, target: str = "", pixel=None):
        if self.agent.steps >= self.limits.max_steps:
            raise BudgetExceeded(f"step budget of {self.limits.max_steps} spent")
        before = self.agent.last.pose
        obs = self.agent.act(action, pixel=pixel)
        self.rt.mapview.update(obs)
        self.out.actions.append(ActionRecord(action, target, obs.success, obs.reason))
        self.out.path.append((obs.pose.x, obs.pose.z))
        self.nav.record(before, action, obs)
        if self.agent.failures >= self.limits.max_failures:
            raise BudgetExceeded(f"failure budget of {self.limits.max_failures} spent")
        return obs

    # the stages ---------------------------------------------------------------------------------
    def run(self, instruction: str, steps: tuple[str, ...] = ()) -> EpisodeOutcome:
        out = self.out
        try:
            t = time.perf_counter()
            out.stage = "vision"
            explore(self.limits.explore, self.agent, _Counting(self), self.limits.explore_steps)
            out.seconds["explore"] = round(time.perf_counter() - t, 2)
            t = time.perf_counter()
            inventory = self.inventory()
            out.stage = "language"
            out.goal = self.rt.language.parse(Instruction(instruction, tuple(steps), grounding_classes(inventory, self.rt.pickupable)),
                                              self.rt.parser).goal
            out.seconds["language"] = round(time.perf_counter() - t, 2)
            self.on_event("goal", {"task_type": out.goal.task_type, "object": out.goal.object, "parent": out.goal.parent})
            out.stage = "vision"
            self.search_missing(out.goal)
            out.stage = "planning"
            for attempt in range(self.limits.replans + 1):
                out.replans = attempt
                t = time.perf_counter()
                plan = self.plan(out.goal)
                out.seconds["planning"] = out.seconds.get("planning", 0) + round(time.perf_counter() - t, 2)
                if plan is None:
                    return out
                out.stage = "control"
                if self.execute_with_recovery(plan):
                    out.plan_completed = True
                    out.reason = "plan executed"
                    return out
                if self.holding:  # the domains start from an empty hand: no fresh plan from here
                    return out
                self.on_event("replan", {"reason": out.reason})
                out.stage = "planning"
            out.stage = "control"
            return out
        except BudgetExceeded as exc:
            out.reason = str(exc)
            return out

    def inventory(self) -> list:
        inv = self.rt.mapview.inventory()
        self.out.mapped_classes |= {o.object_class for o in inv}
        classes = {o.id: o.object_class for o in inv}

        def parent(o) -> str:
            # a thing that was seen is not inside something closed: "in" a closed cabinet by
            # distance means beside it
            p = o.parent_id
            return "" if p and classes.get(p) in self.rt.openable and p not in self.opened else p
        self.objects = {o.id: common_pb2.SceneObject(id=o.id, object_class=o.object_class, x=o.x, y=o.y, z=o.z,
                                                     parent_id=parent(o), is_open=o.id in self.opened)
                        for o in inv}
        for oid, rid in self.placed.items():
            self._move(oid, rid)
        return inv

    def search_missing(self, goal: common_pb2.FormalGoal) -> None:
        """Look for what the goal needs and the map lacks (the goal's classes, two of the
        object for Pick Two, the appliance of a state change, a knife for a slice) where the
        prior says it tends to be, opening what opens; bounded."""
        searched: set[str] = set()
        for alternatives, count in needed_classes(goal):
            def have(alternatives=alternatives, count=count) -> bool:
                return sum(o.object_class in alternatives for o in self.objects.values()) >= count
            if have():
                continue
            present = {o.object_class for o in self.objects.values()}
            ranked = sorted((r for cls in alternatives for r in self.rt.prior.where(cls, present)), key=lambda r: -r[1])
            # what lay in the open would have been mapped: closed receptacles first
            ranked = [r for r in ranked if r[0] in self.rt.openable] + [r for r in ranked if r[0] not in self.rt.openable]
            fixture = not ranked  # nobody picks up a microwave or a faucet: look along the counters, up and around
            if fixture:
                ranked = [(c, 1.0) for c in FIXTURE_HOSTS if c in present]
            for rec_cls in list(dict.fromkeys(c for c, _p in ranked))[: self.limits.search_receptacles]:
                for rec in [o for o in self.objects.values() if o.object_class == rec_cls and o.id not in searched][:2]:
                    searched.add(rec.id)
                    try:
                        self.goto(rec.id)
                        self.face(rec)
                        if rec.object_class in self.rt.openable and rec.id not in self.opened:
                            if self.interact("OpenObject", rec.id):
                                self.opened.add(rec.id)
                        for pitch in (0.0, 30.0, 60.0):
                            for a in pitch_actions(self.agent.last.pose.horizon, pitch):
                                self.act(a)
                        if fixture and not have():
                            self.inventory()
                            for a in pitch_actions(self.agent.last.pose.horizon, 0.0):
                                self.act(a)
                            for _ in range(4):
                                if have():
                                    break
                                self.act("RotateRight")
                                self.inventory()
                    except StepFailed:
                        continue
                    self.inventory()
                    if have():
                        break
                if have():
                    break

    def scene(self) -> common_pb2.SceneDescription:
        p = self.agent.last.pose
        scene = common_pb2.SceneDescription(holding_id=self.holding,
                                            agent=common_pb2.AgentPose(x=p.x, y=p.y, z=p.z, rotation=p.rotation, horizon=p.horizon))
        for o in self.objects.values():
            scene.objects.append(o)
        if self.holding and self.holding not in self.objects:
            cls = self.holding.split("_")[0]
            scene.objects.add(id=self.holding, object_class=cls, x=p.x, y=p.y, z=p.z)
        return scene

    def plan(self, goal) -> list | None:
        self.inventory()
        out = self.rt.planner.plan(goal, self.scene(), timeout_s=PLAN_TIMEOUT_S)
        self.out.plan_outcome = out.outcome
        if out.outcome != "PLAN":
            self.out.reason = f"planner: {out.outcome} {out.reason}".strip()
            return None
        self.out.plan = list(out.steps)
        self.on_event("plan", {"steps": len(out.steps)})
        return list(out.steps)

    # execution ---------------------------------------------------------------------------------
    def _move(self, oid: str, rid: str) -> None:
        """Object oid is where receptacle rid is (both map ids, no slice suffix)."""
        o, r = self.objects.get(oid), self.objects.get(rid)
        if o is not None and r is not None:
            o.x, o.y, o.z, o.parent_id = r.x, r.y, r.z, r.id

    def target_of(self, sid: str) -> tuple[str, tuple[float, float, float]]:
        """(class, mapped position) of a plan argument; a slice placeholder `<id>|<Class>` is a
        piece of that class where the whole was."""
        base, _, piece = sid.partition("|")
        o = self.objects.get(base)
        if o is None:
            raise StepFailed(f"{sid} is not on the map")
        return (piece or o.object_class), (o.x, o.y, o.z)

    def execute_with_recovery(self, plan, resumes: int = 2) -> bool:
        """Run the plan; when a step fails, sidestep and resume from the navigation before it
        (twice at most for one step). False when a step keeps failing."""
        start, failed_at, tries = 0, -1, 0
        while True:
            try:
                self.execute(plan, start)
                return True
            except StepFailed as exc:
                self.out.reason = str(exc)
                k = exc.args[1] if len(exc.args) > 1 else start
                tries = tries + 1 if k == failed_at else 1
                failed_at = k
                if tries > resumes:
                    return False
                self.sidestep()
                start = k
                action, args = plan[k]
                if action != "GotoLocation" and args:  # walk up to what the failed step acts on again
                    try:
                        self.goto(args[1] if action == "PutObject" else args[0])
                    except StepFailed:
                        pass

    def sidestep(self) -> None:
        """Step to a side the map shows free and turn back, to see and reach the target from
        elsewhere; no step at all when neither side is free (a bump is a failure)."""
        obstacle, explored = self.rt.mapview.layers()
        p = self.agent.last.pose
        trav = self.nav.traversible(obstacle, (p.x, p.z), explored)
        for turn, back in (("RotateLeft", "RotateRight"), ("RotateRight", "RotateLeft")):
            heading = (p.rotation + (-90 if turn == "RotateLeft" else 90)) % 360
            if self.nav.segment_free(trav, p.x, p.z, heading):
                self.act(turn)
                self.act("MoveAhead")
                self.act(back)
                return

    def execute(self, plan, start: int = 0) -> None:
        for k, (action, args) in enumerate(plan):
            if k < start:
                continue
            if action == "GotoLocation":
                # go where the next interaction can be done: a place named by the plan (a long
                # counter, the floor) can be metres from the thing on it
                nxt = plan[k + 1] if k + 1 < len(plan) else None
                try:
                    if nxt is not None and nxt[0] != "GotoLocation" and nxt[1]:
                        self.goto(nxt[1][1] if nxt[0] == "PutObject" else nxt[1][0])
                    elif args and args[0]:
                        self.goto(args[0])
                except StepFailed as exc:
                    raise StepFailed(str(exc), k) from None
                continue
            acted_on = args[1] if action == "PutObject" else args[0]
            if not self.interact(action, acted_on):
                last = self.out.actions[-1] if self.out.actions else None
                why = last.reason if last is not None and not last.success else "not in view"
                raise StepFailed(f"{action} {acted_on} failed: {why}", k)
            if action == "PickupObject":
                self.holding = args[0]
                self.placed.pop(args[0].partition("|")[0], None)
            elif action == "PutObject":
                self.holding = ""
                oid, rid = args[0].partition("|")[0], args[1].partition("|")[0]
                self.placed[oid] = rid
                self._move(oid, rid)
            elif action == "OpenObject":
                self.opened.add(args[0])
            elif action == "CloseObject":
                self.opened.discard(args[0])

    def goto(self, sid: str) -> None:
        cls, pos = self.target_of(sid)
        o = self.objects.get(sid.partition("|")[0])
        mv = self.rt.mapview
        layer = mv.class_layer(o.object_class if o is not None else cls)
        r, c = mv.frame.cell(pos[0], pos[2])
        region = _component_near(layer, r, c) if layer.any() else np.zeros_like(layer)
        if not region.any():
            region[max(0, r - 1):r + 2, max(0, c - 1):c + 2] = True
        radius_m = REACH_M
        goal = disk(layer.shape, np.argwhere(region), radius_m / mv.frame.cell_m)
        goal &= ~disk(layer.shape, np.argwhere(region), MIN_STANDOFF_M / mv.frame.cell_m)
        goals = [goal]
        rr_, cc_ = np.nonzero(region)
        if (max(np.ptp(rr_), np.ptp(cc_)) + 1) * mv.frame.cell_m <= SMALL_TARGET_M:
            goals.insert(0, goal & _aligned_cells(mv.frame, layer.shape, pos[0], pos[2]))
        for _ in range(3):  # re-plan the path after bumping into things
            obstacle, explored = mv.layers()
            p = self.agent.last.pose
            r0, c0 = mv.frame.cell(p.x, p.z)
            speed = self.nav.speed(obstacle)
            found = False
            for nav in (self.wide_nav, self.nav):  # seen floor first, clear of furniture first
                trav = nav.traversible(obstacle, (p.x, p.z), explored)
                for g in goals:  # in line with the target first, then anywhere near it
                    dist = nav.distance_field(trav, g, speed)
                    if np.isfinite(dist[r0, c0]):
                        goal, found = g, True
                        break
                if found:
                    break
            if not np.isfinite(dist[r0, c0]):  # then through unknown space
                trav = self.nav.traversible(obstacle, (p.x, p.z))
                dist = self.nav.distance_field(trav, goal, speed)
            if not np.isfinite(dist[r0, c0]) and self.nav.boxed_in(trav, (p.x, p.z)):  # walled in by the map
                trav = self.nav.traversible(obstacle, (p.x, p.z), relax_m=ESCAPE_M)
                dist = self.nav.distance_field(trav, goal)
            log.debug("goto %s: goal cells %d reachable %d, distance here %.2f", sid, int(goal.sum()),
                      int((goal & trav).sum()), float(dist[r0, c0]) if mv.frame.inside(r0, c0) else -1)
            blocked = False
            for _ in range(120):
                p = self.agent.last.pose
                a = self.nav.next_action(dist, trav, p.x, p.z, p.rotation)
                if a is None:
                    break
                obs = self.act(a, sid)
                if a == "MoveAhead" and not obs.success:
                    blocked = True
                    break
            if not blocked:
                break
        p = self.agent.last.pose
        rr, cc = mv.frame.cell(p.x, p.z)
        if not (mv.frame.inside(rr, cc) and goal[rr, cc]):
            d = math.hypot(pos[0] - p.x, pos[2] - p.z)
            if d > radius_m + 0.5:
                raise StepFailed(f"could not reach {sid} ({d:.2f} m away)")
        self.face(common_pb2.SceneObject(x=pos[0], y=pos[1], z=pos[2]))

    def face(self, o) -> None:
        p = self.agent.last.pose
        for a in turn_actions(p.rotation, heading_to(p.x, p.z, o.x, o.z)):
            self.act(a)
        p = self.agent.last.pose
        want = horizon_to(p.y + CAMERA_HEIGHT_ABOVE_AGENT_M, math.hypot(o.x - p.x, o.z - p.z), o.y)
        for a in pitch_actions(p.horizon, want):
            self.act(a)

    def interact(self, action: str, sid: str) -> bool:
        """Find the target in view (trying other pitches, then the neighbouring headings) and
        act on a pixel of its mask."""
        cls, pos = self.target_of(sid)
        intr = self.agent.intrinsics
        tries = [(0, 0), (0, 15), (0, -15), (0, 30), (0, -30), (90, 0), (-90, 0)]
        base_h = self.agent.last.pose.horizon
        for turn, dh in tries:
            if turn:
                self.act("RotateRight" if turn > 0 else "RotateLeft")
            want = min(max(base_h + dh, -30.0), 60.0)
            for a in pitch_actions(self.agent.last.pose.horizon, want):
                self.act(a)
            seen = choose(seen_instances(self.agent.last, intr), cls, pos, max_distance=1.45)
            if seen is not None:
                obs = self.act(action, sid, pixel=seen.pixel)
                if obs.success or (action == "OpenObject" and obs.reason == "already-open"):
                    return True  # open already (the map cannot tell): the plan goes on
                if obs.reason not in ("not-in-view", "out-of-range", "no-object-at-target"):
                    return False
            if turn:
                self.act("RotateLeft" if turn > 0 else "RotateRight")
        return False


class _Counting:
    """The map view exploration writes to, with the episode's budgets and records applied."""

    def __init__(self, runner: EpisodeRunner) -> None:
        self.runner = runner
        self.frame = runner.rt.mapview.frame
        self.before = None

    def update(self, obs) -> None:
        r = self.runner
        r.rt.mapview.update(obs)
        if obs.action:
            r.out.actions.append(ActionRecord(obs.action, "explore", obs.success, obs.reason))
            r.out.path.append((obs.pose.x, obs.pose.z))
        r.nav.record(self.before, obs.action, obs)  # the task's navigation learns from exploring too
        self.before = obs.pose
        if r.agent.steps >= r.limits.max_steps:
            raise BudgetExceeded(f"step budget of {r.limits.max_steps} spent exploring")
        if r.agent.failures >= r.limits.max_failures:
            raise BudgetExceeded(f"failure budget of {r.limits.max_failures} spent exploring")

    def layers(self):
        return self.runner.rt.mapview.layers()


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


def needed_classes(goal: common_pb2.FormalGoal) -> list[tuple[frozenset[str], int]]:
    """What a plan for the goal needs on the map: (any of these classes, how many)."""
    needs = [(frozenset({c}), 1) for c in (goal.parent, goal.mrecep, goal.toggle) if c]
    if goal.object:
        needs.insert(0, (frozenset({goal.object}), 2 if goal.task_type == "pick_two_obj_and_place" else 1))
    appliance = {"pick_heat_then_place_in_recep": [HEATERS], "pick_cool_then_place_in_recep": [COOLERS],
                 "pick_clean_then_place_in_recep": [BASINS, FAUCETS]}.get(goal.task_type, [])
    needs += [(frozenset(a), 1) for a in appliance]
    if goal.sliced:
        needs.append((frozenset(KNIVES), 1))
    return needs


def grounding_classes(inventory, pickupable: frozenset[str]) -> tuple[str, ...]:
    """Scene classes for parsing: the furniture and receptacles mapped (these are seen when
    they are there), and every pickupable class at least twice, since small things may be out of
    sight (inside a closed fridge) and must not be ruled out; as often as it was mapped when that
    is more (the parser weighs candidates by their instance counts)."""
    fixed = sorted({o.object_class for o in inventory} - pickupable)
    mapped = Counter(o.object_class for o in inventory if o.object_class in pickupable)
    return tuple(fixed) + tuple(c for c in sorted(pickupable) for _ in range(max(2, mapped[c])))
