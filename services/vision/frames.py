"""What the vision service accepts from the bus, checked before anything is allocated for it,
and the bounded set of maps it keeps (one per robot and episode, least recently used evicted).

A CameraFrame comes from any bus peer: its arrays are only used when their dtypes are on an
allow-list and their shapes are the camera's, its ids are bounded, its names are short and
match the key it was published on. A refusal names its reason (`FrameRejected.reason`, the
label of the drop metric)."""

from __future__ import annotations

import math
import re
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Generic, TypeVar

import numpy as np

from ..common.camera import MAX_DEPTH_WIRE_UNIT_M
from ..common.codec import MAX_CONTAINER_LEN
from ..common.config import MAX_CLASS_NAME_CHARS, NAME_PATTERN
from ..common.messages import CameraFrame

NAME = re.compile(NAME_PATTERN)  # robot and episode names
MAX_INSTANCE_ID = 1 << 21  # far above any scene's ids and the noisy perception's split ids (2^20 + id)
MAX_CLASSES_PER_FRAME = MAX_CONTAINER_LEN  # the bus's longest map: its decoder refuses more anyway
MAX_CLASS_NAME = MAX_CLASS_NAME_CHARS
MAX_DEPTH_M = 100.0
DEPTH_DTYPES = (np.float16, np.float32, np.float64, np.uint16)  # uint16: in the frame's depth_unit_m

ID_DTYPES = (np.uint8, np.uint16, np.uint32, np.int16, np.int32, np.int64)


class FrameRejected(ValueError):
    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def check_frame(frame: CameraFrame, key: str, width: int, height: int) -> None:
    """Raise FrameRejected unless the frame is one a camera of this size can have sent on key
    (`htnlift/<robot>/camera/frame`)."""
    if not isinstance(frame.robot, str) or not NAME.match(frame.robot):
        raise FrameRejected("bad_name", "robot name")
    if not isinstance(frame.episode_id, str) or not NAME.match(frame.episode_id):
        raise FrameRejected("bad_name", "episode id")
    parts = key.split("/")
    if len(parts) != 4 or parts[1] != frame.robot:
        raise FrameRejected("wrong_key", f"robot {frame.robot!r} published on {key!r}")
    if not isinstance(frame.step, int) or not 0 <= frame.step < 1 << 31:
        raise FrameRejected("bad_step", "step out of range")
    pose = frame.pose
    values = [getattr(pose, a, None) for a in ("x", "y", "z", "rotation", "horizon")]
    if not all(isinstance(v, (int, float)) and math.isfinite(v) and abs(v) < 1e4 for v in values):
        raise FrameRejected("bad_pose", "pose values must be finite numbers")
    for name, arr, dtypes in (("depth", frame.depth, DEPTH_DTYPES), ("instance_ids", frame.instance_ids, ID_DTYPES)):
        if not isinstance(arr, np.ndarray) or arr.dtype.type not in dtypes:
            raise FrameRejected("bad_dtype", f"{name} must be an array of {', '.join(d.__name__ for d in dtypes)}")
        if arr.shape != (height, width):
            raise FrameRejected("bad_shape", f"{name} is {arr.shape}, the camera's frames are {(height, width)}")
    unit = frame.depth_unit_m
    if frame.depth.dtype == np.uint16:
        if not isinstance(unit, float) or not 0 < unit <= MAX_DEPTH_WIRE_UNIT_M:
            raise FrameRejected("bad_depth_unit", f"a uint16 depth's unit must be in (0, {MAX_DEPTH_WIRE_UNIT_M}] m")
    elif unit != 1.0:
        raise FrameRejected("bad_depth_unit", "a float depth is in metres: its unit must be 1.0")
    ids = frame.instance_ids
    if ids.size and (int(ids.min()) < 0 or int(ids.max()) >= MAX_INSTANCE_ID):
        raise FrameRejected("bad_id", f"instance ids must be in [0, {MAX_INSTANCE_ID})")
    classes = frame.classes
    if not isinstance(classes, dict) or len(classes) > MAX_CLASSES_PER_FRAME:
        raise FrameRejected("bad_classes", f"classes must be a map of at most {MAX_CLASSES_PER_FRAME} entries")
    for inst, cls in classes.items():
        if not isinstance(inst, int) or not 0 <= inst < MAX_INSTANCE_ID:
            raise FrameRejected("bad_id", "a class's instance id is out of range")
        if not isinstance(cls, str) or len(cls) > MAX_CLASS_NAME:
            raise FrameRejected("bad_classes", "class names are short strings")


def clean_depth(depth: np.ndarray, unit_m: float = 1.0) -> np.ndarray:
    """float32 depth in metres with missing (NaN, inf, negative or beyond range) read as no
    return (0); an integer depth (a checked frame's uint16) is scaled by its unit first."""
    d = depth.astype(np.float32, copy=True)
    if unit_m != 1.0:
        d *= np.float32(unit_m)
    d[~np.isfinite(d) | (d < 0) | (d > MAX_DEPTH_M)] = 0.0
    return d


