"""The evaluation's subcommands: replay, plan-eval, parse-eval, map-eval, topdown, bench (and
eval, in episode_tools.py). Each is a function (args, config) -> exit code; add_commands gives
the CLI their arguments. Nothing heavy is imported here: the CLI imports this module to build
its parser."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..common.output import write_json
from ..controller.commands import PERCEPTION_ARG
from ..sim.perception import PERCEPTIONS


def add_commands(sub, names=None) -> None:
    """Adds the evaluation's subcommands to the CLI's subparsers `sub`: those named, in that
    order (all when None), each naming its handler "module:function" for the CLI to import."""
    for name in names or _PARSERS:
        _PARSERS[name](sub)


def holdout_arguments(parser: argparse.ArgumentParser, help_n: str) -> None:
    """--holdout-floorplans N and --seed S, as `eval` and `plan-eval` take them."""
    parser.add_argument("--holdout-floorplans", type=int, default=0, metavar="N", help=help_n)
    parser.add_argument(
        "--seed", type=int, default=0, help="which floor plans --holdout-floorplans holds out (default 0)"
    )


def _replay_parser(sub) -> None:
    rp = sub.add_parser(
        "replay",
        help="replay expert demonstrations in the simulator and score them",
        description="Replays every trajectory's expert low_actions under --data in the simulator "
        "and scores ALFRED's goal conditions. Also reports how often the world's "
        "inferred starting receptacles agree with those the expert plans name.",
    )
    rp.add_argument("--data", required=True, help="directory searched for traj_data.json at any depth")
    rp.add_argument("--limit", type=int, help="replay only the first N trajectories (after --sample)")
    rp.add_argument("--sample", type=int, help="replay a random sample of N trajectories")
    rp.add_argument("--seed", type=int, default=0, help="seed of --sample (default 0)")
    rp.add_argument("--render", action="store_true", help="render depth and segmentation at every step (slower)")
    rp.add_argument("--json", metavar="OUT", help="write the full report as JSON")
    rp.set_defaults(handler="evaluation.commands:replay")


def _plan_eval_parser(sub) -> None:
    pe = sub.add_parser(
        "plan-eval",
        help="plan every trajectory's ground-truth goal on the oracle scene and execute it",
        description="For each trajectory under --data: the simulator's true scene and the "
        "ground-truth goal make an HDDL problem for the domain of its task type; the "
        "plan is executed in the simulator (navigation by teleport) and scored.",
    )
    pe.add_argument(
        "--domains",
        default="",
        help="the learner's output directory (its latest good version) or one version directory",
    )
    pe.add_argument("--data", default="", help="directory searched for traj_data.json at any depth")
    holdout_arguments(
        pe,
        "instead of --data and --domains: the trajectories of N train floor plans (chosen by --seed), "
        "planned with domains learned without them",
    )
    pe.add_argument(
        "--start-states",
        action="store_true",
        help="also plan from start states no demonstration recorded, each made from the trajectory's own scene "
        "by the simulator's actions: the object inside a closed cabinet or drawer, the appliance (or the "
        "receptacle) already open, the lamp already on, the object already in hand, one already placed; "
        "JSON's start_states gives success by each",
    )
    pe.add_argument("--backend", default="", help="inprocess (default), aries, or panda")
    pe.add_argument(
        "--timeout", type=float, help="hard deadline of each search, seconds (default: planner.timeout_s, 5)"
    )
    pe.add_argument("--limit", type=int, help="only the first N trajectories")
    pe.add_argument(
        "--through-stack", action="store_true", help="plan with the running planner service instead of in-process"
    )
    pe.add_argument("--json", metavar="OUT", help="write the full report as JSON")
    pe.set_defaults(handler="evaluation.commands:plan_eval")


def _parse_eval_parser(sub) -> None:
    ev = sub.add_parser(
        "parse-eval",
        help="parse every annotation under a directory and score against the ground truth",
        description="Parses the goal sentence (and with --inputs goal+steps the step-by-step "
        "instructions) of every annotation of every trajectory under --data, and compares "
        "the formal goal with the trajectory's task_type and pddl_params. The parser sees "
        "the scene's classes (instances and fixed receptacles) unless --no-scene.",
    )
    ev.add_argument("--data", help="directory searched for traj_data.json at any depth")
    ev.add_argument(
        "--never-paired",
        type=int,
        metavar="N",
        help="instead of --data: N goal sentences made of train's pick-and-place sentences, their "
        "object and parent swapped for a pair of classes no training goal has (the ontology allowing "
        "it); goal only, no scene. A parser that learned which classes go together fails them",
    )
    ev.add_argument("--seed", type=int, default=0, help="which sentences --never-paired makes (default 0)")
    ev.add_argument("--parser", default="", help="learned (default), llm, or dissertation")
    ev.add_argument("--inputs", default="goal+steps", choices=["goal", "goal+steps"])
    ev.add_argument("--no-scene", action="store_true", help="do not give the parser the scene's classes")
    ev.add_argument(
        "--limit", type=int, help="an evenly spread sample of N annotations (the LLM parsers take seconds each)"
    )
    ev.add_argument(
        "--through-stack", action="store_true", help="parse with the running llm service instead of in-process"
    )
    ev.add_argument(
        "--concurrency",
        type=int,
        default=1,
        help="parses in flight at once (1-64; a batching backend such as vllm answers them together)",
    )
    ev.add_argument("--json", metavar="OUT", help="write the report as JSON")
    ev.set_defaults(handler="evaluation.commands:parse_eval")


def _map_eval_parser(sub) -> None:
    me = sub.add_parser(
        "map-eval",
        help="explore each episode's scene, build the semantic map, score it against the truth",
        description="For each trajectory under --data the agent explores from the episode's start "
        "(random moves, or frontiers by fast marching and then close looks) for at most --steps "
        "actions, mapping every frame; then the map's inventory is scored: are the goal object "
        "and goal receptacle in it (found), is each within 0.5 m of a true one (located), how "
        "far is each mapped instance from the true object, how much floor was seen.",
    )
    me.add_argument("--data", required=True, help="directory searched for traj_data.json at any depth")
    me.add_argument("--explore", default="frontier", choices=["random", "frontier"])
    me.add_argument("--steps", type=int, default=300, help="exploration budget in actions (default 300)")
    me.add_argument(
        "--noise",
        default="",
        help="overrides of the noisy perception's parameters, implying --perception noisy, e.g. "
        "max_recall=0.9,confusion=0.05; the parameters are max_recall, size_px, confusion, merge, split, "
        "boundary_px, depth_sigma_m, depth_sigma_per_m, missing_depth, missing_per_m (docs/perception.md)",
    )
    me.add_argument("--limit", type=int, help="an evenly spread sample of N trajectories")
    me.add_argument("--seed", type=int, default=0)
    me.add_argument("--perception", **PERCEPTION_ARG)
    me.add_argument("--png-dir", help="write the first maps as PNGs here")
    me.add_argument("--json", metavar="OUT", help="write the report as JSON")
    me.set_defaults(handler="evaluation.commands:map_eval")


def _eval_parser(sub) -> None:
    ev2 = sub.add_parser(
        "eval",
        help="every annotation under a directory as one episode, scored (ALFRED's protocol)",
        description="Runs each annotation of each trajectory under --data as an episode: parse, explore "
        "and map, plan, act; scores task success, goal-condition success and their "
        "path-length-weighted versions, and attributes each failure to the first stage that "
        "went wrong. In-process by default; --through-stack sends each episode to the running "
        "controller service, which uses the running llm, vision and planner.",
    )
    ev2.add_argument("--data", default="", help="directory searched for traj_data.json at any depth")
    holdout_arguments(
        ev2,
        "instead of --data: leave N of the train split's floor plans (chosen by --seed) out of the parser, the "
        "search prior, the receptacle priors and the domains, and run their episodes (the estimate of unseen scenes)",
    )
    ev2.add_argument(
        "--perception",
        nargs="+",
        default=["gt"],
        choices=PERCEPTIONS,
        help="the perceptions to run the episodes under, each a row of the report: gt (the simulator's depth and "
        "segmentation), noisy (a learned segmenter's and depth estimator's errors; docs/perception.md) (default gt)",
    )
    ev2.add_argument("--limit", type=int, help="an evenly spread sample of N episodes")
    ev2.add_argument("--through-stack", action="store_true")
    ev2.add_argument("--domains", default="", help="in-process: the learned domains (default planner.domains)")
    ev2.add_argument("--explore-steps", type=int, default=0, help="exploration budget per episode (default 300)")
    ev2.add_argument(
        "--workers",
        type=int,
        default=1,
        help="in-process: run episodes in N processes, each with its own stack (default 1; one per core)",
    )
    ev2.add_argument("--json", metavar="OUT", help="write the summary and every episode as JSON")
    ev2.add_argument(
        "--report", metavar="DIR", help="write report.md (the dissertation's table 5.10 shape), PNG bars, episode logs"
    )
    ev2.set_defaults(handler="evaluation.episode_tools:eval_command")


def _topdown_parser(sub) -> None:
    tp = sub.add_parser("topdown", help="draw a trajectory's scene from above as a PNG")
    tp.add_argument("--scene", required=True, help="a trajectory directory or traj_data.json")
    tp.add_argument("--out", required=True, help="the PNG to write")
    tp.add_argument(
        "--after-expert", action="store_true", help="draw the state after replaying the expert, with its path"
    )
    tp.set_defaults(handler="evaluation.commands:topdown")


def _bench_parser(sub) -> None:
    bp = sub.add_parser("bench", help="regenerate a measured report in docs/")
    bp.add_argument(
        "target",
        choices=[
            *("world", "planner", "learner", "contrastive", "vision", "language", "language-selection"),
            *("language-roles", "hddl", "encoders"),
            *("reliability", "soak", "llm", "perception", "start-states", "robot", "plan-command", "results"),
        ],
        help="world: expert replay and simulator speed; planner: plan-eval and scaling; "
        "soak: --episodes N through the running stack (htnlift up first), memory and file descriptors sampled; "
        "reliability: hostile input, faults and load against the running processes (from a checkout); "
        "hddl: the IPC 2020 domains with every backend, plans verified by PANDA; "
        "plan-command: `htnlift plan`'s wall time beside the search time it prints (--per-domain, default 4 here); "
        "learner: clustering tables; encoders: the learned domains of each method encoder end to end (plan-eval "
        "and eval, gt and noisy, on the floor-plan holdout) and their common methods; contrastive: the contrastive method encoder's settings on a floor-plan holdout; "
        "vision: map update time; language: parse-eval of every parser; "
        "llm: transformers against vLLM at 1, 4 and 16 requests in flight, and the dissertation's pipeline on "
        "every valid_seen annotation, and the learner with LLM names and keyphrases on the train split (from the venv "
        "with vLLM: make vllm); "
        "language-selection: the learned parser's parts, measured on held-out parts of the train split; "
        "language-roles: each role's accuracy where the sentence names it plainly and where not, and sentences "
        "of class pairs train never has, on the floor-plan holdout; "
        "perception: the noisy perception's parameters and what it does to frames; "
        "start-states: plan-eval on the floor-plan holdout from start states no demonstration recorded; "
        "robot: a robot's bytes per frame before and after compression, and its map fed from the wire "
        "(with deploy/two-host.sh bench's rows, if written); "
        "results: the README's results table from every report's summary (--check: exit 1 when the README "
        "differs from it, and list the reports whose measured code changed since they were generated)",
    )
    bp.add_argument("--domains", default="", help="planner: the learned domains (default: planner.domains)")
    bp.add_argument("--out", help="the Markdown report (default docs/<target>.md)")
    bp.add_argument("--ipc", default="../shared/ipc2020/total-order", help="hddl: the IPC 2020 domain folders")
    bp.add_argument(
        "--per-domain",
        type=int,
        default=None,
        help="hddl (default 5), plan-command (default 4): problems per domain (0: all)",
    )
    bp.add_argument(
        "--timeout", type=float, default=10.0, help="hddl, plan-command: the hard timeout of every search (default 10)"
    )
    bp.add_argument(
        "--episodes", type=int, default=None, help="soak (default 500), encoders (default 400): how many episodes"
    )
    bp.add_argument("--data", default="", help="soak: the trajectories to cycle through (required for soak)")
    bp.add_argument("--check", action="store_true", help="results: check the README's table, write nothing")
    bp.add_argument(
        "--readme", default="README.md", help="results: the README whose table to write (default README.md)"
    )
    bp.set_defaults(handler="evaluation.commands:bench")


_PARSERS = {
    "replay": _replay_parser,
    "plan-eval": _plan_eval_parser,
    "parse-eval": _parse_eval_parser,
    "map-eval": _map_eval_parser,
    "eval": _eval_parser,
    "topdown": _topdown_parser,
    "bench": _bench_parser,
}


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
    from ..common.alfred import load_ontology
    from ..llm.commands import language_for
    from ..llm.lexicon import learn_lexicon
    from .parses import never_paired, training_goals
    from .parses import parse_eval as evaluate

    if bool(args.data) == (args.never_paired is not None):
        raise ValueError("give --data DIR or --never-paired N (one of them)")
    if args.never_paired is not None and not 1 <= args.never_paired <= 100_000:
        raise ValueError(f"--never-paired is 1 to 100000 sentences, not {args.never_paired}")
    split = config.training_split
    goals, labels, touched = training_goals(split)
    lexicon = learn_lexicon(goals, touched)
    items = None
    if args.never_paired is not None:
        ont = load_ontology(config.alfred_path)
        items = never_paired(goals, labels, lexicon, ont.accepts, args.never_paired, args.seed)
    engine = language_for(args, config)
    name = args.parser or config.llm.parser
    report = evaluate(
        lambda ins: engine.parse(ins, name),
        name,
        Path(args.data) if args.data else None,
        config.alfred_path,
        inputs="goal" if items else args.inputs,
        with_scene=not args.no_scene and not items,
        limit=args.limit,
        concurrency=args.concurrency,
        items=items,
        lexicon=lexicon,
    )
    if items:
        report["data"] = f"{len(items)} never-paired sentences from {split.directory} (seed {args.seed})"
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


def results(args) -> int:
    from .reports import stale_reports, update_readme

    readme = Path(args.readme)
    if not readme.is_file():
        raise FileNotFoundError(f"no README at {readme} (run from the checkout, or give --readme)")
    docs = readme.parent / "docs"
    for line in stale_reports(docs, readme.parent):
        print(f"stale: {line}")
    if args.check:
        current = update_readme(readme, docs, check=True)
        print(f"{readme}: results table {'matches the reports' if current else 'differs from the reports'}")
        return 0 if current else 1
    update_readme(readme, docs)
    print(f"wrote the results table of {readme}")
    return 0


def bench(args, config) -> int:
    if args.target == "results":
        return results(args)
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
    elif args.target == "language-roles":
        from .bench_language_roles import bench_language_roles

        bench_language_roles(config, out)
    elif args.target == "hddl":
        from .bench_hddl import bench_hddl

        bench_hddl(
            Path(args.ipc), out, per_domain=5 if args.per_domain is None else args.per_domain, timeout_s=args.timeout
        )
    elif args.target == "plan-command":
        from .bench_plan_command import bench_plan_command

        per_domain = 4 if args.per_domain is None else args.per_domain
        bench_plan_command(Path(args.ipc), out, per_domain=per_domain, timeout_s=args.timeout)
    elif args.target == "soak":
        from .bench_soak import bench_soak

        if not args.data:
            raise ValueError("bench soak needs --data DIR (the trajectories to run)")
        bench_soak(config, Path(args.data), 500 if args.episodes is None else args.episodes, out)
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
    elif args.target == "robot":
        from .bench_robot import bench_robot

        bench_robot(config, out)
    elif args.target == "contrastive":
        from .bench_contrastive import bench_contrastive

        bench_contrastive(config, out)
    elif args.target == "encoders":
        from .bench_encoders import EPISODES, bench_encoders

        if args.episodes is not None and args.episodes < 1:
            raise ValueError(f"bench encoders needs --episodes of at least 1 (got {args.episodes})")

        bench_encoders(config, out, limit=EPISODES if args.episodes is None else args.episodes)
    elif args.target == "vision":
        from .bench_vision import bench_vision

        bench_vision(config, out)
    else:
        from .bench_learner import bench_learner

        bench_learner(config, out)
    print(f"wrote {out}")
    return 0
