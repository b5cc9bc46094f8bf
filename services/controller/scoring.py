"""The scoring of an episode: the simulator's oracle judges the world afterwards (task success,
goal-condition success, their path-length-weighted versions) and the first stage that went
wrong is found against the truth after the fact (a wrong goal parsed, a target never mapped, no
plan or a plan that does not reach the goal, a step that failed).

`score_episode` is the one scoring: `run_scored_episode` (in-process engines) uses it, and so
does the controller service, which runs the episode with clients of the running services and
calls it on the simulated world afterwards; `remote_episode` asks the running service for one."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ..common.goal import FormalGoal
from ..common.pb import controller_pb2
from ..common.rpc import call
from ..sim.agent import AgentInterface
from ..sim.goals import path_weighted
from ..sim.oracle import Oracle
from ..sim.perception import NoisyPerception
from ..sim.world import World
from .episode import EpisodeLimits, EpisodeOutcome, EpisodeRunner, Runtime


@dataclass
class EpisodeReport:
    episode: str
    trajectory: str
    annotation: int
    task_type: str
    instruction: str
    success: bool
    goal_condition: float
    plw_success: float
    plw_goal_condition: float
    failure_stage: str
    reason: str
    steps: int
    failures: int
    expert_steps: int
    goal: dict = field(default_factory=dict)
    truth: dict = field(default_factory=dict)
    plan: list = field(default_factory=list)
    actions: list = field(default_factory=list)
    seconds: float = 0.0
    path: list = field(default_factory=list)
    plan_objects: dict = field(default_factory=dict)  # each object the plan names: where the map put it, [x, z]
    # "trajectory": judged against the trajectory's goal (pddl_params); "instruction": against
    # the goal parsed from an instruction of the user's own, the only formal goal it has
    scored_against: str = "trajectory"
    perception: str = "gt"  # what the robot's perception made of its frames (sim/perception.py)
    reparsed_from: dict = field(default_factory=dict)  # the first parse, when the map replaced it
    grounding: str = ""  # how the goal was grounded in the map (EpisodeOutcome.grounding)
    retargeted: list = field(default_factory=list)  # [given up, taken instead]: targets that kept failing


def attribute(out, truth: dict, wanted: list[str], success: bool) -> str:
    if success:
        return "none"
    if out.fault:  # a service failed: the stage it failed in, whatever else was right so far
        return out.stage
    if out.reparsed_from and out.reparsed_from == truth:  # the first parse was right; the map lacked its classes
        return "vision"
    if out.goal is None or out.goal.fields() != truth:
        return "language"
    if any(c not in out.mapped_classes for c in wanted):
        return "vision"
    if out.plan_outcome != "PLAN" or out.plan_completed:  # no plan, or one that ran and missed the goal
        return "planning"
    return "control"


def run_scored_episode(
    traj,
    annotation: int,
    kb,
    make_runtime,
    limits: EpisodeLimits | None = None,
    episode_id: str = "",
    on_event=None,
    goal_of_instruction: bool = False,
    perception: NoisyPerception | None = None,
) -> EpisodeReport:
    world = World(traj, kb)
    agent = AgentInterface(world, render=True, perception=perception)
    runtime: Runtime = make_runtime(agent, episode_id)
    ann = traj.annotations[annotation]
    t0 = time.perf_counter()
    out = EpisodeRunner(agent, runtime, limits, on_event).run(ann.task_desc, tuple(ann.high_descs))
    return score_episode(traj, annotation, world, agent, out, time.perf_counter() - t0, goal_of_instruction)


def score_episode(
    traj, annotation: int, world: World, agent, out: EpisodeOutcome, seconds: float, goal_of_instruction: bool = False
) -> EpisodeReport:
    """The episode's report: the oracle's judgement of the world afterwards, and the first stage
    that went wrong, judged against the truth (the runner never saw either). With
    goal_of_instruction (an instruction of the user's own, which the trajectory's goal does not
    describe) the truth is the goal parsed from it: no goal parsed is a language failure."""
    ann = traj.annotations[annotation]
    spec = out.goal if goal_of_instruction else FormalGoal.from_trajectory(traj)
    if spec is not None:
        score = Oracle(world, spec).score()  # after the fact: the runner never saw the oracle
        success, fraction, truth = score.success, score.fraction, spec.fields()
        wanted = [c for c in (spec.object, spec.parent, spec.mrecep, spec.toggle) if c]
    else:
        success, fraction, truth, wanted = False, 0.0, {}, []
    expert = len(traj.low_actions)
    stage = attribute(out, truth, wanted, success)
    return EpisodeReport(
        episode=episode_name(traj, annotation),
        trajectory=traj.path,
        annotation=annotation,
        task_type=traj.task_type,
        instruction=ann.task_desc,
        success=success,
        goal_condition=fraction,
        plw_success=path_weighted(float(success), expert, agent.steps),
        plw_goal_condition=path_weighted(fraction, expert, agent.steps),
        failure_stage=stage,
        reason=out.reason,
        steps=agent.steps,
        failures=agent.failures,
        expert_steps=expert,
        goal=out.goal.fields() if out.goal is not None else {},
        truth=truth,
        plan=[[a, list(args)] for a, args in out.plan],
        actions=[asdict(a) for a in out.actions],
        seconds=round(seconds, 2),
        path=out.path,
        plan_objects={k: list(v) for k, v in out.plan_objects.items()},
        reparsed_from=dict(out.reparsed_from),
        grounding=out.grounding,
        retargeted=[list(pair) for pair in out.retargeted],
        scored_against="instruction" if goal_of_instruction else "trajectory",
    )


def episode_name(traj, annotation: int) -> str:
    return f"{Path(traj.path).parent.parent.name}/{Path(traj.path).parent.name}#{annotation}"


def remote_episode(
    stub,
    traj,
    annotation: int,
    data_dir: str,
    explore_steps: int = 0,
    instruction: str = "",
    steps: tuple[str, ...] = (),
    perception: str = "gt",
) -> EpisodeReport:
    """The episode run and scored by the running controller service (stub: its ControllerStub)."""
    import grpc

    req = controller_pb2.RunEpisodeRequest(
        instruction=instruction,
        steps=list(steps),
        scene_path=str(Path(traj.path).parent),
        annotation=annotation,
        data_dir=data_dir,
        explore_steps=explore_steps,
        perception=perception,
    )

    def refused(exc: grpc.RpcError) -> Exception | None:  # the request itself: a clear bad-input error
        return ValueError(f"controller: {exc.details()}") if exc.code() == grpc.StatusCode.INVALID_ARGUMENT else None

    resp = call("controller", stub.RunEpisode, req, 1800.0, passthrough=refused)
    return EpisodeReport(**json.loads(resp.report_json))
