"""What the controller believes about the scene: the objects mapped (with what it opened and
where it put things, which the map cannot tell), what it holds, and the scene the planner
gets."""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from collections.abc import Sequence

from ..common.alfred.hddl import LAMPS
from ..common.contracts import Pose, Scene, SceneObject
from .acting import StepFailed

GIVEN_UP_M = 0.5  # a mapped instance this near one given up on is the same thing


class Belief:
    def __init__(self, openable: frozenset[str]) -> None:
        self.openable = openable
        self.holding: str = ""
        self.opened: set[str] = set()
        self.placed: dict[str, str] = {}  # object -> receptacle it was put in: the map keeps where it was
        # plan argument -> where it lies once put down, and how sure of that the controller is:
        # (x, z, radius in m). Of two alike things, the one put down already is not the next one to
        # take (the noisy map's duplicate of it lies where it was taken from)
        self.put_down: dict[str, tuple[float, float, float]] = {}
        self.objects: dict[str, SceneObject] = {}
        # plan argument -> the point (x, z) it was opened at: the put into it aims there, since
        # the noisy map makes one instance of two cabinets side by side, and the put into its
        # mapped middle went into the closed one beside the one opened
        self.opened_at: dict[str, tuple[float, float]] = {}
        # (class, x, z) of instances given up on: nothing of the class was found there, so
        # the map's instance there (under any id a later inventory gives it) is left out
        self.given_up: list[tuple[str, float, float]] = []

    def refresh(self, inventory: Sequence[SceneObject]) -> None:
        """Take in a fresh inventory of the map."""
        classes = {o.id: o.object_class for o in inventory}

        def parent(o: SceneObject) -> str:
            # a thing that was seen is not inside something closed: "in" a closed cabinet by
            # distance means beside it
            p = o.parent_id
            return "" if p and classes.get(p) in self.openable and p not in self.opened else p

        self.objects = {
            o.id: SceneObject(
                o.id,
                o.object_class,
                float(o.x),
                float(o.y),
                float(o.z),
                parent_id=parent(o),
                is_open=o.id in self.opened,
            )
            for o in inventory
            if not self._given_up(o) or o.id == self.holding
        }
        for oid, rid in self.placed.items():
            self.move(oid, rid)

    def _given_up(self, o: SceneObject) -> bool:
        return any(c == o.object_class and math.hypot(o.x - x, o.z - z) <= GIVEN_UP_M for c, x, z in self.given_up)

    def give_up(self, oid: str) -> None:
        """Leave the instance oid out from here on (kept in this belief's objects until the next
        inventory: the running plan may still name it)."""
        o = self.objects.get(oid)
        if o is not None:
            self.given_up.append((o.object_class, o.x, o.z))

    def alternatives(self, oid: str) -> list[SceneObject]:
        """The other mapped instances of oid's class, but those given up on."""
        o = self.objects.get(oid)
        if o is None:
            return []
        same = (x for x in self.objects.values() if x.object_class == o.object_class and x.id != oid)
        return [x for x in same if not self._given_up(x)]

    def move(self, oid: str, rid: str) -> None:
        """Object oid is where receptacle rid is (both map ids, no slice suffix)."""
        o, r = self.objects.get(oid), self.objects.get(rid)
        if o is not None and r is not None:
            o.x, o.y, o.z, o.parent_id = r.x, r.y, r.z, r.id

    def container_of(self, sid: str) -> SceneObject | None:
        """The receptacle this controller put the plan argument in, when it did (a slice
        placeholder is the piece it put there, not the others where the whole was)."""
        rid = self.placed.get(sid.partition("|")[0])
        return self.objects.get(rid) if rid else None

    def put_down_others(self, sid: str, object_class: str) -> list[tuple[float, float, float]]:
        """Where the things of this class that this controller put down lie (x, z, radius), but
        for sid itself."""
        return [p for other, p in self.put_down.items() if other != sid and self.class_of(other) == object_class]

    def put_into(self, rid: str) -> list[tuple[float, float]]:
        """Where the things this controller put in receptacle rid lie (x, z): a second one goes
        to the same receptacle, not to another one the map took for part of it."""
        base = rid.partition("|")[0]
        return [(x, z) for sid, (x, z, _r) in self.put_down.items() if self.placed.get(sid.partition("|")[0]) == base]

    def class_of(self, sid: str) -> str:
        """The class of a plan argument (a slice placeholder's is its piece's)."""
        base, _, piece = sid.partition("|")
        o = self.objects.get(base)
        return piece or (o.object_class if o is not None else base.split("_")[0])

    def target_of(self, sid: str) -> tuple[str, tuple[float, float, float]]:
        """(class, mapped position) of a plan argument; a slice placeholder `<id>|<Class>` is a
        piece of that class where the whole was; a receptacle this controller put things in is
        where it put the last one (the noisy map makes one instance of two cabinets side by side,
        and the second of two soap bottles went into the other cabinet), one it opened is where
        it opened it."""
        base, _, piece = sid.partition("|")
        o = self.objects.get(base)
        if o is None:
            raise StepFailed(f"{sid} is not on the map")
        if not piece and (earlier := self.put_into(base)):
            return o.object_class, (earlier[-1][0], o.y, earlier[-1][1])
        if not piece and base in self.opened_at:
            x, z = self.opened_at[base]
            return o.object_class, (x, o.y, z)
        return (piece or o.object_class), (o.x, o.y, o.z)

    def acted(self, action: str, args: tuple[str, ...]) -> None:
        """What a successful plan step changed."""
        if action == "PickupObject":
            self.holding = args[0]
            self.placed.pop(args[0].partition("|")[0], None)
            self.put_down.pop(args[0], None)
        elif action == "PutObject":
            self.holding = ""
            oid, rid = args[0].partition("|")[0], args[1].partition("|")[0]
            self.placed[oid] = rid
            self.move(oid, rid)
        elif action == "OpenObject":
            self.opened.add(args[0])
        elif action == "CloseObject":
            self.opened.discard(args[0])

    def scene(self, p: Pose) -> Scene:
        """The planner's view of the scene, with the agent at pose p: copies of the objects (a
        later move changes this belief's, not the scene given), and what is in hand where the
        agent is when the map has not got it."""
        objects = [dataclasses.replace(o) for o in self.objects.values()]
        if self.holding and self.holding not in self.objects:
            cls = self.holding.split("_")[0]
            objects.append(SceneObject(self.holding, cls, float(p.x), float(p.y), float(p.z)))
        agent = Pose(float(p.x), float(p.y), float(p.z), float(p.rotation), float(p.horizon))
        return Scene(objects, holding_id=self.holding, agent=agent)


def grounding_classes(inventory: Sequence[SceneObject], pickupable: frozenset[str]) -> tuple[str, ...]:
    """Scene classes for parsing: the furniture and receptacles mapped (these are seen when
    they are there), and every pickupable class at least twice, since small things may be out of
    sight (inside a closed fridge) and must not be ruled out; as often as it was mapped when that
    is more (the parser weighs candidates by their instance counts). While no lamp is mapped,
    both kinds stay possible: a lamp in a dark corner is often seen last, and ruling lamps out
    turned look-at goals into pick-and-place ones (the search then looks for the lamp). While no
    cabinet is mapped and a counter is, cabinets stay possible too: wall cabinets hang above the
    counters, above every exploring view (those look down), and ruling them out turned "put it in
    the cabinet" into a drawer or the microwave (the search looks along the counters for them)."""
    fixed = {o.object_class for o in inventory} - pickupable
    if not fixed & LAMPS:
        fixed |= LAMPS
    if "CounterTop" in fixed:
        fixed.add("Cabinet")
    fixed = sorted(fixed)
    mapped = Counter(o.object_class for o in inventory if o.object_class in pickupable)
    return tuple(fixed) + tuple(c for c in sorted(pickupable) for _ in range(max(2, mapped[c])))
