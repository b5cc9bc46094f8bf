"""The controller's subcommand: run (one episode, through the running controller service or
in-process), its summary to read and its picture from above. Nothing heavy is imported here:
the CLI imports this module to build its parser."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

from ..sim.perception import PERCEPTIONS, perception_of

if TYPE_CHECKING:
    from .scoring import EpisodeReport

PERCEPTION_ARG = dict(
    default="gt",
    choices=PERCEPTIONS,
    help="what the robot's perception makes of each frame: gt (the simulator's depth and segmentation) or noisy "
    "(a learned segmenter's and depth estimator's errors; docs/perception.md) (default gt)",
)


def add_commands(sub, names=None) -> None:
    """Adds the controller's subcommands to the CLI's subparsers `sub`: those named, in that
    order (all when None), each naming its handler "module:function" for the CLI to import."""
    for name in names or _PARSERS:
        _PARSERS[name](sub)


def _run_parser(sub) -> None:
    ru = sub.add_parser(
        "run",
        help="run one episode: an instruction in a scene, through the running stack",
        description="Sends the instruction and scene to the running controller service, which parses "
        "it (llm), explores and maps (vision), plans (planner) and acts; prints the goal, "
        "the plan, the actions and the outcome, and draws the path from above.",
    )
    ru.add_argument("instruction", help='the goal sentence, e.g. "Put a washed apple in the fridge."')
    ru.add_argument("--scene", required=True, help="a trajectory directory (or traj_data.json) whose scene to load")
    ru.add_argument("--step", action="append", default=[], help="a step-by-step instruction (repeatable)")
    ru.add_argument("--data", default="", help="the split the scene belongs to (default: found from the scene's path)")
    ru.add_argument("--perception", **PERCEPTION_ARG)
    ru.add_argument("--png", default="", help="the top-down PNG of the path (default: <run_dir>/run-<scene>.png)")
    ru.add_argument("--in-process", action="store_true", help="run standalone, without the stack")
    ru.add_argument("--domains", default="", help="--in-process: the learned domains (default planner.domains)")
    ru.add_argument("--json", action="store_true", help="print the outcome as JSON instead of a summary to read")
    ru.set_defaults(handler="controller.commands:run_command")


_PARSERS = {"run": _run_parser}


def run_command(args, config) -> int:
    from ..common.alfred.loader import load_trajectory
    from ..sim.scenes import split_dir_of
    from .scoring import remote_episode
    from .service import trajectory_file

    traj = load_trajectory(trajectory_file(args.scene))
    data = args.data or str(split_dir_of(Path(traj.path)))
    own_goal = args.instruction not in [a.task_desc for a in traj.annotations]
    if args.in_process:
        import dataclasses

        from ..common.alfred.records import Annotation
        from ..sim.knowledge import load_split
        from .runtime import LocalStack
        from .scoring import run_scored_episode

        traj = dataclasses.replace(traj, annotations=(Annotation(args.instruction, tuple(args.step)),))
        _, kb = load_split(Path(data), config.alfred_path, config.cache_path)
        stack = LocalStack(config, Path(args.domains) if args.domains else None)
        try:
            report = run_scored_episode(
                traj, 0, kb, stack.make_runtime, goal_of_instruction=own_goal, perception=perception_of(args.perception)
            )
        finally:
            stack.close()
    else:
        from ..common.pb import controller_pb2_grpc
        from ..common.rpc import channel

        stub = controller_pb2_grpc.ControllerStub(channel(config.controller.target))
        report = remote_episode(
            stub, traj, 0, data, instruction=args.instruction, steps=tuple(args.step), perception=args.perception
        )
    png = Path(args.png) if args.png else config.run_path / f"run-{Path(traj.path).parent.name}.png"
    # the outcome first: the picture (the scene loaded again, drawn, written) takes a second,
    # and an operator waiting on a cut link's report should not wait for it
    if args.json:
        print(json.dumps(run_record(report, png), indent=2), flush=True)
    else:
        print(run_summary(report, png), flush=True)
    _draw(traj, report, config, png)
    return 0 if report.success else 1


def run_record(report: EpisodeReport, png: Path) -> dict:
    """What `htnlift run --json` prints: the episode's outcome, for a program to read."""
    return {
        "goal": report.goal,
        "plan": report.plan,
        "actions": [
            f"{a['action']} {a['target']} {'ok' if a['success'] else 'FAILED ' + a['reason']}" for a in report.actions
        ],
        "success": report.success,
        "scored_against": report.scored_against,
        "goal_condition": report.goal_condition,
        "failure_stage": report.failure_stage,
        "reason": report.reason,
        "steps": report.steps,
        "png": str(png),
    }


def _goal_sentence(goal: dict) -> str:
    """A parsed goal in words: "pick_heat_then_place_in_recep: Apple (sliced) in Fridge"."""
    if not isinstance(goal, dict) or not goal:  # a report may have come over an RPC
        return "none (the instruction was not understood)"
    thing = str(goal.get("object", "")) + (" (sliced)" if goal.get("sliced") else "")
    parts = [f"{goal.get('task_type', '')}: {thing}"]
    if goal.get("mrecep"):
        parts.append(f"in a {goal['mrecep']}")
    if goal.get("parent"):
        parts.append(f"to {goal['parent']}")
    if goal.get("toggle"):
        parts.append(f"under a {goal['toggle']} turned on")
    return " ".join(parts)


