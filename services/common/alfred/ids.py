"""THOR object ids: `Type|x|y|z` (position at scene start, two decimals with sign), with a
suffix for parts: `Sink|..|SinkBasin`, `Apple|..|AppleSliced_3`."""

from __future__ import annotations


def format_id(cls: str, x: float, y: float, z: float) -> str:
    return f"{cls}|{x:+06.2f}|{y:+06.2f}|{z:+06.2f}"


def class_of(object_id: str) -> str:
    """The object class an id denotes: the part's class for compound ids."""
    parts = object_id.split("|")
    if len(parts) > 4:
        return parts[4].split("_", 1)[0]
    return parts[0]


def pivot_of(object_id: str) -> tuple[float, float, float]:
    parts = object_id.split("|")
    if len(parts) < 4:
        raise ValueError(f"not a THOR object id: {object_id!r}")
    return float(parts[1]), float(parts[2]), float(parts[3])


def same_object(a: str, b: str, tolerance_m: float = 0.011) -> bool:
    """Two ids of one object: ids round positions to two decimals (and write -0.00 as 00.00)."""
    if not a or not b or class_of(a) != class_of(b) or a.count("|") != b.count("|"):
        return False
    if a == b:
        return True
    try:
        close = max(abs(x - y) for x, y in zip(pivot_of(a), pivot_of(b))) <= tolerance_m
    except ValueError:
        return False
    return close and suffix_of(a) == suffix_of(b)


def suffix_of(object_id: str) -> str:
    parts = object_id.split("|")
    return "|".join(parts[4:])
