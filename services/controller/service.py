"""The controller service process (protos/controller.proto): the robot side. RunEpisode loads a
scene into the simulator, runs the episode with the running llm, vision and planner services
(frames to vision over Zenoh; requests over gRPC), and scores it afterwards."""
from __future__ import annotations

import dataclasses
import json
import threading
import uuid
from dataclasses import asdict
from pathlib import Path

import grpc

from ..common.alfred import load_ontology
from ..common.alfred.loader import AlfredFormatError, load_trajectory
from ..common.pb import common_pb2, controller_pb2, controller_pb2_grpc
from ..common.rpc import registration
from ..common.service import ServiceContext, ServiceSpec
from .episode import EpisodeLimits
from .evaluate import run_scored_episode
from .runtime import RemoteStack
from .sim.knowledge import KnowledgeBase, load_split
from .sim.scenes import split_dir_of


def trajectory_file(scene_path: str) -> Path:
    p = Path(scene_path)
    return p / "traj_data.json" if p.is_dir() else p


class ControllerServicer(controller_pb2_grpc.ControllerServicer):
    def __init__(self, ctx: ServiceContext) -> None:
        self.ctx = ctx
        self.stack = RemoteStack(ctx.config, ctx.bus)
        self.ontology = load_ontology(ctx.config.alfred_path)
        self._kbs: dict[str, KnowledgeBase] = {}
        self._lock = threading.Lock()  # one episode at a time: one simulated robot

    def _knowledge(self, data_dir: str, traj) -> KnowledgeBase:
        cfg = self.ctx.config
        data_dir = data_dir or str(split_dir_of(Path(traj.path)))
        if data_dir not in self._kbs:
            self._kbs[data_dir] = load_split(Path(data_dir), cfg.alfred_path, cfg.cache_path)[1]
        return self._kbs[data_dir]

    def RunEpisode(self, request, context):
        try:
            traj = load_trajectory(trajectory_file(request.scene_path))
        except (AlfredFormatError, FileNotFoundError, ValueError) as exc:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"scene {request.scene_path!r}: {exc}")
        if request.annotation >= len(traj.annotations):
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"the scene has {len(traj.annotations)} annotations")
        if request.instruction:  # an instruction of the caller's own instead of the annotation's
            from ..common.alfred.records import Annotation
            anns = list(traj.annotations)
            anns[request.annotation] = Annotation(request.instruction, tuple(request.steps))
            traj = dataclasses.replace(traj, annotations=tuple(anns))
        limits = EpisodeLimits(max_steps=request.max_steps or 1000, max_failures=request.max_failures or 10)
        if request.explore_steps:
            limits.explore_steps = request.explore_steps
        with self._lock:
            kb = self._knowledge(request.data_dir, traj)
            try:
                report = run_scored_episode(traj, request.annotation, kb, self.stack.make_runtime, limits,
                                            episode_id=f"ep-{uuid.uuid4().hex[:12]}")
            finally:
                self.stack.release()
        resp = controller_pb2.RunEpisodeResponse(
            episode_id=report.episode, task_success=report.success, goal_condition_success=report.goal_condition,
            failure_stage=report.failure_stage, reason=report.reason, steps=report.steps,
            report_json=json.dumps(asdict(report)))
        if report.goal:
            resp.goal.CopyFrom(common_pb2.FormalGoal(**{k: (v == "True" if k == "sliced" else v) for k, v in report.goal.items()}))
        for action, args in report.plan:
            resp.plan.add(action=action, args=args)
        for a in report.actions:
            resp.actions.add(**a)
        return resp


def build(ctx: ServiceContext):
    servicer = ControllerServicer(ctx)
    ctx.on_stop.append(servicer.stack.close)
    return [registration(controller_pb2, controller_pb2_grpc, "Controller", servicer)]


SPEC = ServiceSpec("controller", build, dependencies=("llm", "vision", "planner"))
