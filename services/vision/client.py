"""The vision service as other services and tools reach it: `local_map` (an in-process map of
one episode, the default of every tool) or `RemoteMap` (the running service's map, fed with
camera frames over the bus); both satisfy `common.contracts.MapView`."""

from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING

import grpc
import numpy as np

from ..common.bus import camera_key
from ..common.camera import depth_to_wire, ids_to_wire
from ..common.contracts import SceneObject, ServiceError
from ..common.grid import GridFrame
from ..common.logs import clip
from ..common.messages import AgentPose, CameraFrame
from ..common.pb import vision_pb2, vision_pb2_grpc
from ..common.rpc import call, channel, link_of
from .spec import CONFIRMED, MapSpec

if TYPE_CHECKING:
    from .mapping import MapFeed

log = logging.getLogger("htnlift.vision.client")
# a map reset at an episode's end waits this long, once: a reset is a dictionary delete, and on a
# dead link a read's 10 s (and retries) added to the read that ended the episode took its report
# past the retry budget (21 s). One not reached is tried again before the next episode
RESET_TIMEOUT_S = 2.0
# a bus route to vision's frames missing this long is the link down, not a session reconnecting
ROUTE_GRACE_S = 0.5
# a reset failing so is final (the map is gone, or this caller may not reset it); any other
# failure may have left the map in vision, where (a robot's own maps in use,
# vision.max_episodes_per_robot) it refused the robot's next episodes until it idled out
RESET_FINAL = frozenset(
    {"NOT_FOUND", "PERMISSION_DENIED", "UNAUTHENTICATED", "INVALID_ARGUMENT", "UNIMPLEMENTED", "FAILED_PRECONDITION"}
)


def local_map(
    classes, start_xz: tuple[float, float], receptacles: frozenset[str], placeable: frozenset[str]
) -> MapFeed:
    """A map of one episode, centred on where the agent starts."""
    from .mapping import MapFeed, SemanticMap  # torch: only where the map is built in this process

    return MapFeed(SemanticMap(classes, start_xz), receptacles=receptacles, placeable=placeable)


