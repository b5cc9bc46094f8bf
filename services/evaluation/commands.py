"""The evaluation's subcommands: replay, plan-eval, parse-eval, map-eval, topdown, bench (and
eval and run, in episode_tools.py). Each is a function (args, config) -> exit code."""

from __future__ import annotations

import json
from pathlib import Path

from ..common.output import write_json
from .episode_tools import eval_command, run_command

__all__ = ["bench", "eval_command", "map_eval", "parse_eval", "plan_eval", "replay", "run_command", "topdown"]


def replay(args, config) -> int:
    from .replay import replay as replay_split

    report = replay_split(
        Path(args.data),
        config.alfred_path,
        config.cache_path,
        limit=args.limit,
        sample=args.sample,
        seed=args.seed,
        render=args.render,
    )
    write_json(args.json, report)
    summary = {k: report[k] for k in ("episodes", "success_rate", "goal_condition_rate", "steps_per_second")}
    summary["by_task_type"] = {t: round(v["success_rate"], 4) for t, v in report["by_task_type"].items()}
    summary["failure_causes"] = report["failure_causes"]
    summary["receptacle_inference_agreement"] = round(report["receptacle_inference"]["agreement"], 4)
    print(json.dumps(summary, indent=2))
    return 0


def plan_eval(args, config) -> int:
    from .episode_tools import holdout_of
    from .plans import plan_eval as evaluate

    held_out: frozenset[str] = frozenset()
    if (holdout := holdout_of(args, config, episodes=False)) is not None:
        data, held_out = config.training_split.directory, frozenset(holdout["floor_plans"])
    elif not args.data or not (args.domains or args.through_stack):
        raise ValueError("give --domains STORE and --data DIR, or --holdout-floorplans N (the floor-plan holdout)")
    else:
        data = Path(args.data)
    if args.through_stack:
        from ..planner.client import RemotePlanner

        engine = RemotePlanner(config.planner.target)
    else:
        from ..planner.client import local_planner

        config.planner.domains = str(Path(args.domains).resolve())
        engine = local_planner(config, strict=True)
    try:
        report = evaluate(
            engine,
            data,
            config.alfred_path,
            config.cache_path,
            backend=args.backend,
            timeout_s=args.timeout or config.planner.timeout_s,
            limit=args.limit,
            start_states=args.start_states,
            held_out=held_out,
        )
    finally:
        engine.close()
    if held_out:
        report["holdout"] = {"floor_plans": sorted(held_out), "seed": args.seed}
    write_json(args.json, report)
    print(json.dumps({k: v for k, v in report.items() if k != "failures"}, indent=2))
    return 0


def parse_eval(args, config) -> int:
    from ..llm.commands import language_for
    from .parses import parse_eval as evaluate

    engine = language_for(args, config)
    name = args.parser or config.llm.parser
    report = evaluate(
        lambda ins: engine.parse(ins, name),
        name,
        Path(args.data),
        config.alfred_path,
        inputs=args.inputs,
        with_scene=not args.no_scene,
        limit=args.limit,
        concurrency=args.concurrency,
    )
    report["through_stack"] = bool(args.through_stack)
    report["concurrency"] = args.concurrency
    write_json(args.json, report)
    print(json.dumps({k: v for k, v in report.items() if k != "confusion"}, indent=2))
    return 0


def map_eval(args, config) -> int:
    from .maps import map_eval as evaluate

    if args.steps < 1:
        raise ValueError("--steps must be at least 1")
    report = evaluate(
        Path(args.data),
        config.alfred_path,
        config.cache_path,
        args.explore,
        args.steps,
        args.noise,
        args.limit,
        args.seed,
        Path(args.png_dir) if args.png_dir else None,
        perception=args.perception,
    )
    write_json(args.json, report)
    print(json.dumps({k: v for k, v in report.items() if k not in ("episodes_detail", "by_step")}, indent=2))
    return 0


def topdown(args, config) -> int:
    from ..sim.scenes import draw_scene

    draw_scene(Path(args.scene), config, Path(args.out), after_expert=args.after_expert)
    print(f"wrote {args.out}")
    return 0


def bench(args, config) -> int:
    out = Path(args.out) if args.out else Path("docs") / f"{args.target}.md"
    if args.target == "world":
        from .bench_world import bench_world

        bench_world(config.alfred_path, config.cache_path, out)
    elif args.target == "planner":
        from .bench_planner import bench_planner

        bench_planner(config, Path(args.domains) if args.domains else config.resolve(config.planner.domains), out)
    elif args.target == "language":
        from .bench_language import bench_language

        bench_language(config, out)
    elif args.target == "language-selection":
        from .parser_selection import bench_language_selection

        bench_language_selection(config, out)
    elif args.target == "hddl":
        from .bench_hddl import bench_hddl

        bench_hddl(Path(args.ipc), out, per_domain=args.per_domain, timeout_s=args.timeout)
    elif args.target == "soak":
        from .bench_soak import bench_soak

        if not args.data:
            raise ValueError("bench soak needs --data DIR (the trajectories to run)")
        bench_soak(config, Path(args.data), args.episodes, out)
    elif args.target == "reliability":
        from .bench_reliability import bench_reliability

        bench_reliability(out)
    elif args.target == "llm":
        from .bench_llm import bench_llm

        bench_llm(config, out)
    elif args.target == "start-states":
        from .bench_start_states import bench_start_states

        bench_start_states(config, out)
    elif args.target == "perception":
        from .bench_perception import bench_perception

        bench_perception(config, out)
    elif args.target == "vision":
        from .bench_vision import bench_vision

        bench_vision(config, out)
    else:
        from .bench_learner import bench_learner

        bench_learner(config, out)
    print(f"wrote {out}")
    return 0
