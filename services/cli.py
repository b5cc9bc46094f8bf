"""The `htnlift` command: the arguments of every subcommand, and a dispatch to the function of
the package that owns it. Every tool runs standalone (in-process) by default; the stack
commands start, stop and inspect the running services."""

from __future__ import annotations

import argparse
import importlib
import sys

from .common.config import SERVICE_NAMES, ConfigError, load_config
from .sim.perception import PERCEPTIONS

PERCEPTION_ARG = dict(
    default="gt",
    choices=PERCEPTIONS,
    help="what the robot's perception makes of each frame: gt (the simulator's depth and segmentation) or noisy "
    "(a learned segmenter's and depth estimator's errors; docs/perception.md) (default gt)",
)


def holdout_arguments(parser: argparse.ArgumentParser, help_n: str) -> None:
    """--holdout-floorplans N and --seed S, as `eval` and `plan-eval` take them."""
    parser.add_argument("--holdout-floorplans", type=int, default=0, metavar="N", help=help_n)
    parser.add_argument(
        "--seed", type=int, default=0, help="which floor plans --holdout-floorplans holds out (default 0)"
    )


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
    st.add_argument("--json", action="store_true", help='print JSON: {"services": [...], ...}')
    sv = sub.add_parser("serve", help="run one service in the foreground")
    sv.add_argument("service", choices=SERVICE_NAMES)
    sub.add_parser("router", help="run the Zenoh router in the foreground")
    sub.add_parser("supervise", help="run the supervisor in the foreground (what `up` starts)")
    sub.add_parser("config", help="print the effective configuration as JSON")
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
    lp = sub.add_parser(
        "learn",
        help="learn generalized HTN methods from demonstrations and write HDDL domains",
        description="Constructs a method per annotation of every trajectory under --data, clusters "
        "them, merges each cluster into recipes and common methods, and writes one HDDL "
        "domain per cluster as a new version under --out (the last good version stays in "
        "force if anything fails).",
    )
    lp.add_argument(
        "--data", required=True, help="directory searched for traj_data.json at any depth (the train split)"
    )
    lp.add_argument("--out", default="", help="the domain store (default: planner.domains, .htnlift/domains)")
    lp.add_argument(
        "--variation",
        default="relevant",
        help="method sentences: full, no_arguments, no_subtasks, neither, structure, relevant",
    )
    lp.add_argument("--encoder", default="tfidf", help="tfidf (default), minilm, or embed (the llm service's Embed)")
    lp.add_argument("--algorithm", default="kmeans", choices=["kmeans", "dbscan"])
    lp.add_argument("--k", type=int, default=7, help="k-means clusters (default 7)")
    lp.add_argument("--seed", type=int, default=0)
    lp.add_argument(
        "--keyphrases",
        action="store_true",
        help="append LLM keyphrases to the method sentences (the dissertation's prompt; cached per sentence)",
    )
    lp.add_argument(
        "--namer",
        default="rules",
        choices=["rules", "llm"],
        help="how hierarchical methods are named from their goal sentences: rules (word rules, default) or llm "
        "(NL2FL by the LLM's template prompt with its one-shot sentence, as the dissertation does; cached per "
        "sentence, model and prompt)",
    )
    lp.add_argument(
        "--concurrency",
        type=int,
        default=16,
        help="LLM names and keyphrases asked at once (default 16; vLLM batches them, transformers serves one by one)",
    )
    lp.add_argument(
        "--through-stack",
        action="store_true",
        help="ask the running llm service for names, keyphrases and embeddings",
    )
    lp.add_argument(
        "--faithful",
        action="store_true",
        help="the dissertation's unpruned domains: keep every recipe and common method the merge finds, and name "
        "roles from NL2FL of each annotation instead of ALFRED's pddl_params",
    )
    lp.add_argument("--announce", action="store_true", help="announce the new version on the bus (planners load it)")
    lp.add_argument("--json", metavar="OUT", help="write the run's summary as JSON")
    pa = sub.add_parser(
        "parse",
        help="parse one instruction into a formal goal (NL2FL)",
        description="Prints the formal goal (task type, object, parent, movable receptacle, toggle, "
        "sliced, and the dissertation's m_name/m_args) of an instruction.",
    )
    pa.add_argument("goal", help='the goal sentence, e.g. "Put a chilled apple on the table."')
    pa.add_argument("--step", action="append", default=[], help="a step-by-step instruction (repeatable)")
    pa.add_argument(
        "--scene-class",
        action="append",
        default=[],
        help="a class present in the scene, once per instance (repeatable)",
    )
    pa.add_argument("--parser", default="", help="learned (default), llm, or dissertation")
    pa.add_argument("--through-stack", action="store_true", help="ask the running llm service instead of in-process")
    ev = sub.add_parser(
        "parse-eval",
        help="parse every annotation under a directory and score against the ground truth",
        description="Parses the goal sentence (and with --inputs goal+steps the step-by-step "
        "instructions) of every annotation of every trajectory under --data, and compares "
        "the formal goal with the trajectory's task_type and pddl_params. The parser sees "
        "the scene's classes (instances and fixed receptacles) unless --no-scene.",
    )
    ev.add_argument("--data", required=True, help="directory searched for traj_data.json at any depth")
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
    ge = sub.add_parser(
        "generate",
        help="generate text with the configured LLM backend, optionally constrained",
        description="Sends one prompt to the LLM backend (in-process by default) and prints the text. "
        "--json-schema FILE or --choice (repeatable) constrain the output.",
    )
    ge.add_argument("prompt")
    ge.add_argument("--system", default="", help="a system message (the prompt then goes as a chat user message)")
    ge.add_argument("--max-tokens", type=int, default=64)
    ge.add_argument("--temperature", type=float, default=0.0)
    ge.add_argument("--json-schema", metavar="FILE", help="a JSON schema the output must follow")
    ge.add_argument("--choice", action="append", default=[], help="an allowed output (repeatable)")
    ge.add_argument("--through-stack", action="store_true", help="ask the running llm service instead of in-process")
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
    me.add_argument("--noise", default="", help="segmentation noise, e.g. miss=0.1,misclassify=0.05,merge=0.02")
    me.add_argument("--limit", type=int, help="an evenly spread sample of N trajectories")
    me.add_argument("--seed", type=int, default=0)
    me.add_argument("--perception", **PERCEPTION_ARG)
    me.add_argument("--png-dir", help="write the first maps as PNGs here")
    me.add_argument("--json", metavar="OUT", help="write the report as JSON")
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
    tp = sub.add_parser("topdown", help="draw a trajectory's scene from above as a PNG")
    tp.add_argument("--scene", required=True, help="a trajectory directory or traj_data.json")
    tp.add_argument("--out", required=True, help="the PNG to write")
    tp.add_argument(
        "--after-expert", action="store_true", help="draw the state after replaying the expert, with its path"
    )
    bp = sub.add_parser("bench", help="regenerate a measured report in docs/")
    bp.add_argument(
        "target",
        choices=[
            *("world", "planner", "learner", "vision", "language", "language-selection", "hddl"),
            *("reliability", "soak", "llm", "perception", "start-states"),
        ],
        help="world: expert replay and simulator speed; planner: plan-eval and scaling; "
        "soak: --episodes N through the running stack (htnlift up first), memory and file descriptors sampled; "
        "reliability: hostile input, faults and load against the running processes (from a checkout); "
        "hddl: the IPC 2020 domains with every backend, plans verified by PANDA; "
        "learner: clustering tables; vision: map update time; language: parse-eval of every parser; "
        "llm: transformers against vLLM at 1, 4 and 16 requests in flight, and the dissertation's pipeline on "
        "every valid_seen annotation, and the learner with LLM names and keyphrases on the train split (from the venv "
        "with vLLM: make vllm); "
        "language-selection: the learned parser's parts, measured on held-out parts of the train split; "
        "perception: the noisy perception's parameters and what it does to frames; "
        "start-states: plan-eval on the floor-plan holdout from start states no demonstration recorded",
    )
    bp.add_argument("--domains", default="", help="planner: the learned domains (default: planner.domains)")
    bp.add_argument("--out", help="the Markdown report (default docs/<target>.md)")
    bp.add_argument("--ipc", default="../shared/ipc2020/total-order", help="hddl: the IPC 2020 domain folders")
    bp.add_argument("--per-domain", type=int, default=5, help="hddl: an even sample of N problems per domain (0: all)")
    bp.add_argument("--timeout", type=float, default=10.0, help="hddl: the hard timeout of every search (default 10)")
    bp.add_argument("--episodes", type=int, default=500, help="soak: how many episodes (default 500)")
    bp.add_argument("--data", default="", help="soak: the trajectories to cycle through (required for soak)")
    pl = sub.add_parser(
        "plan",
        help="plan any HDDL domain and problem (total order, IPC 2020 HDDL)",
        description="Plans a user's own HDDL domain and problem with one backend under a hard deadline and "
        "prints the plan in the IPC 2020 HTN plan format (primitive actions, root, and every decomposition). "
        "Outcomes: PLAN, UNSOLVABLE, TIMEOUT, ERROR, or UNSUPPORTED with the construct the backend lacks. "
        "Exit 0 on PLAN, 1 otherwise.",
    )
    pl.add_argument("domain", help="the domain file (.hddl)")
    pl.add_argument("problem", help="the problem file (.hddl)")
    pl.add_argument("--backend", default="", help="inprocess, aries or panda (default: planner.backend)")
    pl.add_argument("--timeout", type=float, help="hard deadline, seconds (default: planner.timeout_s, 5)")
    pl.add_argument("--out", help="write the plan here instead of printing it")
    pl.add_argument("--through-stack", action="store_true", help="ask the running planner service (PlanHDDL)")
    vf = sub.add_parser(
        "verify",
        help="check a plan with PANDA's verifier (pandaPIparser -v)",
        description="Runs PANDA's independent verifier on a plan in the IPC 2020 HTN format and says valid, or "
        "why not. Needs PANDA's binaries (`make panda`). Exit 0 when valid.",
    )
    vf.add_argument("domain", help="the domain file (.hddl)")
    vf.add_argument("problem", help="the problem file (.hddl)")
    vf.add_argument("plan", help="the plan file (IPC 2020 HTN plan format)")
    dm = sub.add_parser(
        "domains",
        help="the domain version in force and its domains (exit 1 when none is loaded)",
        description="In-process: the version the planner would load from planner.domains. With "
        "--through-stack: the version the running planner service has loaded.",
    )
    dm.add_argument("--through-stack", action="store_true", help="ask the running planner service")
    hp = sub.add_parser(
        "health", help="exit 0 when a service answers SERVING, or the router accepts (container health checks)"
    )
    hp.add_argument("service", choices=(*SERVICE_NAMES, "router"))
    hp.add_argument("--timeout", type=float, default=2.0)
    return p


