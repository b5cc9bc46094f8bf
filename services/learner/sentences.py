"""Methods as sentences for clustering (dissertation 5.1.4): the four variations, and
`structure`, ours: the action sequence with each argument replaced by the order in which its
instance first appears (A, B, C, ...), so that putting an object into something and then
picking that something up (a movable receptacle) reads differently from picking up a second
object of the same class (pick two) without naming any class or goal role."""

from __future__ import annotations

from .construct import HierarchicalMethod

VARIATIONS = ("full", "no_arguments", "no_subtasks", "neither", "structure", "relevant")


def as_words(s: str) -> str:
    """A sentence as a neural encoder reads it: `PickupObject_A` as two words, not one token."""
    return s.replace("_", " ")


def sentence(m: HierarchicalMethod, variation: str) -> str:
    head = [m.m_name]
    if variation in ("full", "no_subtasks"):
        head += list(m.m_args)
    parts = []
    if variation == "structure":
        return " ".join(head + _structure(m))
    if variation == "relevant":
        return " ".join(_relevant(m))
    for s in m.subtasks:
        parts.append(s.m_name)
        if variation in ("full", "no_subtasks"):
            parts += list(s.m_args)
        if variation in ("full", "no_arguments"):
            for t in s.subtasks:
                parts.append(t.s_name)
                if variation == "full":
                    parts += list(t.s_args)
    if variation not in VARIATIONS:
        raise ValueError(f"unknown variation {variation!r}; variations are {', '.join(VARIATIONS)}")
    return " ".join(head + parts)


def _structure(m: HierarchicalMethod) -> list[str]:
    letters: dict[str, str] = {}
    classes: dict[str, str] = {}

    def letter(oid: str) -> str:
        if not oid:
            return "_"
        key = "|".join(oid.split("|")[:4]) if oid.count("|") > 3 else oid
        if key not in letters:
            cls = oid.split("|")[0]
            same = classes.get(cls)
            # a second instance of a class already seen is marked as such (pick two)
            letters[key] = f"{same}2" if same else chr(ord("A") + len(classes) % 26)
            classes.setdefault(cls, letters[key])
        piece = "s" if oid.count("|") > 3 else ""
        return letters[key] + piece

    out = []
    for s in m.subtasks:
        if s.m_name == "GotoLocation":
            out.append("GotoLocation")
            continue
        out.append(s.m_name + "_" + "_".join(letter(i) for i in s.ids))
    return out


def _whole(oid: str) -> str:
    return "|".join(oid.split("|")[:4])


def _relevant(m: HierarchicalMethod) -> list[str]:
    """The steps the demonstration's final objects pass through, arguments abstracted to
    letters (a slice is its whole). Working back from the last step, a step is kept when it
    acts on an object already kept; a put is kept too when it puts a second object of a kept
    class where a kept object went (two of a kind), or into something later moved (a movable
    receptacle). A knife put down where the food later goes is not: sharing a place is not
    enough."""
    steps = [s for s in m.subtasks if s.m_name != "GotoLocation"]
    if not steps:
        return []
    held_at: list[str] = []
    held = ""
    for s in steps:  # what is in hand when each step starts
        held_at.append(held)
        if s.m_name == "PickupObject":
            held = s.ids[0]
        elif s.m_name == "PutObject":
            held = ""
    objects: set[str] = set()
    places: set[str] = set()
    last = steps[-1]
    if last.m_name == "PutObject":
        objects.add(_whole(last.ids[0]))
        places.add(_whole(last.ids[1]))
    else:
        places.update(_whole(i) for i in last.ids if i)
    if held_at[-1]:
        objects.add(_whole(held_at[-1]))
    kept = [last]
    for s in reversed(steps[:-1]):
        obj = _whole(s.ids[0]) if s.ids and s.ids[0] else ""
        relevant = obj in objects or obj in places
        if s.m_name == "PutObject" and not relevant:
            into = _whole(s.ids[1])
            kinds = {o.split("|")[0] for o in objects}
            relevant = (into in places and obj.split("|")[0] in kinds) or into in objects
        if relevant:
            objects.add(obj)
            if s.m_name == "PutObject":
                places.add(_whole(s.ids[1]))
            kept.append(s)
    kept.reverse()
    letters: dict[str, str] = {}
    first_of_class: dict[str, str] = {}

    def letter(oid: str) -> str:
        key = _whole(oid)
        if key not in letters:
            cls = key.split("|")[0]
            letters[key] = (
                f"{first_of_class[cls]}2" if cls in first_of_class else chr(ord("A") + len(first_of_class) % 26)
            )
            first_of_class.setdefault(cls, letters[key])
        return letters[key]

    return [s.m_name + "_" + "_".join(letter(i) for i in s.ids if i) for s in kept]
