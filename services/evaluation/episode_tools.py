"""`htnlift run` and `htnlift eval`: episodes in-process (episodes.run_scored_episode) or through
the running controller service, scored by the same episodes.score_episode either way."""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path

from ..common.pb import controller_pb2, controller_pb2_grpc
from ..common.rpc import call, channel
from ..controller.episode import EpisodeLimits
from ..sim.knowledge import load_split
from ..sim.perception import perception_of
from ..sim.scenes import split_dir_of
from ..sim.world import NAV_ACTIONS
from .episodes import EpisodeReport, episodes_of, run_scored_episode, summarize, write_report


def _remote_episode(
    stub,
    traj,
    annotation: int,
    data_dir: str,
    explore_steps: int = 0,
    instruction: str = "",
    steps: tuple[str, ...] = (),
    perception: str = "gt",
) -> EpisodeReport:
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


_WORKER: dict = {}  # one per worker process: its own in-process stack and the split


def _start_worker(config, domains: Path | None, data: Path, limits: EpisodeLimits, perception: str) -> None:
    import atexit

    import torch

    from ..controller.runtime import LocalStack

    torch.set_num_threads(1)  # one core per worker: workers, not threads, share the machine
    trajs, kb = load_split(data, config.alfred_path, config.cache_path, held_out=frozenset(config.held_out_floor_plans))
    stack = LocalStack(config, domains)
    atexit.register(stack.close)  # the planner's subprocesses end with the worker
    _WORKER.update(stack=stack, kb=kb, trajs={t.path: t for t in trajs}, limits=limits, perception=perception)


def _worker_episode(path: str, annotation: int) -> EpisodeReport:
    w = _WORKER
    return run_scored_episode(
        w["trajs"][path],
        annotation,
        w["kb"],
        w["stack"].make_runtime,
        w["limits"],
        perception=perception_of(w["perception"]),
    )


