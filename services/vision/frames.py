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

from ..common.messages import CameraFrame

NAME = re.compile(r"^[A-Za-z0-9_.:-]{1,64}$")  # robot and episode names
MAX_INSTANCE_ID = 1 << 20  # far above any ALFRED scene's object count
MAX_CLASSES_PER_FRAME = 4096
MAX_CLASS_NAME = 64
MAX_DEPTH_M = 100.0
DEPTH_DTYPES = (np.float16, np.float32, np.float64)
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


def clean_depth(depth: np.ndarray) -> np.ndarray:
    """float32 depth with missing (NaN, inf, negative or beyond range) read as no return (0)."""
    d = depth.astype(np.float32, copy=True)
    d[~np.isfinite(d) | (d < 0) | (d > MAX_DEPTH_M)] = 0.0
    return d


K = TypeVar("K")
V = TypeVar("V")


class BoundedMaps(Generic[K, V]):
    """At most `capacity` values, each dropped after `idle_s` without use; the least recently
    used goes first, but never one used within `protect_s`: then the new value is refused
    instead (put returns False), so values nobody uses (a peer inventing keys) cannot evict one
    in use. Not thread-safe: the caller holds its lock."""

    def __init__(
        self, capacity: int, idle_s: float, clock: Callable[[], float] = time.monotonic, protect_s: float = 0.0
    ):
        if capacity < 1:
            raise ValueError("capacity must be at least 1")
        self.capacity, self.idle_s, self.clock, self.protect_s = capacity, idle_s, clock, protect_s
        self._items: OrderedDict[K, tuple[V, float]] = OrderedDict()
        self.evicted = 0

    def get(self, key: K) -> V | None:
        item = self._items.get(key)
        if item is None:
            return None
        self._items[key] = (item[0], self.clock())
        self._items.move_to_end(key)
        return item[0]

    def peek(self, key: K) -> V | None:
        item = self._items.get(key)
        return None if item is None else item[0]

    def put(self, key: K, value: V) -> bool:
        """Keep value under key; False (nothing changed) when making room would evict a value
        used within protect_s."""
        self.expire()
        now = self.clock()
        while len(self._items) >= self.capacity and key not in self._items:
            _, used = next(iter(self._items.values()))
            if now - used < self.protect_s:
                return False
            self._items.popitem(last=False)
            self.evicted += 1
        self._items[key] = (value, now)
        self._items.move_to_end(key)
        return True

    def evictable(self) -> bool:
        """Whether a new key would find room (asked before a value is made for it)."""
        self.expire()
        if len(self._items) < self.capacity:
            return True
        _, used = next(iter(self._items.values()))
        return self.clock() - used >= self.protect_s

    def keys(self) -> list[K]:
        """Least recently used first."""
        return list(self._items)

    def pop(self, key: K) -> V | None:
        item = self._items.pop(key, None)
        return None if item is None else item[0]

    def expire(self) -> None:
        now = self.clock()
        while self._items:
            key, (_, used) = next(iter(self._items.items()))
            if now - used < self.idle_s:
                break
            del self._items[key]
            self.evicted += 1

    def __len__(self) -> int:
        return len(self._items)
