"""The vision service process: one semantic map per robot and episode, fed by camera frames
over the bus (htnlift/<robot>/camera/frame); gRPC GetMap, GetInventory, Reset, Begin
(protos/vision.proto); map snapshots published on htnlift/<robot>/map/snapshot."""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass

import grpc
import numpy as np

from ..common.alfred import load_ontology
from ..common.bus import ROOT, map_key
from ..common.contracts import Scene
from ..common.logs import clip
from ..common.messages import CameraFrame, MapSnapshot
from ..common.metrics import BUS_DROPPED
from ..common.pb import vision_pb2, vision_pb2_grpc
from ..common.rpc import registration
from ..common.service import ServiceContext, ServiceSpec
from .frames import NAME, FrameRejected, MapTable, TimeBudget, check_frame, clean_depth
from .mapping import SemanticMap
from .spec import CONFIRMED

SNAPSHOT_PERIOD_S = 1.0
ENDED_KEPT = 1024  # reset episodes remembered (a few dozen bytes each)


@dataclass
class _Episode:
    map: SemanticMap
    published_at: float = 0.0  # monotonic time of its last snapshot on the bus


class VisionServicer(vision_pb2_grpc.VisionServicer):
    def __init__(self, ctx: ServiceContext):
        self.ctx = ctx
        ont = load_ontology(ctx.config.alfred_path)
        self.classes = sorted(ont.world_classes)
        self.receptacles = ont.receptacles
        self.placeable = ont.pickupable | ont.movable_receptacles
        self.frame_size = (ont.frame_w, ont.frame_h)
        vc = ctx.config.vision
        # fleet.robots: the robots this stack serves (others' frames are refused); and the stack's
        # own robot, whose frames its controller publishes. Without fleet.robots, other robots
        # are mapped in a small quota of maps nothing protects (vision.max_unlisted_maps)
        fleet = ctx.config.fleet.robots
        self.listed = frozenset([*fleet, ctx.config.robot, *vc.robots])  # a shard's named robots too
        self.serves = vc.serves  # this process's shard of the robots (vision.robots, vision.shard)
        # what a refusal says this process maps (never the names of the robots it serves)
        self.shard_text = " and ".join(
            filter(None, [vc.robots and "the robots vision.robots names", vc.shard and f"shard {vc.shard}"])
        )
        self.maps: MapTable[_Episode] = MapTable(
            vc.max_maps,
            vc.map_idle_s,
            protect_s=vc.map_active_s,
            per_robot=vc.max_episodes_per_robot,
            listed=self.listed.__contains__,
            max_unlisted=0 if fleet else vc.max_unlisted_maps,
        )
        # what unlisted robots' frames may cost (a flood of invented names otherwise takes all of it)
        self.unlisted_time = TimeBudget(vc.unlisted_time_share)
        self.need_begin = vc.maps_need_begin
        # episodes whose map was reset: their frames still on the bus (published lossless, read
        # after the Reset's call) must not make the map again, where it would count as in use
        # and refuse the robot's next episode (robot_busy). The last ENDED_KEPT, oldest first out
        self._ended: OrderedDict[tuple[str, str], None] = OrderedDict()
        self._told: set[str] = set()  # robots whose refusal was logged (once each, a bounded few)
        self._lock = threading.Lock()

    def _refuse(self, reason: str, robot: str) -> None:
        BUS_DROPPED.labels("vision", "camera_frame", reason).inc()
        if robot not in self._told and len(self._told) < 64:
            self._told.add(robot)
            self.ctx.log.warning(
                "camera frames refused (logged once per robot)",
                extra={"robot": clip(robot), "reason": reason, "listed": sorted(self.listed)[:16]},
            )

    def on_frame(self, f: CameraFrame, key: str) -> None:
        try:
            check_frame(f, key, *self.frame_size)
        except FrameRejected as exc:  # validated before a map or a table is sized by it
            BUS_DROPPED.labels("vision", "camera_frame", exc.reason).inc()
            self.ctx.log.warning("camera frame refused", extra={"key": clip(key), "error": clip(exc)})
            return
        if not self.serves(f.robot):  # another shard's robot, on a wildcard subscription
            BUS_DROPPED.labels("vision", "camera_frame", "not_served").inc()
            return
        k = (f.robot, f.episode_id)
        unlisted = f.robot not in self.listed and self.maps.max_unlisted > 0
        began: float | None = None
        try:
            with self._lock:
                if unlisted and not self.unlisted_time.available():
                    BUS_DROPPED.labels("vision", "camera_frame", "unlisted_busy").inc()
                    return
                began = time.perf_counter()
                due = self._map_frame(f, k)
            if due is not None:  # outside the lock: encoding a snapshot takes tens of ms
                self.ctx.bus.publish(map_key(f.robot), due, lossless=False)
        finally:
            if unlisted and began is not None:  # the frame's mapping and its snapshot's publish
                with self._lock:
                    self.unlisted_time.spend(time.perf_counter() - began)

    def _map_frame(self, f: CameraFrame, k: tuple[str, str]) -> MapSnapshot | None:
        """Map the frame (the caller holds the lock); its snapshot when one is due, else None."""
        ep = self.maps.get(k)
        if ep is None:
            if k in self._ended:  # a late frame of a finished episode: expected, not logged
                BUS_DROPPED.labels("vision", "camera_frame", "episode_ended").inc()
                return None
            refused = "not_begun" if self.need_begin else self.maps.admit(k)
            if refused:  # nothing in use was evicted for it
                self._refuse(refused, f.robot)
                return None
            ep = _Episode(SemanticMap(self.classes, (f.pose.x, f.pose.z)))
            self.maps.put(k, ep)
        m = ep.map
        m.update(
            clean_depth(f.depth, f.depth_unit_m),
            f.instance_ids,
            f.classes,
            (f.pose.x, f.pose.y, f.pose.z, f.pose.rotation, f.pose.horizon),
        )
        now = time.monotonic()
        if now - ep.published_at < SNAPSHOT_PERIOD_S:
            return None
        ep.published_at = now
        return MapSnapshot(
            f.robot, f.episode_id, m.steps, m.spec.cell_m, m.origin[0], m.origin[1], m.channels, m.array()
        )

    def _served(self, robot: str, context) -> None:
        if not self.serves(robot):
            context.abort(
                grpc.StatusCode.FAILED_PRECONDITION,
                f"not_served: robot {robot[:64]!r} is mapped by another vision shard; this one maps {self.shard_text}",
            )

    def _map(self, key, context) -> SemanticMap:
        self._served(key.robot, context)
        with self._lock:
            ep = self.maps.get((key.robot, key.episode_id))
        if ep is None:
            context.abort(grpc.StatusCode.NOT_FOUND, f"no map for robot {key.robot!r} episode {key.episode_id!r}")
        return ep.map

    def GetMap(self, request, context):
        m = self._map(request.key, context)
        if request.channel.startswith(CONFIRMED):  # a layer derived from the votes, not a channel
            cls = request.channel[len(CONFIRMED) :]
            if cls not in m.index:
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"no class {cls[:64]!r}")
            with self._lock:
                layer = m.confirmed(cls)
            return _map_response(m, [request.channel], layer.astype(np.uint8)[None])
        with self._lock:
            data = m.array()
        channels = m.channels
        if request.channel:
            if request.channel not in channels:
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"no channel {request.channel[:64]!r}")
            i = channels.index(request.channel)
            data, channels = data[i : i + 1], [request.channel]
        return _map_response(m, channels, data)

    def GetInventory(self, request, context):
        m = self._map(request.key, context)
        with self._lock:
            objs = m.objects(self.receptacles, self.placeable, request.on_threshold_m or 0.25)
        scene = Scene([o.scene_object() for o in objs])
        return vision_pb2.GetInventoryResponse(scene=scene.to_proto(), step=m.steps)

    def Begin(self, request, context):
        """The episode's map, made now (its origin the robot's start); kept if it exists. Refused
        RESOURCE_EXHAUSTED when making room would evict a map in use, as a first frame's would be."""
        key = request.key
        if not NAME.match(key.robot) or not NAME.match(key.episode_id):
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "bad_name: robot and episode names are short and plain")
        if not all(math.isfinite(v) and abs(v) < 1e4 for v in (request.origin_x, request.origin_z)):
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "bad_pose: the origin must be finite")
        self._served(key.robot, context)
        k = (key.robot, key.episode_id)
        with self._lock:
            self._ended.pop(k, None)  # begun again: its frames are wanted
            if self.maps.get(k) is None:
                refused = self.maps.admit(k)
                if refused:
                    BUS_DROPPED.labels("vision", "camera_frame", refused).inc()
                    context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, f"{refused}: no map can be made for it now")
                self.maps.put(k, _Episode(SemanticMap(self.classes, (request.origin_x, request.origin_z))))
        return vision_pb2.BeginResponse()

    def Reset(self, request, context):
        self._served(request.key.robot, context)
        k = (request.key.robot, request.key.episode_id)
        with self._lock:
            self.maps.pop(k)
            self._ended[k] = None
            self._ended.move_to_end(k)
            while len(self._ended) > ENDED_KEPT:
                self._ended.popitem(last=False)
        return vision_pb2.ResetResponse()


