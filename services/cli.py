"""The `htnlift` command: one subcommand per tool. Every tool runs standalone (in-process)
by default; the stack commands start, stop and inspect the running services."""
from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path

from .common.config import SERVICE_NAMES, ConfigError, load_config, to_dict


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="htnlift",
        description="Learn generalized HTN methods from ALFRED demonstrations and language, plan with "
                    "them under hard timeouts, and act through a low-level controller; as services "
                    "over Zenoh and gRPC.",
        epilog="Configuration: --config FILE or HTNLIFT_CONFIG, overridden by HTNLIFT_* variables "
               "(see README). `htnlift COMMAND --help` explains each command.",
    )
    p.add_argument("--config", help="YAML configuration file (default: $HTNLIFT_CONFIG, else built-in defaults)")
    p.add_argument("--alfred-root", help="the ALFRED data (default: $HTNLIFT_ALFRED_ROOT, else ../shared/alfred)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    sub.add_parser("up", help="start the router and the five services under a supervisor, in the background")
    sub.add_parser("down", help="stop the running stack")
    st = sub.add_parser("status", help="health, pid, uptime and restarts of each service")
    st.add_argument("--json", action="store_true", help="print JSON: {\"services\": [...], ...}")
    sv = sub.add_parser("serve", help="run one service in the foreground")
    sv.add_argument("service", choices=SERVICE_NAMES)
    sub.add_parser("router", help="run the Zenoh router in the foreground")
    sub.add_parser("supervise", help="run the supervisor in the foreground (what `up` starts)")
    sub.add_parser("config", help="print the effective configuration as JSON")
    rp = sub.add_parser("replay", help="replay expert demonstrations in the simulator and score them",
                        description="Replays every trajectory's expert low_actions under --data in the simulator "
                                    "and scores ALFRED's goal conditions. Also reports how often the world's "
                                    "inferred starting receptacles agree with those the expert plans name.")
    rp.add_argument("--data", required=True, help="directory searched for traj_data.json at any depth")
    rp.add_argument("--limit", type=int, help="replay only the first N trajectories (after --sample)")
    rp.add_argument("--sample", type=int, help="replay a random sample of N trajectories")
    rp.add_argument("--seed", type=int, default=0, help="seed of --sample (default 0)")
    rp.add_argument("--render", action="store_true", help="render depth and segmentation at every step (slower)")
    rp.add_argument("--json", metavar="OUT", help="write the full report as JSON")
    pe = sub.add_parser("plan-eval", help="plan every trajectory's ground-truth goal on the oracle scene and execute it",
                        description="For each trajectory under --data: the simulator's true scene and the "
                                    "ground-truth goal make an HDDL problem for the domain of its task type; the "
                                    "plan is executed in the simulator (navigation by teleport) and scored.")
    pe.add_argument("--domains", required=True, help="the learner's output directory (its latest good version) or one version directory")
    pe.add_argument("--data", required=True, help="directory searched for traj_data.json at any depth")
    pe.add_argument("--backend", default="", help="inprocess (default), aries, or panda")
    pe.add_argument("--timeout", type=float, default=5.0, help="hard deadline of each search, seconds (default 5)")
    pe.add_argument("--limit", type=int, help="only the first N trajectories")
    pe.add_argument("--through-stack", action="store_true", help="plan with the running planner service instead of in-process")
    pe.add_argument("--json", metavar="OUT", help="write the full report as JSON")
    lp = sub.add_parser("learn", help="learn generalized HTN methods from demonstrations and write HDDL domains",
                        description="Constructs a method per annotation of every trajectory under --data, clusters "
                                    "them, merges each cluster into recipes and common methods, and writes one HDDL "
                                    "domain per cluster as a new version under --out (the last good version stays in "
                                    "force if anything fails).")
    lp.add_argument("--data", required=True, help="directory searched for traj_data.json at any depth (the train split)")
    lp.add_argument("--out", default="", help="the domain store (default: planner.domains, .htnlift/domains)")
    lp.add_argument("--variation", default="relevant", help="method sentences: full, no_arguments, no_subtasks, neither, structure, relevant")
    lp.add_argument("--encoder", default="tfidf", help="tfidf (default), minilm, or embed (the llm service's Embed)")
    lp.add_argument("--algorithm", default="kmeans", choices=["kmeans", "dbscan"])
    lp.add_argument("--k", type=int, default=7, help="k-means clusters (default 7)")
    lp.add_argument("--seed", type=int, default=0)
    lp.add_argument("--keyphrases", action="store_true",
                    help="append LLM keyphrases to the method sentences (the dissertation's prompt; cached per sentence)")
    lp.add_argument("--through-stack", action="store_true", help="ask the running llm service for keyphrases and embeddings")
    lp.add_argument("--announce", action="store_true", help="announce the new version on the bus (planners load it)")
    lp.add_argument("--json", metavar="OUT", help="write the run's summary as JSON")
    pa = sub.add_parser("parse", help="parse one instruction into a formal goal (NL2FL)",
                        description="Prints the formal goal (task type, object, parent, movable receptacle, toggle, "
                                    "sliced, and the dissertation's m_name/m_args) of an instruction.")
    pa.add_argument("goal", help="the goal sentence, e.g. \"Put a chilled apple on the table.\"")
    pa.add_argument("--step", action="append", default=[], help="a step-by-step instruction (repeatable)")
    pa.add_argument("--scene-class", action="append", default=[], help="a class present in the scene, once per instance (repeatable)")
    pa.add_argument("--parser", default="", help="learned (default), llm, or dissertation")
    pa.add_argument("--through-stack", action="store_true", help="ask the running llm service instead of in-process")
    ev = sub.add_parser("parse-eval", help="parse every annotation under a directory and score against the ground truth",
                        description="Parses the goal sentence (and with --inputs goal+steps the step-by-step "
                                    "instructions) of every annotation of every trajectory under --data, and compares "
                                    "the formal goal with the trajectory's task_type and pddl_params. The parser sees "
                                    "the scene's classes (instances and fixed receptacles) unless --no-scene.")
    ev.add_argument("--data", required=True, help="directory searched for traj_data.json at any depth")
    ev.add_argument("--parser", default="", help="learned (default), llm, or dissertation")
    ev.add_argument("--inputs", default="goal+steps", choices=["goal", "goal+steps"])
    ev.add_argument("--no-scene", action="store_true", help="do not give the parser the scene's classes")
    ev.add_argument("--limit", type=int, help="an evenly spread sample of N annotations (the LLM parsers take seconds each)")
    ev.add_argument("--through-stack", action="store_true", help="parse with the running llm service instead of in-process")
    ev.add_argument("--json", metavar="OUT", help="write the report as JSON")
    ge = sub.add_parser("generate", help="generate text with the configured LLM backend, optionally constrained",
                        description="Sends one prompt to the LLM backend (in-process by default) and prints the text. "
                                    "--json-schema FILE or --choice (repeatable) constrain the output.")
    ge.add_argument("prompt")
    ge.add_argument("--system", default="", help="a system message (the prompt then goes as a chat user message)")
    ge.add_argument("--max-tokens", type=int, default=64)
    ge.add_argument("--temperature", type=float, default=0.0)
    ge.add_argument("--json-schema", metavar="FILE", help="a JSON schema the output must follow")
    ge.add_argument("--choice", action="append", default=[], help="an allowed output (repeatable)")
    ge.add_argument("--through-stack", action="store_true", help="ask the running llm service instead of in-process")
    me = sub.add_parser("map-eval", help="explore each episode's scene, build the semantic map, score it against the truth",
                        description="For each trajectory under --data the agent explores from the episode's start "
                                    "(random moves, or frontiers by fast marching and then close looks) for at most --steps "
                                    "actions, mapping every frame; then the map's inventory is scored: are the goal object "
                                    "and goal receptacle in it (found), is each within 0.5 m of a true one (located), how "
                                    "far is each mapped instance from the true object, how much floor was seen.")
    me.add_argument("--data", required=True, help="directory searched for traj_data.json at any depth")
    me.add_argument("--explore", default="frontier", choices=["random", "frontier"])
    me.add_argument("--steps", type=int, default=300, help="exploration budget in actions (default 300)")
    me.add_argument("--noise", default="", help="segmentation noise, e.g. miss=0.1,misclassify=0.05,merge=0.02")
    me.add_argument("--limit", type=int, help="an evenly spread sample of N trajectories")
    me.add_argument("--seed", type=int, default=0)
    me.add_argument("--png-dir", help="write the first maps as PNGs here")
    me.add_argument("--json", metavar="OUT", help="write the report as JSON")
    ru = sub.add_parser("run", help="run one episode: an instruction in a scene, through the running stack",
                        description="Sends the instruction and scene to the running controller service, which parses "
                                    "it (llm), explores and maps (vision), plans (planner) and acts; prints the goal, "
                                    "the plan, the actions and the outcome, and draws the path from above.")
    ru.add_argument("instruction", help="the goal sentence, e.g. \"Put a washed apple in the fridge.\"")
    ru.add_argument("--scene", required=True, help="a trajectory directory (or traj_data.json) whose scene to load")
    ru.add_argument("--step", action="append", default=[], help="a step-by-step instruction (repeatable)")
    ru.add_argument("--data", default="", help="the split the scene belongs to (default: found from the scene's path)")
    ru.add_argument("--png", default="", help="the top-down PNG of the path (default: <run_dir>/run-<scene>.png)")
    ru.add_argument("--in-process", action="store_true", help="run standalone, without the stack")
    ru.add_argument("--domains", default="", help="--in-process: the learned domains (default planner.domains)")
    ev2 = sub.add_parser("eval", help="every annotation under a directory as one episode, scored (ALFRED's protocol)",
                         description="Runs each annotation of each trajectory under --data as an episode: parse, explore "
                                     "and map, plan, act; scores task success, goal-condition success and their "
                                     "path-length-weighted versions, and attributes each failure to the first stage that "
                                     "went wrong. In-process by default; --through-stack sends each episode to the running "
                                     "controller service, which uses the running llm, vision and planner.")
    ev2.add_argument("--data", required=True, help="directory searched for traj_data.json at any depth")
    ev2.add_argument("--limit", type=int, help="an evenly spread sample of N episodes")
    ev2.add_argument("--through-stack", action="store_true")
    ev2.add_argument("--domains", default="", help="in-process: the learned domains (default planner.domains)")
    ev2.add_argument("--explore-steps", type=int, default=0, help="exploration budget per episode (default 300)")
    ev2.add_argument("--json", metavar="OUT", help="write the summary and every episode as JSON")
    ev2.add_argument("--report", metavar="DIR", help="write report.md (the dissertation's table 5.10 shape), PNG bars, episode logs")
    tp = sub.add_parser("topdown", help="draw a trajectory's scene from above as a PNG")
    tp.add_argument("--scene", required=True, help="a trajectory directory or traj_data.json")
    tp.add_argument("--out", required=True, help="the PNG to write")
    tp.add_argument("--after-expert", action="store_true", help="draw the state after replaying the expert, with its path")
    bp = sub.add_parser("bench", help="regenerate a measured report in docs/")
    bp.add_argument("target", choices=["world", "planner", "learner", "vision", "language", "language-selection"],
                    help="world: expert replay and simulator speed; planner: plan-eval and scaling; "
                         "learner: clustering tables; vision: map update time; language: parse-eval of every parser; "
                         "language-selection: the learned parser's parts, measured on held-out parts of the train split")
    bp.add_argument("--domains", default="", help="planner: the learned domains (default: planner.domains)")
    bp.add_argument("--out", help="the Markdown report (default docs/<target>.md)")
    hp = sub.add_parser("health", help="exit 0 when a service answers SERVING (for container health checks)")
    hp.add_argument("service", choices=SERVICE_NAMES)
    hp.add_argument("--timeout", type=float, default=2.0)
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        print(f"htnlift: configuration error: {exc}", file=sys.stderr)
        return 2
    if args.alfred_root:
        config.alfred_root = args.alfred_root
    try:
        return _run(args, config)
    except (FileNotFoundError, ValueError) as exc:  # bad input: a clear message, not a traceback
        print(f"htnlift {args.command}: {exc}", file=sys.stderr)
        return 2


def _write_json(path: str | None, data: dict) -> None:
    if path:
        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_suffix(out.suffix + ".tmp")
        tmp.write_text(json.dumps(data, indent=2))
        tmp.replace(out)


def _language_engine(args, config):
    """The in-process LanguageEngine, or the running llm service behind the same methods."""
    if args.through_stack:
        from .llm.client import RemoteLanguage
        return RemoteLanguage(config.llm.target)
    from .llm.engine import LanguageEngine
    return LanguageEngine(config)


def _language(args, config) -> int:
    from .llm.backends import BackendError
    from .llm.client import LlmServiceError
    from .llm.parsers import Instruction, InstructionError
    engine = _language_engine(args, config)
    try:
        if args.command == "parse":
            from google.protobuf.json_format import MessageToDict
            result = engine.parse(Instruction(args.goal, tuple(args.step), tuple(args.scene_class)), args.parser)
            print(json.dumps({"goal": MessageToDict(result.goal, always_print_fields_with_no_presence=True),
                              "template": result.template}, indent=2, default=str))
            return 0
        if args.command == "generate":
            from .common.pb import llm_pb2
            req = llm_pb2.GenerateRequest(max_tokens=args.max_tokens, temperature=args.temperature, choices=args.choice)
            if args.system:
                req.messages.extend([llm_pb2.ChatMessage(role="system", content=args.system),
                                     llm_pb2.ChatMessage(role="user", content=args.prompt)])
            else:
                req.prompt = args.prompt
            if args.json_schema:
                req.json_schema = Path(args.json_schema).read_text()
            print(engine.generate(req).text)
            return 0
        from .llm.evaluate import parse_eval
        name = args.parser or config.llm.parser
        report = parse_eval(lambda ins: engine.parse(ins, name), name, Path(args.data), config.alfred_path,
                            inputs=args.inputs, with_scene=not args.no_scene, limit=args.limit)
        report["through_stack"] = bool(args.through_stack)
        _write_json(args.json, report)
        print(json.dumps({k: v for k, v in report.items() if k != "confusion"}, indent=2))
        return 0
    except InstructionError as exc:
        print(f"htnlift {args.command}: {exc.code}: {exc}", file=sys.stderr)
        return 2
    except (BackendError, LlmServiceError) as exc:
        print(f"htnlift {args.command}: {exc}", file=sys.stderr)
        return 1


def _run(args, config) -> int:
    if args.command == "serve":
        from .common.service import run_service
        spec = importlib.import_module(f"services.{args.service}.service").SPEC
        return run_service(spec, config)
    if args.command == "router":
        from .stack.router import run_router
        return run_router(config)
    if args.command == "supervise":
        from .stack.supervisor import run_supervisor
        return run_supervisor(config, args.config)
    if args.command == "config":
        print(json.dumps(to_dict(config), indent=2))
        return 0
    if args.command == "replay":
        from .controller.sim.replay import replay
        report = replay(Path(args.data), config.alfred_path, config.cache_path, limit=args.limit,
                        sample=args.sample, seed=args.seed, render=args.render)
        _write_json(args.json, report)
        summary = {k: report[k] for k in ("episodes", "success_rate", "goal_condition_rate", "steps_per_second")}
        summary["by_task_type"] = {t: round(v["success_rate"], 4) for t, v in report["by_task_type"].items()}
        summary["failure_causes"] = report["failure_causes"]
        summary["receptacle_inference_agreement"] = round(report["receptacle_inference"]["agreement"], 4)
        print(json.dumps(summary, indent=2))
        return 0
    if args.command == "plan-eval":
        from .planner.evaluate import plan_eval
        if args.through_stack:
            from .planner.client import RemotePlanner
            engine = RemotePlanner(config.planner.target)
        else:
            from .planner.service import make_engine
            config.planner.domains = str(Path(args.domains).resolve())
            engine = make_engine(config, strict=True)
        try:
            report = plan_eval(engine, Path(args.data), config.alfred_path, config.cache_path,
                               backend=args.backend, timeout_s=args.timeout, limit=args.limit)
        finally:
            engine.close()
        _write_json(args.json, report)
        print(json.dumps({k: v for k, v in report.items() if k != "failures"}, indent=2))
        return 0
    if args.command == "learn":
        from .learner.pipeline import LearnOptions, learn
        out = Path(args.out) if args.out else config.resolve(config.planner.domains)
        opts = LearnOptions(variation=args.variation, encoder=args.encoder, algorithm=args.algorithm, k=args.k, seed=args.seed)
        if args.encoder == "embed" or args.keyphrases:
            language = _language_engine(args, config)
            if args.encoder == "embed":
                opts.embed_fn = language.embed
            if args.keyphrases:
                from .learner.keyphrases import cache_file_for
                opts.keyphrase_fn = language.generate
                opts.keyphrase_cache = cache_file_for(config.cache_path, config.llm.backend + config.llm.model, args.variation)
        summary, version = learn(Path(args.data), out, config.alfred_path, config.cache_path, opts)
        if args.announce:
            from .common.bus import DOMAINS_KEY, Bus
            from .common.messages import DomainVersionAnnounced
            with Bus(config.bus) as bus:
                bus.publish(DOMAINS_KEY, DomainVersionAnnounced(version.version, str(version.directory), version.manifest_sha256))
        _write_json(args.json, summary)
        print(json.dumps({k: v for k, v in summary.items() if k != "clustering"} | {
            "clustering": {k: v for k, v in summary["clustering"].items() if k != "task_types"}}, indent=2))
        return 0
    if args.command in ("parse", "parse-eval", "generate"):
        return _language(args, config)
    if args.command in ("run", "eval"):
        from .controller.cli import run_command, eval_command
        return (run_command if args.command == "run" else eval_command)(args, config)
    if args.command == "map-eval":
        from .vision.evaluate import map_eval
        if args.steps < 1:
            raise ValueError("--steps must be at least 1")
        report = map_eval(Path(args.data), config.alfred_path, config.cache_path, args.explore, args.steps, args.noise,
                          args.limit, args.seed, Path(args.png_dir) if args.png_dir else None)
        _write_json(args.json, report)
        print(json.dumps({k: v for k, v in report.items() if k not in ("episodes_detail", "by_step")}, indent=2))
        return 0
    if args.command == "topdown":
        from .controller.sim.scenes import draw_scene
        draw_scene(Path(args.scene), config, Path(args.out), after_expert=args.after_expert)
        print(f"wrote {args.out}")
        return 0
    if args.command == "bench":
        from .common.config import PROJECT_ROOT
        out = Path(args.out) if args.out else PROJECT_ROOT / "docs" / f"{args.target}.md"
        if args.target == "world":
            from .controller.sim.bench import bench_world
            bench_world(config.alfred_path, config.cache_path, out)
        elif args.target == "planner":
            from .planner.bench import bench_planner
            bench_planner(config, Path(args.domains) if args.domains else config.resolve(config.planner.domains), out)
        elif args.target == "language":
            from .llm.bench import bench_language
            bench_language(config, out)
        elif args.target == "language-selection":
            from .llm.selection import bench_language_selection
            bench_language_selection(config, out)
        elif args.target == "vision":
            from .vision.bench import bench_vision
            bench_vision(config, out)
        else:
            from .learner.bench import bench_learner
            bench_learner(config, out)
        print(f"wrote {out}")
        return 0
    if args.command == "health":
        from .common.rpc import health_status
        status = health_status(config.service(args.service).target, timeout_s=args.timeout)
        print(f"{args.service}: {status}")
        return 0 if status == "SERVING" else 1
    from .stack import control
    if args.command == "up":
        return control.up(config, args.config)
    if args.command == "down":
        return control.down(config)
    if args.command == "status":
        status = control.stack_status(config)
        print(json.dumps(status, indent=2) if args.json else control.format_status(status))
        return 0 if all(s["healthy"] for s in status["services"]) else 1
    raise AssertionError(args.command)


if __name__ == "__main__":
    sys.exit(main())
