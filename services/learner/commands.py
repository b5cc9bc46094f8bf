"""The learner's subcommand: learn (in-process; --through-stack asks the llm service for
embeddings and keyphrases)."""

from __future__ import annotations

import json
from pathlib import Path

from ..common.output import write_json


def learn(args, config) -> int:
    from .pipeline import LearnOptions
    from .pipeline import learn as learn_domains

    out = Path(args.out) if args.out else config.resolve(config.planner.domains)
    opts = LearnOptions(
        variation=args.variation,
        encoder=args.encoder,
        algorithm=args.algorithm,
        k=args.k,
        seed=args.seed,
        faithful=args.faithful,
        namer=args.namer,
        llm_concurrency=args.concurrency,
    )
    if args.encoder == "embed" or args.keyphrases or args.namer == "llm":
        from ..llm.client import RemoteLanguage, local_language

        language = RemoteLanguage(config.llm.target) if args.through_stack else local_language(config)
        if args.through_stack:  # no more at once than the service admits (it refuses the rest, RESOURCE_EXHAUSTED)
            opts.llm_concurrency = min(opts.llm_concurrency, max(1, config.llm.workers - 2))
        if args.namer == "llm":
            from .pipeline import names_cache_file

            opts.namer_fn = language.generate
            opts.namer_cache = names_cache_file(config.cache_path, "llm", config.llm.backend + config.llm.model)
        if args.encoder == "embed":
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
