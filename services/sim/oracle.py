"""The evaluator's side of the world: full state, ground-truth scene descriptions, goal
scoring, and teleporting (plan-eval's navigation). A runtime agent gets only
`agent.AgentInterface`, which holds no reference to this."""

from __future__ import annotations

import math

from ..common.contracts import Pose, Scene, SceneObject
from ..common.goal import FormalGoal
from .goals import GoalScore, goal_conditions
from .knowledge import GRID_M
from .world import World


class Oracle:
    def __init__(self, world: World, goal: FormalGoal):
        self._world = world
        self.goal = goal

    @property
    def world(self) -> World:
        return self._world

    def score(self) -> GoalScore:
        return goal_conditions(self.goal, self._world)

    def scene_description(self) -> Scene:
        """Every object with its true position and the receptacle it is in or on."""
        w = self._world
        a = w.state.agent
        return Scene(
            [
                SceneObject(
                    o.id,
                    o.cls,
                    float(o.pos[0]),
                    float(o.pos[1]),
                    float(o.pos[2]),
                    parent_id=o.parent or "",
                    is_open=bool(o.is_open),
                    is_on=bool(o.is_on),
                )
                for o in w.state.objects.values()
            ],
            holding_id=w.state.holding or "",
            agent=Pose(float(a.x), float(a.y), float(a.z), float(a.rotation), float(a.horizon)),
        )

    def teleport_to_view(self, object_id: str, max_range: float | None = None) -> bool:
        """Put the agent on a reachable cell from which the object is visible (nearest first)."""
        w = self._world
        o = w.state.objects.get(object_id)
        if o is None:
            return False
        reach = max_range if max_range is not None else w.ontology.visibility_m
        a = w.state.agent
        saved = (a.x, a.z, a.rotation, a.horizon)
        cells = sorted(w.know.reachable, key=lambda c: math.hypot(c[0] * GRID_M - o.pos[0], c[1] * GRID_M - o.pos[2]))
        for cx, cz in cells[:16]:
            a.x, a.z = cx * GRID_M, cz * GRID_M
            yaw = math.degrees(math.atan2(o.pos[0] - a.x, o.pos[2] - a.z))
            a.rotation = (round(yaw / 90) * 90) % 360
            for h in (30, 45, 60, 15, 0, -15, -30):
                a.horizon = h
                if w.visible(o) and w.distance(o) <= reach:
                    return True
        a.x, a.z, a.rotation, a.horizon = saved
        return False
