"""The formal goal: what an instruction asks for, in ALFRED's terms. One type for the whole
stack, with its conversions: from a trajectory's `pddl_params` (the truth), to and from the
`FormalGoal` proto (the wire form), and to the six fields a parse is scored on."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from .alfred.records import PddlParams

# the sliced pieces' class (ALFRED's rule): AppleSliced, but an egg cracks
SLICED_CLASS = {"Egg": "EggCracked"}
FIELDS = ("task_type", "object", "parent", "mrecep", "toggle", "sliced")


def sliced_class(cls: str) -> str:
    return SLICED_CLASS.get(cls, f"{cls}Sliced")


@dataclass(frozen=True)
class FormalGoal:
    task_type: str
    object: str
    parent: str = ""
    mrecep: str = ""
    toggle: str = ""
    sliced: bool = False
    m_name: str = ""  # the dissertation's Action(object, location) form
    m_args: tuple[str, ...] = field(default=())
    confidence: float = 1.0  # 0..1; low values flag an unreliable parse

    @classmethod
    def from_pddl(cls, task_type: str, p: PddlParams) -> FormalGoal:
        return cls(task_type, p.object_target, p.parent_target, p.mrecep_target, p.toggle_target, bool(p.object_sliced))

    @classmethod
    def from_trajectory(cls, traj: Any) -> FormalGoal:
        """The ground truth of a demonstration."""
        return cls.from_pddl(traj.task_type, traj.pddl_params)

    @classmethod
    def from_proto(cls, pb: Any) -> FormalGoal:
        return cls(
            pb.task_type,
            pb.object,
            pb.parent,
            pb.mrecep,
            pb.toggle,
            bool(pb.sliced),
            pb.m_name,
            tuple(pb.m_args),
            float(pb.confidence),
        )

    def to_proto(self) -> Any:
        from .pb import common_pb2

        return common_pb2.FormalGoal(
            task_type=self.task_type,
            object=self.object,
            parent=self.parent,
            mrecep=self.mrecep,
            toggle=self.toggle,
            sliced=self.sliced,
            m_name=self.m_name,
            m_args=list(self.m_args),
            confidence=self.confidence,
        )

    def fields(self) -> dict[str, Any]:
        """The six fields a parse is scored on (ALFRED's pddl_params)."""
        return {name: getattr(self, name) for name in FIELDS}

    @property
    def object_class(self) -> str:
        """The class the goal conditions ask for: the sliced pieces' when sliced."""
        return sliced_class(self.object) if self.sliced else self.object


def as_proto(goal: Any) -> Any:
    """The wire form of a goal given as either type."""
    return goal.to_proto() if isinstance(goal, FormalGoal) else goal
