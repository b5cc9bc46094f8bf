"""The agent's interface to the world: actions in; frames, pose and action results out.

It is all a runtime agent (the controller) gets. It keeps the world in a closure-held
attribute the agent has no business reading, exposes no state, object ids or goal, and
targets interactions by a pixel of the current frame or an instance id of its segmentation,
the way a robot would point at what it sees."""

from __future__ import annotations

from ..common.camera import DEPTH_WIRE_UNIT_M, Intrinsics
from ..common.contracts import Observation, Pose
from .perception import NoisyPerception
from .render import Renderer
from .world import ACTIONS, INTERACT_ACTIONS, World


class AgentInterface:
    """Step the world as a robot would. `render=False` gives pose and results only (fast)."""

    def __init__(self, world: World, render: bool = True, perception: NoisyPerception | None = None):
        self.__world = world  # name-mangled: not part of the agent's view
        self.__renderer = Renderer(world)
        self.render = render
        self.__perception = perception  # the robot's own sensing; None: the simulator's depth and segmentation
        self.intrinsics: Intrinsics = world.intr
        self._last = self._observe("", True, "")

    def _observe(self, action: str, success: bool, reason: str) -> Observation:
        st = self.__world.state
        a = st.agent
        frame = self.__renderer.render() if self.render else None
        depth, ids, classes = (frame.depth, frame.instance_ids, dict(frame.classes)) if frame else (None, None, {})
        if frame and self.__perception is not None:
            depth, ids, classes = self.__perception.sense(st.steps, depth, ids, classes)
        return Observation(
            step=st.steps,
            pose=Pose(a.x, a.y, a.z, a.rotation, a.horizon),
            depth=depth,
            instance_ids=ids,
            classes=classes,
            action=action,
            success=success,
            reason=reason,
            holding=st.holding is not None,
            depth_unit_m=self.__perception.depth_unit_m if self.__perception is not None else DEPTH_WIRE_UNIT_M,
        )

    @property
    def last(self) -> Observation:
        return self._last

    @property
    def steps(self) -> int:
        return self.__world.state.steps

    @property
    def failures(self) -> int:
        return self.__world.state.failures

    def act(self, action: str, pixel: tuple[int, int] | None = None, instance: int | None = None) -> Observation:
        """Apply a primitive action. Interactions need a target: a (row, col) pixel of the
        current frame or an instance id of its segmentation."""
        if action not in ACTIONS:
            raise ValueError(f"unknown action {action!r}; actions are {', '.join(ACTIONS)}")
        object_id = ""
        if action in INTERACT_ACTIONS:
            if not self.render:
                raise ValueError(
                    "interaction targets are pixels or instances of a frame: create the interface with render=True"
                )
            if pixel is not None:
                object_id = self.__renderer.object_at(int(pixel[0]), int(pixel[1])) or ""
            elif instance is not None:
                object_id = self.__renderer.object_of_instance(int(instance)) or ""
            if not object_id:
                st = self.__world.state
                st.steps += 1
                st.failures += 1
                self._last = self._observe(action, False, "no-object-at-target")
                return self._last
        result = self.__world.step(
            action, object_id=object_id, receptacle_id=object_id if action == "PutObject" else ""
        )
        self._last = self._observe(action, result.success, result.reason)
        return self._last
