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


def suffix_of(object_id: str) -> str:
    parts = object_id.split("|")
    return "|".join(parts[4:])
