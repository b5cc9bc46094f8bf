"""The learner's subcommand: learn (in-process; --through-stack asks the llm service for
embeddings and keyphrases); add_commands gives the CLI its arguments."""

from __future__ import annotations

import json
from pathlib import Path

from ..common.output import write_json
from .contrastive import ContrastiveOptions

_CONTRASTIVE = ContrastiveOptions()  # the defaults the CLI shows (chosen in docs/contrastive.md)


def add_commands(sub, names=None) -> None:
    """Adds the learner's subcommands to the CLI's subparsers `sub`: those named, in that order
    (all when None), each naming its handler "module:function" for the CLI to import."""
    for name in names or _PARSERS:
        _PARSERS[name](sub)


def _learn_parser(sub) -> None:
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
    lp.add_argument(
        "--encoder",
        default=None,
        choices=["tfidf", "minilm", "embed", "contrastive"],
        help="tfidf, minilm, embed (the llm service's Embed, with the dissertation's instruction), or "
        "contrastive (MiniLM's pooling trained here with InfoNCE on pairs the demonstrations give; trained once "
        "per data and options, then cached); default: learner.encoder (contrastive)",
    )
    lp.add_argument(
        "--positives",
        default=_CONTRASTIVE.positives,
        help="contrastive: which pairs are positives, any of (joined by commas): steps (a demonstration's relevant "
        "steps and the same with one left out), variations (a method's sentence and its relevant steps), "
        "annotators (the methods other annotators' sentences give the same demonstration); default all three",
    )
    lp.add_argument(
        "--temperature",
        type=float,
        default=_CONTRASTIVE.temperature,
        help=f"contrastive: InfoNCE's temperature (default {_CONTRASTIVE.temperature}; docs/contrastive.md)",
    )
    lp.add_argument(
        "--steps",
        type=int,
        default=_CONTRASTIVE.steps,
        help=f"contrastive: training steps of a batch each (default {_CONTRASTIVE.steps})",
    )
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
    lp.set_defaults(handler="learner.commands:learn")


_PARSERS = {"learn": _learn_parser}


def learn(args, config) -> int:
    from .pipeline import LearnOptions
    from .pipeline import learn as learn_domains

    out = Path(args.out) if args.out else config.resolve(config.planner.domains)
    opts = LearnOptions(
        variation=args.variation,
        encoder=args.encoder or config.learner.encoder,
        algorithm=args.algorithm,
        k=args.k,
        seed=args.seed,
        faithful=args.faithful,
        namer=args.namer,
        llm_concurrency=args.concurrency,
        contrastive=ContrastiveOptions(positives=args.positives, temperature=args.temperature, steps=args.steps),
    )
    if opts.encoder == "embed" or args.keyphrases or args.namer == "llm":
        from ..llm.client import RemoteLanguage, local_language

        language = RemoteLanguage(config.llm.target) if args.through_stack else local_language(config)
        if args.through_stack:  # no more at once than the service admits (it refuses the rest, RESOURCE_EXHAUSTED)
            opts.llm_concurrency = min(opts.llm_concurrency, max(1, config.llm.workers - 2))
        if args.namer == "llm":
            from .pipeline import names_cache_file

            opts.namer_fn = language.generate
            opts.namer_cache = names_cache_file(config.cache_path, "llm", config.llm.backend + config.llm.model)
        if opts.encoder == "embed":
            opts.embed_fn = language.embed
        if args.keyphrases:
            from .keyphrases import cache_file_for

            opts.keyphrase_fn = language.generate
            opts.keyphrase_cache = cache_file_for(
                config.cache_path, config.llm.backend + config.llm.model, args.variation
            )
    summary, version = learn_domains(Path(args.data), out, config.alfred_path, config.cache_path, opts)
    if args.announce:
        from ..common.bus import DOMAINS_KEY, Bus
        from ..common.messages import DomainVersionAnnounced

        with Bus(config.bus) as bus:
            bus.publish(
                DOMAINS_KEY, DomainVersionAnnounced(version.version, str(version.directory), version.manifest_sha256)
            )
    write_json(args.json, summary)
    clustering = {k: v for k, v in summary["clustering"].items() if k != "task_types"}
    print(json.dumps({k: v for k, v in summary.items() if k != "clustering"} | {"clustering": clustering}, indent=2))
    return 0