class RemoteMap:
    """The vision service's map of this episode: frames go out on the bus; reads wait until the
    service has taken in every frame sent, so decisions see the same map as in-process. Every
    failure is a ServiceError naming vision (a restarted service has lost this episode's map:
    NOT_FOUND after frames were sent is one)."""

    def __init__(
        self,
        bus,
        vision_target: str,
        robot: str,
        episode_id: str,
        start_xz: tuple[float, float],
        sync_timeout_s: float = 20.0,
        retry_s: float = 15.0,
    ) -> None:
        self.bus, self.robot, self.episode_id = bus, robot, episode_id
        self.stub = vision_pb2_grpc.VisionStub(channel(vision_target))
        self.link = link_of(vision_target)  # one outage clock with the other services on its host
        self.key = vision_pb2.MapKey(robot=robot, episode_id=episode_id)
        spec = MapSpec()
        half = spec.extent_m / 2
        self.frame = GridFrame(start_xz[0] - half, start_xz[1] - half, spec.cell_m, spec.size)
        self.sent = 0
        self.seen = 0  # the most frames the service has said it took in
        self.sync_timeout_s, self.retry_s = sync_timeout_s, retry_s
        self.unreached: ServiceError | None = None  # Begin's failure to reach vision

    def _wait_for_route(self) -> None:
        """Wait (retry_s at most) until this bus session knows a subscriber of the frames: a
        frame published before (the session reconnecting, a robot's link just back) goes
        nowhere, and an episode whose first frames are lost waits for them until it fails. The
        session's own knowledge, which a put goes by, rather than a liveliness query of the
        services (1 s a query, and a service alive is not its subscription known here). A route
        missing past ROUTE_GRACE_S is the link not answering: the wait then runs on the link's
        outage clock with the calls to vision's host (a link cut after Begin had reported after
        this wait's own 15 s, 17 s after the cut, the link's clock never started)."""
        started = time.monotonic()
        deadline = started + self.retry_s
        key = camera_key(self.robot)
        unanswered = False
        while not self.bus.has_subscribers(key):
            now = time.monotonic()
            if not unanswered and self.link is not None and now - started >= ROUTE_GRACE_S:
                unanswered = True
                missing = ServiceError("vision", "UNAVAILABLE", "no route on the bus to its frames")
                deadline = min(deadline, self.link.failed(started, self.retry_s, missing))
            if now > deadline:
                raise ServiceError(
                    "vision",
                    "UNAVAILABLE",
                    f"not reachable on the bus (no route to its frames) within the link's {self.retry_s:g} s budget",
                )
            time.sleep(0.05)
        if unanswered:
            self.link.answered()

    def update(self, obs) -> None:
        if obs.depth is None:
            return
        if not self.sent:  # the episode's first frame: not before the bus can carry it to vision
            if self.unreached is not None:
                raise self.unreached
            self._wait_for_route()
        p = obs.pose
        self.bus.publish(
            camera_key(self.robot),
            CameraFrame(
                self.robot,
                self.episode_id,
                obs.step,
                AgentPose(p.x, p.y, p.z, p.rotation, p.horizon),
                depth_to_wire(obs.depth, obs.depth_unit_m),  # the sensor's unit: docs/robot.md
                ids_to_wire(obs.instance_ids),
                dict(obs.classes),
                time.time(),
                obs.depth_unit_m,
            ),
        )
        self.sent += 1

    def _get(self, channel_name: str) -> vision_pb2.GetMapResponse:
        deadline = time.monotonic() + self.sync_timeout_s
        while True:
            try:
                resp = call(
                    "vision",
                    self.stub.GetMap,
                    vision_pb2.GetMapRequest(key=self.key, channel=channel_name),
                    10.0,
                    retry_s=self.retry_s,
                    passthrough=_no_map_yet,
                    link=self.link,
                )
                if resp.step < self.seen:
                    raise self._lost()
                self.seen = resp.step
                if resp.step >= self.sent:
                    return resp
            except _NoMapYet:
                if self.seen:
                    raise self._lost() from None
                # else its first frame is still on the way
            if time.monotonic() > deadline:
                raise ServiceError(
                    "vision",
                    "DEADLINE_EXCEEDED",
                    f"has not taken in the {self.sent} frames of {self.episode_id} in {self.sync_timeout_s:.0f} s",
                )
            time.sleep(0.005)

    def _lost(self) -> ServiceError:
        return ServiceError("vision", "DATA_LOSS", f"lost the map of {self.episode_id} (restarted, or evicted)")

    def _layer(self, channel_name: str) -> np.ndarray:
        resp = self._get(channel_name)
        if resp.size != self.frame.size or len(resp.data) != resp.size * resp.size:
            why = f"a {channel_name} layer of {len(resp.data)} bytes for size {resp.size}"
            raise ServiceError("vision", "DATA_LOSS", why)
        return np.frombuffer(resp.data, dtype=np.uint8).reshape(resp.size, resp.size) > 0

    def layers(self) -> tuple[np.ndarray, np.ndarray]:
        return self._layer("obstacle"), self._layer("explored")

    def class_layer(self, cls: str) -> np.ndarray:
        try:
            return self._layer(cls)
        except ServiceError as exc:
            if exc.code == "INVALID_ARGUMENT":  # a class the map has no channel for
                return np.zeros((self.frame.size, self.frame.size), dtype=bool)
            raise

    def confirmed_layer(self, cls: str) -> np.ndarray:
        try:
            return self._layer(CONFIRMED + cls)
        except ServiceError as exc:
            if exc.code == "INVALID_ARGUMENT":  # a class the map has none of: nothing against it
                return np.ones((self.frame.size, self.frame.size), dtype=bool)
            raise

    def inventory(self, on_threshold_m: float = 0.25) -> list[SceneObject]:
        self._get("explored")
        resp = call(
            "vision",
            self.stub.GetInventory,
            vision_pb2.GetInventoryRequest(key=self.key, on_threshold_m=on_threshold_m),
            30.0,
            retry_s=self.retry_s,
            link=self.link,
        )
        return [SceneObject.from_proto(o) for o in resp.scene.objects]

    def begin(self, start_xz: tuple[float, float]) -> None:
        """Make this episode's map before its first frame (Vision.Begin): a vision that makes maps
        only so (vision.maps_need_begin) refuses frames of an episode nobody began. A vision
        without Begin (an older one) makes it from the first frame; any other failure is logged,
        and one that never reached vision (its retry budget spent) ends the episode at its first
        frame: waiting out the bus route's budget too took the cut episode's report to 32 s."""
        try:
            call(
                "vision",
                self.stub.Begin,
                vision_pb2.BeginRequest(key=self.key, origin_x=start_xz[0], origin_z=start_xz[1]),
                10.0,
                retry_s=self.retry_s,
                link=self.link,
            )
        except ServiceError as exc:
            if exc.code in ("UNAVAILABLE", "DEADLINE_EXCEEDED"):
                self.unreached = exc
            elif exc.code != "UNIMPLEMENTED":
                log.warning(
                    "vision map not begun; its first frame may make it",
                    extra={
                        "robot": clip(self.robot),
                        "episode": clip(self.episode_id),
                        "code": exc.code,
                        "error": clip(exc.details),
                    },  # fmt: skip
                )

    def free(self) -> bool:
        """At the episode's end: reset, unless the link is not answering (the episode most likely
        ended on it, and a reset on a connection the cut left open waited out its deadline before
        the report went: 17 s after a 15 s budget's start). False: the map may still be there,
        and it is reset before the next episode."""
        if self.link is not None and not self.link.answering():
            return False
        return self.reset()

    def reset(self, retry_s: float = 0.0) -> bool:
        """Free this episode's map; False when the map may still be there (vision not reached:
        a restart, a cut link; RemoteStack tries again before its next episode). A failure ends
        no episode, but it is logged: a refused reset (PERMISSION_DENIED: this certificate is in
        neither auth.reset nor fleet.hosts) leaves every map until map_idle_s, and new episodes
        then find no room."""
        try:
            request = vision_pb2.ResetRequest(key=self.key)
            call("vision", self.stub.Reset, request, RESET_TIMEOUT_S, retry_s=retry_s, link=self.link)
            return True
        except ServiceError as exc:
            log.warning(
                "vision map reset failed",
                extra={
                    "robot": clip(self.key.robot),
                    "episode": clip(self.key.episode_id),
                    "code": exc.code,
                    "error": clip(exc.details),
                },
            )
            return exc.code in RESET_FINAL


class _NoMapYet(Exception):
    pass


def _no_map_yet(exc: grpc.RpcError) -> Exception | None:
    return _NoMapYet() if exc.code() == grpc.StatusCode.NOT_FOUND else None
