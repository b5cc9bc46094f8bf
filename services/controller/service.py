"""The controller service process (protos/controller.proto): the robot side. RunEpisode loads a
scene into the simulator (the agent it drives, as it would drive a robot) and runs the episode
with the running llm, vision and planner services (frames to vision over Zenoh; requests over
gRPC). The response carries the outcome and its score: the oracle's judgement of the world
afterwards (scoring.py), which the episode itself never sees."""

from __future__ import annotations

import dataclasses
import json
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import grpc

from ..common.alfred.loader import AlfredFormatError, find_trajectories, load_trajectory
from ..common.alfred.records import Annotation
from ..common.bus import episode_key
from ..common.logs import clip
from ..common.messages import EpisodeEvent
from ..common.paths import PathRefused, confine
from ..common.pb import controller_pb2, controller_pb2_grpc
from ..common.rpc import registration
from ..common.service import ServiceContext, ServiceSpec, return_free_heap_to_the_system
from ..sim.agent import AgentInterface
from ..sim.knowledge import KnowledgeBase, load_split
from ..sim.perception import PERCEPTIONS, perception_of
from ..sim.scenes import split_dir_of
from ..sim.world import World
from .episode import EpisodeLimits, EpisodeRunner
from .runtime import RemoteStack
from .scoring import score_episode


def trajectory_file(scene_path: str) -> Path:
    p = Path(scene_path)
    return p / "traj_data.json" if p.is_dir() else p