def _map_response(m: SemanticMap, channels: list[str], data: np.ndarray) -> vision_pb2.GetMapResponse:
    return vision_pb2.GetMapResponse(
        size=m.spec.size,
        cell_m=m.spec.cell_m,
        origin_x=m.origin[0],
        origin_z=m.origin[1],
        channels=channels,
        data=np.ascontiguousarray(data).tobytes(),
        step=m.steps,
    )


def frame_keys(config) -> list[str]:
    """The bus keys of the camera frames this vision process maps: each served robot's own key
    when they can be named (vision.robots, and fleet.robots and robot within vision.shard), else every
    robot's (a shard of unnamed robots: others' frames are dropped on arrival, not_served)."""
    vc = config.vision
    if not (vc.robots or vc.shard) or (vc.shard and not config.fleet.robots):  # every robot, or unnamed ones
        return [f"{ROOT}/*/camera/frame"]
    named = [*vc.robots, *(r for r in [*config.fleet.robots, config.robot] if vc.serves(r))]
    return [f"{ROOT}/{r}/camera/frame" for r in dict.fromkeys(named)]


def build(ctx: ServiceContext):
    servicer = VisionServicer(ctx)
    keys = frame_keys(ctx.config)
    if not keys:  # a shard none of fleet.robots falls in: it maps nothing, and says so once
        ctx.log.warning(
            "no robot to map: no robot of fleet.robots is in this shard", extra={"shard": ctx.config.vision.shard}
        )
    for key in keys:
        ctx.bus.subscribe(key, servicer.on_frame, expect=CameraFrame)
    return [registration(vision_pb2, vision_pb2_grpc, "Vision", servicer)]


SPEC = ServiceSpec("vision", build)