def _plan_step(step) -> str:
    """A plan step, [name, [args]], as "name arg arg"."""
    if isinstance(step, (list, tuple)) and len(step) == 2 and isinstance(step[1], (list, tuple)):
        return " ".join([str(step[0]), *map(str, step[1])])
    return str(step)


MAX_SHOWN_PHASES = 60  # a summary, not the log: a long run's middle is elided


def action_phases(actions: list[dict]) -> list[str]:
    """The episode's actions as phases a person can follow: each run of moves toward one target
    (or exploring) one line with its count, each interaction and each failure a line of its own."""
    from ..sim.world import NAV_ACTIONS

    lines: list[str] = []
    run_target, run_moves, run_failed = None, 0, 0

    def flush() -> None:
        if run_moves:
            where = "explore" if run_target == "explore" else f"go to {run_target}" if run_target else "move"
            failed = f", {run_failed} blocked" if run_failed else ""
            lines.append(f"{where} ({run_moves} moves{failed})")

    # moves with no target of their own (turning to face what is next) are toward the next interaction's
    targets, toward = [], ""
    actions = [a for a in actions if isinstance(a, dict)]  # a report may have come over an RPC
    for a in reversed(actions):
        name, target = str(a.get("action", "")), str(a.get("target", ""))
        if name not in NAV_ACTIONS:
            toward = target
        targets.append(target if target or name not in NAV_ACTIONS else toward)
    for a, target in zip(actions, reversed(targets)):
        name, ok = str(a.get("action", "")), bool(a.get("success"))
        if name in NAV_ACTIONS:
            if target != run_target:
                flush()
                run_target, run_moves, run_failed = target, 0, 0
            run_moves += 1
            run_failed += not ok
            continue
        flush()
        run_target, run_moves, run_failed = None, 0, 0
        lines.append(f"{name} {target}: " + ("ok" if ok else f"FAILED, {a.get('reason', '')}"))
    flush()
    return lines


def run_summary(report: EpisodeReport, png: Path) -> str:
    """What `htnlift run` prints: the episode for a person to read, a line per fact, the plan
    numbered, and the actions with each failed one's reason (the middle of a long run elided)."""
    lines = [
        f"instruction   {report.instruction}",
        f"goal          {_goal_sentence(report.goal)}",
    ]
    if report.truth and report.scored_against == "trajectory" and report.goal != report.truth:
        lines.append(f"expected      {_goal_sentence(report.truth)} (the trajectory's)")
    if report.reparsed_from:
        lines.append(f"first parse   {_goal_sentence(report.reparsed_from)} (no plan in the mapped scene)")
    lines.append(
        "scored on     "
        + (
            "the goal parsed from this instruction (no annotation of the scene says it)"
            if report.scored_against == "instruction"
            else "the trajectory's goal (the instruction is one of its annotations)"
        )
    )
    outcome = "SUCCESS" if report.success else f"FAILED in {report.failure_stage}: {report.reason}"
    lines += [
        f"outcome       {outcome}",
        f"conditions    {report.goal_condition:.0%} of the goal's met; {report.steps} steps, {report.failures} failed",
        "",
        f"plan ({len(report.plan)} steps)" if report.plan else "plan          none",
    ]
    lines += [f"  {i:>2}. {_plan_step(step)}" for i, step in enumerate(report.plan, 1)]
    phases = action_phases(report.actions)
    if phases:
        lines += ["", f"actions ({len(report.actions)}, in {len(phases)} phases)"]
        half = MAX_SHOWN_PHASES // 2
        if len(phases) > MAX_SHOWN_PHASES:
            phases = [*phases[:half], f"... {len(phases) - 2 * half} phases more", *phases[-half:]]
        lines += [f"  {p}" for p in phases]
    if report.retargeted:
        lines += ["", "retargeted    " + "; ".join(f"{a} gave way to {b}" for a, b in report.retargeted)]
    lines += ["", f"picture       {png}"]
    return "\n".join(lines)


MAX_LABELS = 32  # a plan names a handful of objects; more is not a plan's


def picture_labels(plan_objects) -> dict[str, tuple[float, float]]:
    """The plan's objects to name in the picture, from a report that may have come over an RPC:
    only short names at finite positions within 100 m, at most MAX_LABELS; anything else is left out."""
    import math

    labels: dict[str, tuple[float, float]] = {}
    if not isinstance(plan_objects, dict):
        return labels
    for name, xz in plan_objects.items():
        if len(labels) >= MAX_LABELS:
            break
        if not (isinstance(name, str) and 0 < len(name) <= 64 and isinstance(xz, (list, tuple)) and len(xz) == 2):
            continue
        if all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and abs(v) <= 100 for v in xz
        ):
            labels[name] = (float(xz[0]), float(xz[1]))
    return labels


def _draw(traj, report: EpisodeReport, config, png: Path) -> None:
    import cv2

    from ..sim.render import topdown
    from ..sim.scenes import world_for

    world = world_for(Path(traj.path), config)
    png.parent.mkdir(parents=True, exist_ok=True)
    picture = topdown(world, path=[tuple(p) for p in report.path], labels=picture_labels(report.plan_objects))
    if not cv2.imwrite(str(png), picture):
        raise OSError(f"could not write the picture {png}")
