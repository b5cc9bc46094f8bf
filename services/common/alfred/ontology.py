"""ALFRED's ontology: classes, receptacle compatibility, affordances, agent constants."""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path

from .ids import class_of

# The ontology's Toggleable lists the goal toggle targets (lamps); THOR toggles these too.
TOGGLEABLE_EXTRA = frozenset(
    {
        "Faucet",
        "Microwave",
        "StoveKnob",
        "Toaster",
        "CoffeeMachine",
        "LightSwitch",
        "Television",
        "Laptop",
        "Candle",
        "CellPhone",
    }
)


@dataclass(frozen=True)
class Ontology:
    objects: frozenset[str]
    receptacles: frozenset[str]
    movable_receptacles: frozenset[str]
    openable: frozenset[str]
    receptacle_objects: dict[str, frozenset[str]]  # receptacle class -> object classes it accepts
    affordances: dict[str, frozenset[str]]  # Heatable, Coolable, Cleanable, Toggleable, Sliceable
    goals: tuple[str, ...]
    step_m: float
    horizon_step_deg: float
    rotate_step_deg: float
    camera_height_offset_m: float
    visibility_m: float
    frame_w: int
    frame_h: int
    train_scenes: frozenset[int]
    test_scenes: frozenset[int]

    def accepts(self, receptacle_cls: str, object_cls: str) -> bool:
        return object_cls in self.receptacle_objects.get(receptacle_cls, frozenset())

    def can(self, affordance: str, cls: str) -> bool:
        return cls in self.affordances.get(affordance, frozenset())

    def toggleable(self, cls: str) -> bool:
        return self.can("Toggleable", cls) or cls in TOGGLEABLE_EXTRA

    @cached_property
    def world_classes(self) -> frozenset[str]:
        """Every class a scene can hold: objects, receptacles, sliced pieces, and THOR's
        toggleables the lists leave out (Faucet)."""
        sliced = {f"{c}Sliced" for c in self.affordances.get("Sliceable", ())} | {"EggCracked"}
        return frozenset(
            self.objects | self.receptacles | sliced | (TOGGLEABLE_EXTRA - {"Television", "Laptop"}) | {"Faucet"}
        )

    @cached_property
    def pickupable(self) -> frozenset[str]:
        return frozenset(o for objs in self.receptacle_objects.values() for o in objs)


def _parse(data: dict, source: str) -> Ontology:
    try:
        return Ontology(
            objects=frozenset(data["OBJECTS"]),
            receptacles=frozenset(data["RECEPTACLES"]),
            movable_receptacles=frozenset(data["MOVABLE_RECEPTACLES"]),
            openable=frozenset(data["OPENABLE_CLASS_LIST"]),
            receptacle_objects={k: frozenset(v) for k, v in data["VAL_RECEPTACLE_OBJECTS"].items()},
            affordances={k: frozenset(v) for k, v in data["VAL_ACTION_OBJECTS"].items()},
            goals=tuple(data["GOALS"]),
            step_m=float(data["AGENT_STEP_SIZE"]),
            horizon_step_deg=float(data["AGENT_HORIZON_ADJ"]),
            rotate_step_deg=float(data["AGENT_ROTATE_ADJ"]),
            camera_height_offset_m=float(data["CAMERA_HEIGHT_OFFSET"]),
            visibility_m=float(data["VISIBILITY_DISTANCE"]),
            frame_w=int(data["SCREEN_WIDTH"]),
            frame_h=int(data["SCREEN_HEIGHT"]),
            train_scenes=frozenset(data["TRAIN_SCENE_NUMBERS"]),
            test_scenes=frozenset(data["TEST_SCENE_NUMBERS"]),
        )
    except KeyError as exc:
        raise ValueError(f"{source}: missing field {exc.args[0]}") from None


@lru_cache(maxsize=4)
def load_ontology(alfred_root: Path) -> Ontology:
    path = Path(alfred_root) / "ontology.json"
    try:
        return _parse(json.loads(path.read_text()), str(path))
    except FileNotFoundError:
        raise FileNotFoundError(
            f"ALFRED ontology not found at {path} (set --alfred-root or HTNLIFT_ALFRED_ROOT)"
        ) from None


def puts_beyond_lists(traj, ontology: Ontology) -> set[tuple[str, str]]:
    """The (object class, receptacle class) pairs the expert's low-level actions put that the
    ontology's lists leave out: the lists are for sampling goals, and miss where a knife is put
    down after slicing (14 train demonstrations put the butter knife in the fridge the slice
    then went to)."""
    pairs: set[tuple[str, str]] = set()
    held = None
    for a in traj.low_actions:
        if a.action == "PickupObject":
            held = class_of(a.object_id)
        elif a.action == "PutObject" and held:
            pair = (held, class_of(a.receptacle_object_id))
            if not ontology.accepts(pair[1], pair[0]):
                pairs.add(pair)
    return pairs
