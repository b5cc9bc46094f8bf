"""The evaluator's side of the world: full state, ground-truth scene descriptions and goal
scoring. A runtime agent gets only `agent.AgentInterface`, which holds no reference to this."""
from __future__ import annotations

from dataclasses import dataclass

from .goals import GoalScore, GoalSpec, goal_conditions
from .world import World


@dataclass(frozen=True)
class OracleObject:
    id: str
    cls: str
    x: float
    y: float
    z: float
    parent_id: str
    is_open: bool
    is_on: bool


class Oracle:
    def __init__(self, world: World, goal: GoalSpec):
        self._world = world
        self.goal = goal

    @property
    def world(self) -> World:
        return self._world

    def score(self) -> GoalScore:
        return goal_conditions(self.goal, self._world)

    def scene(self) -> list[OracleObject]:
        """Every object with its true position and the receptacle it is in or on."""
        out = []
        for o in self._world.state.objects.values():
            out.append(OracleObject(o.id, o.cls, *map(float, o.pos), o.parent or "", o.is_open, o.is_on))
        return out

    def holding(self) -> str:
        return self._world.state.holding or ""