V = TypeVar("V")


class TimeBudget:
    """Seconds of work to spend: refilled at `share` of the clock's time, at most `burst_s` kept.
    Work is spent after it is done (measured), so a budget can run a frame's cost into debt, and
    what follows waits the longer. Not thread-safe: the caller holds its lock."""

    def __init__(self, share: float, burst_s: float = 1.0, clock: Callable[[], float] = time.monotonic):
        self.share, self.burst_s, self.clock = max(share, 0.0), burst_s, clock
        self._left, self._at = burst_s, clock()

    def available(self) -> bool:
        now = self.clock()
        self._left = min(self.burst_s, self._left + (now - self._at) * self.share)
        self._at = now
        return self._left > 0 and self.share > 0

    def spend(self, seconds: float) -> None:
        self._left -= seconds


class MapTable(Generic[V]):
    """The vision service's maps, one per (robot, episode): at most `capacity`, each dropped
    after `idle_s` without use. Which map goes to make room, and which new one is refused:

    - a listed robot's map used within `protect_s` is never evicted, by anyone's new map, its
      own robot's new episode included (a robot's name is on every bus key, so a peer that
      spoofs it must not end its running episode); a new map that would need one is refused;
    - a robot keeps at most `per_robot` maps: its own least recent go first, unless protected;
    - the maps of robots not listed (not in fleet.robots, nor the stack's own robot) are never
      protected, are at most `max_unlisted` (0: refused), and are the first to go for a listed
      robot's new map, so invented names cannot fill the table against the listed ones.

    Not thread-safe: the caller holds its lock."""

    def __init__(
        self,
        capacity: int,
        idle_s: float,
        *,
        protect_s: float,
        per_robot: int,
        listed: Callable[[str], bool],
        max_unlisted: int,
        clock: Callable[[], float] = time.monotonic,
    ):
        if capacity < 1:
            raise ValueError("capacity must be at least 1")
        self.capacity, self.idle_s, self.protect_s = capacity, idle_s, protect_s
        self.per_robot, self.listed, self.max_unlisted, self.clock = max(per_robot, 1), listed, max_unlisted, clock
        self._items: OrderedDict[tuple[str, str], tuple[V, float]] = OrderedDict()
        self.evicted = 0

    def get(self, key: tuple[str, str]) -> V | None:
        item = self._items.get(key)
        if item is None:
            return None
        self._items[key] = (item[0], self.clock())
        self._items.move_to_end(key)
        return item[0]

    def peek(self, key: tuple[str, str]) -> V | None:
        item = self._items.get(key)
        return None if item is None else item[0]

    def pop(self, key: tuple[str, str]) -> V | None:
        item = self._items.pop(key, None)
        return None if item is None else item[0]

    def keys(self) -> list[tuple[str, str]]:
        """Least recently used first."""
        return list(self._items)

    def __len__(self) -> int:
        return len(self._items)

    def _protected(self, key: tuple[str, str], used: float, now: float) -> bool:
        return self.listed(key[0]) and now - used < self.protect_s

    def _drop(self, key: tuple[str, str]) -> None:
        del self._items[key]
        self.evicted += 1

    def expire(self) -> None:
        now = self.clock()
        while self._items:
            key, (_, used) = next(iter(self._items.items()))
            if now - used < self.idle_s:
                break
            self._drop(key)

    def admit(self, key: tuple[str, str]) -> str:
        """Make room for a new map under key: "" when there is room now (put it), else why it is
        refused ("unknown_robot", "robot_busy": the robot's own maps are all in use, "no_room":
        every map is); nothing protected was evicted for it."""
        self.expire()
        if key in self._items:
            return ""
        robot, now = key[0], self.clock()
        listed = self.listed(robot)
        if not listed and self.max_unlisted < 1:
            return "unknown_robot"
        own = [(k, used) for k, (_, used) in self._items.items() if k[0] == robot]
        excess = len(own) - (self.per_robot - 1)
        for k, used in own:  # least recent first: once one is protected, so are the rest
            if excess <= 0 or self._protected(k, used, now):
                break
            self._drop(k)
            excess -= 1
        if excess > 0:
            return "robot_busy"
        if not listed:
            unlisted = [k for k in self._items if not self.listed(k[0])]
            for k in unlisted[: max(0, len(unlisted) - self.max_unlisted + 1)]:
                self._drop(k)
        while len(self._items) >= self.capacity:
            victim = next((k for k in self._items if not self.listed(k[0])), None)
            if victim is None:
                k, (_, used) = next(iter(self._items.items()))
                victim = None if self._protected(k, used, now) else k
            if victim is None:
                return "no_room"
            self._drop(victim)
        return ""

    def put(self, key: tuple[str, str], value: V) -> None:
        """Keep value under key (after admit said there is room)."""
        self._items[key] = (value, self.clock())
        self._items.move_to_end(key)