class ControllerServicer(controller_pb2_grpc.ControllerServicer):
    def __init__(self, ctx: ServiceContext) -> None:
        self.ctx = ctx
        self.stack = RemoteStack(ctx.config, ctx.bus)
        self._kbs: dict[str, KnowledgeBase] = {}
        self._lock = threading.Lock()  # one episode at a time: one simulated robot

    def _knowledge(self, data_dir: str, traj) -> KnowledgeBase:
        """The knowledge of data_dir's split, kept for the controller.max_knowledge_bases most
        recently used data_dirs (each is about 450 MB for the train split): the least recently
        used goes, so callers naming many data_dirs do not grow the process without bound."""
        cfg = self.ctx.config
        data_dir = data_dir or str(split_dir_of(Path(traj.path)))
        kb = self._kbs.get(data_dir)
        if kb is None:
            # checked before anything is evicted for it: a bad data_dir costs no good knowledge
            paths = find_trajectories(Path(data_dir))
            if not paths:
                raise FileNotFoundError(f"no traj_data.json under {data_dir}")
            cap = cfg.controller.max_trajectories
            if len(paths) > cap:
                raise ValueError(
                    f"too_large: {len(paths)} trajectories under it, at most {cap} (controller.max_trajectories): "
                    "name one split, not the ALFRED root"
                )
            while self._kbs and len(self._kbs) >= max(cfg.controller.max_knowledge_bases, 1):
                self._kbs.pop(next(iter(self._kbs)))  # freed before the new one is loaded
            began = time.perf_counter()
            kb = load_split(Path(data_dir), cfg.alfred_path, cfg.cache_path)[1]
            self.ctx.log.info(  # minutes for the train split: worth saying, and what a cache miss costs
                "knowledge loaded",
                extra={
                    "data_dir": clip(data_dir),
                    "trajectories": len(paths),
                    "seconds": round(time.perf_counter() - began, 1),
                    "kept": [clip(d) for d in self._kbs],
                },
            )
        self._kbs.pop(data_dir, None)
        self._kbs[data_dir] = kb  # the most recently used last
        return kb

    def _publisher(self, episode_id: str, agent: AgentInterface) -> Callable[[str, dict], None]:
        """Episode events on the bus (htnlift/<robot>/episode/event), for dashboards to follow."""
        robot = self.ctx.config.robot

        def publish(kind: str, data: dict) -> None:
            event = EpisodeEvent(robot, episode_id, kind, json.dumps(data, default=str), agent.steps)
            try:
                self.ctx.bus.publish(episode_key(robot), event)
            except Exception as exc:  # progress reports never end an episode
                self.ctx.log.warning("episode event not published", extra={"error": str(exc)})

        return publish

    def RunEpisode(self, request, context):
        cc, roots = self.ctx.config.controller, self.ctx.config.request_root_paths
        if request.max_steps > cc.max_steps or request.max_failures > cc.max_failures:
            context.abort(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"too_large: at most {cc.max_steps} steps and {cc.max_failures} failures (controller config)",
            )
        if request.explore_steps > cc.max_steps:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"too_large: at most {cc.max_steps} exploration steps")
        if request.perception and request.perception not in PERCEPTIONS:
            context.abort(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"bad_perception: {request.perception[:40]!r}; perceptions are {', '.join(PERCEPTIONS)}",
            )
        try:  # a scene and a data directory only inside the configured roots
            scene = confine(trajectory_file(request.scene_path), roots, max_bytes=cc.max_scene_bytes)
            data_dir = str(confine(request.data_dir, roots, kind="dir")) if request.data_dir else ""
            traj = load_trajectory(scene)
        except PathRefused as exc:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"scene {request.scene_path!r}: {exc}")
        except (AlfredFormatError, FileNotFoundError, ValueError) as exc:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"scene {request.scene_path!r}: {exc}")
        if request.annotation >= len(traj.annotations):
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"the scene has {len(traj.annotations)} annotations")
        # an instruction of the caller's own that no annotation has: the trajectory's goal does not
        # describe it, so it is scored against the goal parsed from it
        own_goal = bool(request.instruction) and request.instruction not in [a.task_desc for a in traj.annotations]
        if request.instruction:  # an instruction of the caller's own instead of the annotation's
            anns = list(traj.annotations)
            anns[request.annotation] = Annotation(request.instruction, tuple(request.steps))
            traj = dataclasses.replace(traj, annotations=tuple(anns))
        limits = EpisodeLimits(
            max_steps=request.max_steps or 1000,
            max_failures=request.max_failures or 10,
            cancelled=lambda: not context.is_active(),
        )
        if request.explore_steps:
            limits.explore_steps = request.explore_steps
        episode_id = f"ep-{uuid.uuid4().hex[:12]}"
        ann = traj.annotations[request.annotation]
        with self._lock:
            if not context.is_active():  # gone while it waited for the episode before it
                context.abort(grpc.StatusCode.CANCELLED, "the caller went away before the episode started")
            try:
                knowledge = self._knowledge(data_dir, traj)
            except (OSError, ValueError, AlfredFormatError) as exc:  # no trajectories there, unreadable, too many
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"bad_data_dir: {exc}")
            world = World(traj, knowledge)
            agent = AgentInterface(world, render=True, perception=perception_of(request.perception or "gt"))
            publish = self._publisher(episode_id, agent)
            publish("start", {"instruction": ann.task_desc})
            try:
                t0 = time.perf_counter()
                out = EpisodeRunner(agent, self.stack.make_runtime(agent, episode_id), limits, publish).run(
                    ann.task_desc, tuple(ann.high_descs)
                )
                seconds = time.perf_counter() - t0
            finally:
                self.stack.release()
                return_free_heap_to_the_system()  # an episode's frames and maps, freed: not kept
            publish("end", {"plan_completed": out.plan_completed, "stage": out.stage, "reason": out.reason})
        report = score_episode(traj, request.annotation, world, agent, out, seconds, own_goal)
        resp = controller_pb2.RunEpisodeResponse(
            episode_id=report.episode,
            task_success=report.success,
            goal_condition_success=report.goal_condition,
            failure_stage=report.failure_stage,
            reason=out.reason,
            steps=agent.steps,
            report_json=json.dumps(asdict(report)),
        )
        if out.goal is not None:
            resp.goal.CopyFrom(out.goal.to_proto())
        for action, args in out.plan:
            resp.plan.add(action=action, args=list(args))
        for a in out.actions:
            resp.actions.add(**asdict(a))
        return resp


def build(ctx: ServiceContext):
    servicer = ControllerServicer(ctx)
    ctx.on_stop.append(servicer.stack.close)
    return [registration(controller_pb2, controller_pb2_grpc, "Controller", servicer)]


SPEC = ServiceSpec("controller", build, dependencies=("llm", "vision", "planner"))
