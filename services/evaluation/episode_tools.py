"""`htnlift eval`: episodes in-process (controller.scoring.run_scored_episode), in worker
processes or through the running controller service (controller.scoring.remote_episode), scored
by the same controller.scoring.score_episode either way; and the floor-plan holdout `eval` and
`plan-eval` train for."""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path

from ..common.pb import controller_pb2_grpc
from ..common.rpc import channel
from ..controller.episode import EpisodeLimits
from ..controller.scoring import EpisodeReport, remote_episode, run_scored_episode
from ..sim.knowledge import load_split
from ..sim.perception import perception_of
from .episodes import episodes_of, summarize, write_report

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


def run_in_workers(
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
        run = lambda t, i: remote_episode(stub, t, i, str(data), args.explore_steps, perception=perception)  # noqa: E731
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
                rows = run_in_workers(eps, args.workers, config, domains, data, limits, perception, done)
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


def holdout_domain_store(cache_path: Path, split, encoder: str) -> Path:
    """Where a holdout's domains are learned: keyed by the learner's version and method encoder
    too, so domains an older learner (or another encoder) wrote are not reused."""
    from ..learner.pipeline import LEARNER_VERSION

    return Path(cache_path) / "holdout-domains" / f"{split.key()}-v{LEARNER_VERSION}{_encoder_suffix(encoder)}"


def _encoder_suffix(encoder: str) -> str:
    return "" if encoder == "tfidf" else f"-{encoder}"  # tfidf's store keeps the name it always had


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
    domains = holdout_domain_store(config.cache_path, config.training_split, config.learner.encoder)
    try:
        resolve(domains)
    except DomainStoreError:  # none learned for this holdout yet
        print(f"learning the domains without the {n} held-out floor plans into {domains}", flush=True)
        opts = LearnOptions(held_out_floor_plans=frozenset(held), encoder=config.learner.encoder)
        learn(train, domains, config.alfred_path, config.cache_path, opts)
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
