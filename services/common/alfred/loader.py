"""Finding and loading trajectories. Never reads the goal off a path: held-out splits use
opaque directory names."""

from __future__ import annotations

import hashlib
import json
import os
import threading
from collections.abc import Iterator
from pathlib import Path

from .records import FieldError, Trajectory

TRAJ_FILE = "traj_data.json"


class AlfredFormatError(ValueError):
    """A trajectory file that cannot be used; the message names the file and the field."""

    def __init__(self, path: Path | str, problem: str, field: str = "") -> None:
        super().__init__(f"{path}: {problem}")
        self.path, self.field = str(path), field


def find_trajectories(data_dir: Path | str) -> list[Path]:
    """Every traj_data.json below data_dir, at any depth, in a stable order."""
    root = Path(data_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"data directory not found: {root}")
    found = []
    for dirpath, dirnames, filenames in os.walk(root, followlinks=True):
        dirnames.sort()
        if TRAJ_FILE in filenames:
            found.append(Path(dirpath) / TRAJ_FILE)
    return sorted(found)


def load_trajectory(path: Path | str) -> Trajectory:
    path = Path(path)
    if path.is_dir():
        path = path / TRAJ_FILE
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise AlfredFormatError(path, "file not found") from None
    except json.JSONDecodeError as exc:
        raise AlfredFormatError(path, f"not valid JSON ({exc.msg} at line {exc.lineno})") from None
    try:
        return Trajectory.parse(data, str(path))
    except FieldError as exc:
        raise AlfredFormatError(path, f"field {exc}", exc.path) from None


def iter_trajectories(data_dir: Path | str, limit: int | None = None) -> Iterator[Trajectory]:
    for i, path in enumerate(find_trajectories(data_dir)):
        if limit is not None and i >= limit:
            return
        yield load_trajectory(path)


# data_hash's answers in this process, keyed by the files' names, sizes and modification times:
# a command asks for a split's hash several times (each cache key), and reading every file took a
# second each time. A file rewritten in place keeps neither its size nor its mtime_ns.
_HASHES: dict[tuple, str] = {}
_HASHES_KEPT = 16
_MEMO_LOCK = threading.Lock()  # data_hash and floor_plan_of: services ask from their request threads


def data_hash(data_dir: Path | str) -> str:
    """A content hash of every trajectory under data_dir (paths relative, bytes): the cache
    key of anything trained or derived from it."""
    root = Path(data_dir)
    paths = find_trajectories(root)
    stats = [p.stat() for p in paths]
    seen = (str(root.resolve()), tuple((str(p), st.st_size, st.st_mtime_ns) for p, st in zip(paths, stats)))
    with _MEMO_LOCK:
        known = _HASHES.get(seen)
    if known is not None:
        return known
    h = hashlib.sha256()
    for path in paths:
        h.update(str(path.relative_to(root)).encode())
        h.update(hashlib.sha256(path.read_bytes()).digest())
    digest = h.hexdigest()
    with _MEMO_LOCK:
        while len(_HASHES) >= _HASHES_KEPT:
            _HASHES.pop(next(iter(_HASHES)))
        _HASHES[seen] = digest
    return digest


# floor_plan_of's answers in this process, keyed by a file's path, size and modification time: the
# floor-plan holdout asks every train trajectory's floor plan several times per command
_FLOOR_PLANS: dict[tuple, str] = {}
_FLOOR_PLANS_KEPT = 1 << 16  # train has 6574; a bound, not a size


def floor_plan_of(path: Path | str) -> str:
    """A trajectory's floor plan (scene.floor_plan), read without parsing the rest of it."""
    path = Path(path)
    if path.is_dir():
        path = path / TRAJ_FILE
    try:
        st = path.stat()
    except FileNotFoundError:
        raise AlfredFormatError(path, "file not found") from None
    seen = (str(path), st.st_size, st.st_mtime_ns)
    with _MEMO_LOCK:
        known = _FLOOR_PLANS.get(seen)
    if known is not None:
        return known
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise AlfredFormatError(path, f"not valid JSON ({exc.msg} at line {exc.lineno})") from None
    scene = data.get("scene") if isinstance(data, dict) else None
    plan = scene.get("floor_plan") if isinstance(scene, dict) else None
    if not isinstance(plan, str):
        raise AlfredFormatError(path, "field scene.floor_plan: missing or not a string", "scene.floor_plan")
    with _MEMO_LOCK:
        if len(_FLOOR_PLANS) >= _FLOOR_PLANS_KEPT:
            _FLOOR_PLANS.clear()
        _FLOOR_PLANS[seen] = plan
    return plan