def _run_in_workers(
    eps, workers: int, config, domains, data: Path, limits, perception: str, on_report
) -> list[EpisodeReport]:
    """The episodes in `workers` processes, each with its own stack; reports in the episodes'
    order. An episode is a function of its inputs, so the split between workers changes nothing."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    reports: list[EpisodeReport | None] = [None] * len(eps)
    ctx = multiprocessing.get_context("spawn")  # no fork of a process holding threads and torch
    with ProcessPoolExecutor(
        workers, ctx, initializer=_start_worker, initargs=(config, domains, data, limits, perception)
    ) as pool:
        futures = {pool.submit(_worker_episode, t.path, i): k for k, (t, i) in enumerate(eps)}
        try:
            for f in as_completed(futures):
                reports[futures[f]] = f.result()
                on_report(reports[futures[f]])
        except BrokenProcessPool as exc:
            raise RuntimeError(f"an eval worker died ({exc}); see its output above") from None
    return reports


def _run_here(eps, args, config, kb, data: Path, limits, perception: str, on_report) -> list[EpisodeReport]:
    """The episodes one by one, in this process or through the running controller."""
    if args.through_stack:
        stub = controller_pb2_grpc.ControllerStub(channel(config.controller.target))
        run = lambda t, i: _remote_episode(stub, t, i, str(data), args.explore_steps, perception=perception)  # noqa: E731
        stack = None
    else:
        from ..controller.runtime import LocalStack

        stack = LocalStack(config, Path(args.domains) if args.domains else None)
        sensing = perception_of(perception)
        run = lambda t, i: run_scored_episode(t, i, kb, stack.make_runtime, limits, perception=sensing)  # noqa: E731
    reports = []
    try:
        for traj, i in eps:
            reports.append(run(traj, i))
            on_report(reports[-1])
    finally:
        if stack is not None:
            stack.close()
    return reports


def _check_domains(store: Path) -> None:
    from ..common.domain_store import DomainStoreError, resolve

    try:
        resolve(store)
    except DomainStoreError as exc:
        raise DomainStoreError(
            f"no domains to plan with: {exc}; learn them with `htnlift learn --data <the train split>` or give --domains"
        ) from None


def eval_command(args, config) -> int:
    from tqdm import tqdm

    holdout = holdout_of(args, config)
    if holdout is not None:
        data = config.training_split.directory
    elif not args.data:
        raise ValueError("give --data DIR (a split to run) or --holdout-floorplans N (the floor-plan holdout)")
    else:
        data = Path(args.data).resolve()
    trajs, kb = load_split(data, config.alfred_path, config.cache_path, held_out=frozenset(config.held_out_floor_plans))
    eps = episodes_of(trajs, args.limit)
    limits = EpisodeLimits()
    if args.explore_steps:
        limits.explore_steps = args.explore_steps
    if args.workers < 1:
        raise ValueError(f"--workers must be at least 1, not {args.workers}")
    if args.workers > 1 and args.through_stack:
        raise ValueError("--workers runs in-process stacks; through the stack, run more controller replicas instead")
    if not args.through_stack:  # every in-process stack loads them: a missing store is said once, before any episode
        _check_domains(Path(args.domains).resolve() if args.domains else config.resolve(config.planner.domains))
    perceptions = list(dict.fromkeys(args.perception))  # each once, in the order given
    if args.workers > 1 and holdout is None:  # the holdout's were, in prepare_holdout
        train_shared_models(config)
    summaries, reports = {}, []
    for perception in perceptions:  # the same episodes under each perception: one report row each
        t0 = time.perf_counter()
        desc = f"eval {perception}" + (f" ({args.workers} workers)" if args.workers > 1 else "")
        bar = tqdm(total=len(eps), desc=desc, unit="ep")
        succeeded = []

        def done(r: EpisodeReport, bar=bar, succeeded=succeeded) -> None:
            succeeded.append(r.success)
            bar.update(1)
            bar.set_postfix(success=f"{sum(succeeded) / len(succeeded):.0%}")

        try:
            if args.workers > 1:
                domains = Path(args.domains).resolve() if args.domains else None
                rows = _run_in_workers(eps, args.workers, config, domains, data, limits, perception, done)
            else:
                rows = _run_here(eps, args, config, kb, data, limits, perception, done)
        finally:
            bar.close()
        for r in rows:
            r.perception = perception
        reports += rows
        summaries[perception] = summarize(rows, time.perf_counter() - t0)
    summary = dict(summaries[perceptions[0]])
    summary["perception"] = perceptions[0]
    summary["data"], summary["through_stack"], summary["workers"] = str(data), bool(args.through_stack), args.workers
    if len(perceptions) > 1:
        summary["by_perception"] = summaries
    label = data.name
    if holdout is not None:
        summary["holdout"] = {"floor_plans": holdout["floor_plans"], "seed": args.seed}
        label = f"{data.name}, the {len(holdout['floor_plans'])} floor plans held out with seed {args.seed}"
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        detail = [{k: v for k, v in asdict(r).items() if k not in ("actions", "path")} for r in reports]
        out.write_text(json.dumps(summary | {"episodes_detail": detail}, indent=2))
    if args.report:
        import sys

        shown = [a if not a.startswith("/") else Path(a).name for a in sys.argv[1:]]
        write_report(Path(args.report), summary, reports, label, "htnlift " + " ".join(shown))
    print(json.dumps(summary, indent=2))
    return 0


def holdout_of(args, config, episodes: bool = True) -> dict | None:
    """The floor-plan holdout the command line asks for, prepared (prepare_holdout), with
    args.domains set to its domains; None when it asks for none."""
    if not args.holdout_floorplans:
        return None
    if args.data or args.through_stack or args.domains:
        raise ValueError(
            "--holdout-floorplans runs the train split's held-out floor plans in-process, with everything "
            "trained without them: it takes no --data, --domains or --through-stack"
        )
    holdout = prepare_holdout(config, args.holdout_floorplans, args.seed, episodes)
    args.domains = str(holdout["domains"])
    return holdout


def holdout_domain_store(cache_path: Path, split) -> Path:
    """Where a holdout's domains are learned: keyed by the learner's version too, so domains an
    older learner wrote are not reused."""
    from ..learner.pipeline import LEARNER_VERSION

    return Path(cache_path) / "holdout-domains" / f"{split.key()}-v{LEARNER_VERSION}"


def prepare_holdout(config, n: int, seed: int, episodes: bool = True) -> dict:
    """The floor-plan holdout: N of the train split's floor plans, chosen by seed, left out of
    everything learned (config.held_out_floor_plans: the parser and the search prior; the
    receptacle priors in load_split; the domains learned here into the cache, once per holdout).
    Without episodes, the domains alone (plan-eval needs no parser or search prior)."""
    from ..common.alfred.training import floor_plans_to_hold_out
    from ..common.domain_store import DomainStoreError, resolve
    from ..learner.pipeline import LearnOptions, learn

    train = config.training_split.directory
    held = floor_plans_to_hold_out(train, n, seed)
    config.held_out_floor_plans = list(held)
    domains = holdout_domain_store(config.cache_path, config.training_split)
    try:
        resolve(domains)
    except DomainStoreError:  # none learned for this holdout yet
        print(f"learning the domains without the {n} held-out floor plans into {domains}", flush=True)
        learn(train, domains, config.alfred_path, config.cache_path, LearnOptions(held_out_floor_plans=frozenset(held)))
    if episodes:
        train_shared_models(config)
    return {"floor_plans": list(held), "domains": domains}


def train_shared_models(config) -> None:
    """The learned parser and the search prior, trained here once into the cache, so the
    eval's worker processes load them instead of each training them side by side (with an
    empty cache, two workers spent their first minutes training the same parser)."""
    from ..controller.policy.search import load_search_prior
    from ..llm.learned import load_learned_parser

    load_learned_parser(
        config.training_split, config.cache_path, progress=True, finetune_encoder=config.llm.finetune_goal_encoder
    )
    load_search_prior(config.training_split, config.cache_path)


def run_command(args, config) -> int:
    from ..common.alfred.loader import load_trajectory
    from ..controller.service import trajectory_file

    traj = load_trajectory(trajectory_file(args.scene))
    data = args.data or str(split_dir_of(Path(traj.path)))
    own_goal = args.instruction not in [a.task_desc for a in traj.annotations]
    if args.in_process:
        import dataclasses

        from ..common.alfred.records import Annotation
        from ..controller.runtime import LocalStack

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
        stub = controller_pb2_grpc.ControllerStub(channel(config.controller.target))
        report = _remote_episode(
            stub, traj, 0, data, instruction=args.instruction, steps=tuple(args.step), perception=args.perception
        )
    png = Path(args.png) if args.png else config.run_path / f"run-{Path(traj.path).parent.name}.png"
    _draw(traj, report, config, png)
    if args.json:
        print(json.dumps(run_record(report, png), indent=2))
    else:
        print(run_summary(report, png))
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