# command -> "module:function" (args, config) -> exit code, relative to this package
COMMANDS = {
    "up": "stack.commands:up",
    "down": "stack.commands:down",
    "status": "stack.commands:status",
    "router": "stack.commands:router",
    "domains": "planner.commands:domains",
    "supervise": "stack.commands:supervise",
    "config": "stack.commands:show_config",
    "health": "stack.commands:health",
    "learn": "learner.commands:learn",
    "parse": "llm.commands:parse",
    "generate": "llm.commands:generate",
    "replay": "evaluation.commands:replay",
    "plan": "planner.commands:plan",
    "verify": "planner.commands:verify",
    "plan-eval": "evaluation.commands:plan_eval",
    "parse-eval": "evaluation.commands:parse_eval",
    "map-eval": "evaluation.commands:map_eval",
    "topdown": "evaluation.commands:topdown",
    "bench": "evaluation.commands:bench",
    "eval": "evaluation.commands:eval_command",
    "run": "evaluation.commands:run_command",
}


def serve(args, config) -> int:
    from .common.service import run_service

    spec = importlib.import_module(f"{__package__}.{args.service}.service").SPEC
    if args.service == "controller":  # its episodes are scored by the evaluation's oracle
        from .controller.service import with_scorer
        from .evaluation.episodes import score_episode

        spec = with_scorer(score_episode)
    return run_service(spec, config)


