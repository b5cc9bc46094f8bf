"""The two ways an episode reaches language, vision and planning: in-process engines (the
default of every tool), or the running services (gRPC for requests, camera frames over Zenoh
to the vision service). Both build the same `Runtime` for the same EpisodeRunner."""
from __future__ import annotations

import time
from pathlib import Path

import grpc
import numpy as np

from ..common.alfred import load_ontology
from ..common.bus import camera_key
from ..common.messages import AgentPose, CameraFrame
from ..common.pb import vision_pb2, vision_pb2_grpc
from ..common.rpc import channel
from ..vision.mapping import MapFeed, MapSpec, SemanticMap
from .episode import Runtime
from .policy.navigation import GridFrame
from .policy.search import load_search_prior


class LocalStack:
    """In-process language engine, planner and maps."""

    def __init__(self, config, domains: Path | None = None) -> None:
        from ..llm.engine import LanguageEngine
        from ..planner.service import make_engine
        if domains is not None:
            config.planner.domains = str(Path(domains).resolve())
        self.config = config
        self.ontology = load_ontology(config.alfred_path)
        self.classes = sorted(self.ontology.world_classes)
        self.language = LanguageEngine(config)
        self.planner = make_engine(config, strict=True)
        self.prior = load_search_prior(config.alfred_path, config.cache_path)

    def make_runtime(self, agent, episode_id: str) -> Runtime:
        start = agent.last.pose
        feed = MapFeed(SemanticMap(self.classes, (start.x, start.z)), receptacles=self.ontology.receptacles,
                       placeable=self.ontology.pickupable | self.ontology.movable_receptacles)
        return Runtime(self.language, feed, self.planner, self.prior, self.ontology.openable, self.ontology.pickupable)

    def close(self) -> None:
        self.planner.close()


class RemoteMap:
    """The vision service's map of this episode: frames go out on the bus; reads wait until the
    service has taken in every frame sent, so decisions see the same map as in-process."""

    def __init__(self, bus, vision_target: str, robot: str, episode_id: str, start_xz: tuple[float, float],
                 sync_timeout_s: float = 20.0) -> None:
        self.bus, self.robot, self.episode_id = bus, robot, episode_id
        self.stub = vision_pb2_grpc.VisionStub(channel(vision_target))
        self.key = vision_pb2.MapKey(robot=robot, episode_id=episode_id)
        spec = MapSpec()
        half = spec.extent_m / 2
        self.frame = GridFrame(start_xz[0] - half, start_xz[1] - half, spec.cell_m, spec.size)
        self.sent = 0
        self.sync_timeout_s = sync_timeout_s

    def update(self, obs) -> None:
        if obs.depth is None:
            return
        p = obs.pose
        self.bus.publish(camera_key(self.robot), CameraFrame(
            self.robot, self.episode_id, obs.step, AgentPose(p.x, p.y, p.z, p.rotation, p.horizon),
            obs.depth.astype(np.float32), obs.instance_ids.astype(np.int32), dict(obs.classes), time.time()))
        self.sent += 1

    def _get(self, channel_name: str) -> vision_pb2.GetMapResponse:
        deadline = time.monotonic() + self.sync_timeout_s
        while True:
            try:
                resp = self.stub.GetMap(vision_pb2.GetMapRequest(key=self.key, channel=channel_name), timeout=10)
                if resp.step >= self.sent:
                    return resp
            except grpc.RpcError as exc:
                if exc.code() != grpc.StatusCode.NOT_FOUND:
                    raise
            if time.monotonic() > deadline:
                raise TimeoutError(f"the vision service has not taken in {self.sent} frames of {self.episode_id}")
            time.sleep(0.005)

    def _layer(self, channel_name: str) -> np.ndarray:
        resp = self._get(channel_name)
        return np.frombuffer(resp.data, dtype=np.uint8).reshape(resp.size, resp.size) > 0

    def layers(self) -> tuple[np.ndarray, np.ndarray]:
        return self._layer("obstacle"), self._layer("explored")

    def class_layer(self, cls: str) -> np.ndarray:
        try:
            return self._layer(cls)
        except grpc.RpcError as exc:
            if exc.code() == grpc.StatusCode.INVALID_ARGUMENT:  # a class the map has no channel for
                return np.zeros((self.frame.size, self.frame.size), dtype=bool)
            raise

    def inventory(self, on_threshold_m: float = 0.25):
        self._get("explored")
        resp = self.stub.GetInventory(vision_pb2.GetInventoryRequest(key=self.key, on_threshold_m=on_threshold_m), timeout=30)
        return list(resp.scene.objects)

    def reset(self) -> None:
        try:
            self.stub.Reset(vision_pb2.ResetRequest(key=self.key), timeout=10)
        except grpc.RpcError:
            pass


class RemoteStack:
    """Clients of the running llm, vision and planner services, and the bus."""

    def __init__(self, config, bus) -> None:
        from ..llm.client import RemoteLanguage
        from ..planner.client import RemotePlanner
        self.config, self.bus = config, bus
        self.ontology = load_ontology(config.alfred_path)
        self.language = RemoteLanguage(config.llm.target)
        self.planner = RemotePlanner(config.planner.target)
        self.prior = load_search_prior(config.alfred_path, config.cache_path)
        self.maps: list[RemoteMap] = []

    def make_runtime(self, agent, episode_id: str) -> Runtime:
        start = agent.last.pose
        view = RemoteMap(self.bus, self.config.vision.target, self.config.robot, episode_id, (start.x, start.z))
        self.maps.append(view)
        return Runtime(self.language, view, self.planner, self.prior, self.ontology.openable, self.ontology.pickupable)

    def release(self) -> None:
        for m in self.maps:
            m.reset()
        self.maps.clear()

    def close(self) -> None:
        self.release()
        self.planner.close()