def main(argv: list[str] | None = None) -> int:
    from .stack.parent import die_with_supervisor

    die_with_supervisor()  # a supervised child does not outlive its supervisor
    args = _parser().parse_args(argv)
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        print(f"htnlift: configuration error: {exc}", file=sys.stderr)
        return 2
    if args.alfred_root:
        config.alfred_root = args.alfred_root
    try:
        if config.tls.enabled:
            from .common.rpc import configure_tls

            configure_tls(config.tls)  # every server and channel of this process
    except ConfigError as exc:
        print(f"htnlift: configuration error: {exc}", file=sys.stderr)
        return 2
    try:
        if args.command == "serve":
            return serve(args, config)
        module, _, function = COMMANDS[args.command].partition(":")
        return getattr(importlib.import_module(f"{__package__}.{module}"), function)(args, config)
    except Exception as exc:
        code = _exit_code(exc)
        if code is None:
            raise
        print(f"htnlift {args.command}: {exc}", file=sys.stderr)
        return code


def _exit_code(exc: Exception) -> int | None:
    """2 for bad input, 1 for a backend or service that failed; None: a bug, shown as is. (The
    error types are imported here, not at start: the router and services must start fast.)"""
    from .common.contracts import InstructionError, ServiceError
    from .llm.backends import BackendError

    if isinstance(exc, InstructionError):
        exc.args = (f"{exc.code}: {exc}",)
        return 2
    if isinstance(exc, (FileNotFoundError, ValueError)):  # bad input: a clear message, not a traceback
        return 2
    if isinstance(exc, (BackendError, ServiceError)):
        return 1
    return None


if __name__ == "__main__":
    sys.exit(main())
