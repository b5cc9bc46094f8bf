"""`htnlift learn`: from the train demonstrations to a versioned directory of HDDL domains.

Stages (each a pure function, see their modules): construct methods (NL2FL names, cached),
sentences, embedding, clustering, generalization per cluster, HDDL per cluster. Artifacts are
written atomically as a new version (services/common/domain_store.py) only once every domain
parses; a run that fails or is interrupted leaves the last good version in force."""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..common.alfred import data_hash, load_ontology
from ..common.alfred.loader import find_trajectories, load_trajectory
from ..common.alfred.ontology import puts_beyond_lists
from ..common.domain_store import DomainVersion, write_version
from ..common.json_cache import fill_cache, read_json_cache
from ..llm.client import EMBED_INSTRUCTION, MethodName, name_method
from . import cluster as clu
from .construct import HierarchicalMethod, hierarchical_methods
from .contrastive import ContrastiveOptions, contrastive_encoder
from .generalize import GeneralMethod, generalize
from .hddl_writer import all_classes, domain, learn_variants
from .parameterize import parameterize
from .sentences import as_words, sentence

# raised whenever the domains it writes change (2: variants for steps already done; 3: recipes
# that put the object in hand down first; 4: the puts the demonstrations made beyond the
# ontology's lists, in the manifest; 5: slices where the whole lies, inside an opened fridge or
# microwave too)
LEARNER_VERSION = 5


def outdated(version: DomainVersion) -> bool:
    """Written by an older learner (its domains lack what this one learns)."""
    return version.manifest.get("learner_version", 0) < LEARNER_VERSION


@dataclass
class LearnOptions:
    variation: str = "relevant"
    encoder: str = "tfidf"  # tfidf | minilm | embed (an Embed backend, given as embed_fn) | contrastive
    # contrastive: MiniLM's pooling trained on the demonstrations' own pairs (learner/contrastive.py),
    # trained once per data and options into the cache; method_encoder is the trained one
    contrastive: ContrastiveOptions = field(default_factory=ContrastiveOptions)
    method_encoder: Callable | None = field(default=None, repr=False)
    algorithm: str = "kmeans"  # kmeans | dbscan
    k: int = 7
    eps: float = 0.3
    seed: int = 0
    min_support: int = 2
    min_share: float = 0.01  # a recipe must cover this share of its cluster
    # the dissertation's unpruned domains: every recipe and common method the merge finds, and
    # roles named from NL2FL of the annotation instead of ALFRED's pddl_params
    faithful: bool = False
    namer: str = "rules"  # how hierarchical methods are named from goal sentences: rules | llm
    namer_fn: Callable | None = field(default=None, repr=False)  # namer llm: a Generate backend
    namer_cache: Path | None = None  # namer llm: names_cache_file(cache_dir, "llm", model)
    llm_concurrency: int = 16  # names and keyphrases asked at once (vLLM batches them)
    progress: bool = True
    embed_fn: Callable | None = field(default=None, repr=False)
    keyphrases: dict[str, list[str]] | None = field(default=None, repr=False)  # sentence -> LLM keyphrases
    keyphrase_fn: Callable | None = field(default=None, repr=False)  # a Generate backend: keyphrases made (and cached)
    keyphrase_cache: Path | None = None
    held_out_floor_plans: frozenset[str] = frozenset()  # demonstrations in these floor plans are not learned from


class Stages:
    def __init__(self, progress: bool):
        self.seconds: dict[str, float] = {}
        self.progress = progress
        self._t = 0.0

    def start(self, name: str) -> None:
        self._name, self._t = name, time.perf_counter()

    def done(self) -> None:
        self.seconds[self._name] = round(time.perf_counter() - self._t, 2)


def names_cache_file(cache_dir: Path, namer: str, model: str = "") -> Path:
    """Where NL2FL names of goal sentences are kept: per namer, and for the LLM per model and prompt."""
    if namer == "rules":
        return Path(cache_dir) / f"nl2fl-rules-v{LEARNER_VERSION}.json"
    from ..llm.client import TEMPLATE_PROMPT

    prompt = "|".join((model, TEMPLATE_PROMPT))
    return Path(cache_dir) / f"nl2fl-llm-{hashlib.sha256(prompt.encode()).hexdigest()[:12]}.json"


def goal_namer(
    goals: list[str], classes: frozenset[str], opts: LearnOptions, cache_file: Path
) -> Callable[[str], MethodName]:
    """NL2FL names for every distinct goal sentence (dissertation 4.6: a hierarchical method is
    named by NL2FL of its goal sentence), by the word rules or by the LLM's template prompt
    (`opts.namer_fn`, `opts.llm_concurrency` in flight), kept in a JSON file so a rerun, or a
    run after a crash, does not ask again."""
    if opts.namer == "rules":
        compute, concurrency = (lambda g: _as_json(name_method(g, classes))), 1
    elif opts.namer == "llm":
        if opts.namer_fn is None:
            raise ValueError("namer 'llm' needs a Generate backend (namer_fn)")
        from ..llm.client import llm_method_name

        compute = lambda g: _as_json(llm_method_name(g, opts.namer_fn, classes)[1])  # noqa: E731
        concurrency = opts.llm_concurrency
    else:
        raise ValueError(f"unknown namer {opts.namer!r}; namers are rules and llm")
    cache = read_json_cache(cache_file) or {}
    fill_cache(
        goals, compute, cache, cache_file, concurrency=concurrency, desc="names", progress=opts.progress, valid=_is_name
    )
    return lambda g: MethodName(cache[g][0], tuple(cache[g][1]))


def _is_name(v) -> bool:
    return (
        isinstance(v, list)
        and len(v) == 2
        and isinstance(v[0], str)
        and isinstance(v[1], list)
        and all(isinstance(a, str) for a in v[1])
    )


def _as_json(m: MethodName) -> list:
    return [m.m_name, list(m.m_args)]


def encode(sentences: list[str], opts: LearnOptions) -> np.ndarray:
    if opts.keyphrases:
        sentences = [s + " " + " ".join(opts.keyphrases.get(s, [])) for s in sentences]
    if opts.encoder == "tfidf":
        return clu.tfidf_encoder(sentences)
    if opts.encoder == "minilm":
        return clu.embed(sentences, clu.minilm_encoder)
    if opts.encoder == "embed":
        if opts.embed_fn is None:
            raise ValueError("encoder 'embed' needs an Embed backend")
        embed_fn = opts.embed_fn
        # every method sentence with the dissertation's equation 2.4 task (an instruction-tuned
        # encoder, SFR or e5-mistral, embeds the query under it; MiniLM takes none and ignores it)
        return clu.embed(sentences, lambda texts: embed_fn(texts, EMBED_INSTRUCTION))
    if opts.encoder == "contrastive":
        if opts.method_encoder is None:
            raise ValueError("encoder 'contrastive' needs its trained encoder (learn() trains it)")
        return clu.embed([as_words(s) for s in sentences], opts.method_encoder)
    raise ValueError(f"unknown encoder {opts.encoder!r}; encoders are {', '.join(clu.ENCODERS)}")


def construct_all(data_dir: Path, alfred_root: Path, cache_dir: Path, opts: LearnOptions, stages: Stages):
    ontology = load_ontology(alfred_root)
    classes = frozenset(ontology.objects | ontology.receptacles)
    stages.start("load")
    paths = find_trajectories(data_dir)
    if not paths:
        raise FileNotFoundError(f"no traj_data.json under {data_dir}")
    trajs = [load_trajectory(p) for p in tqdm(paths, desc="load", unit="traj", disable=not opts.progress)]
    trajs = [t for t in trajs if t.floor_plan not in opts.held_out_floor_plans]
    if not trajs:
        raise ValueError(f"every trajectory under {data_dir} is in a floor plan held out")
    stages.done()
    stages.start("construct")
    goals = [a.task_desc for t in trajs for a in t.annotations]
    namer = goal_namer(goals, classes, opts, opts.namer_cache or names_cache_file(cache_dir, opts.namer))
    methods: list[HierarchicalMethod] = []
    for t in tqdm(trajs, desc="construct", unit="traj", disable=not opts.progress):
        methods += hierarchical_methods(t, classes, namer, roles_from="nl2fl" if opts.faithful else "pddl")
    stages.done()
    return ontology, trajs, methods


def cluster_methods(methods: list[HierarchicalMethod], opts: LearnOptions, stages: Stages):
    stages.start("embed")
    sentences = [
        sentence(m, opts.variation) for m in tqdm(methods, desc="sentences", unit="m", disable=not opts.progress)
    ]
    if opts.keyphrase_fn is not None and opts.keyphrases is None:
        from .keyphrases import keyphrases

        opts.keyphrases = keyphrases(
            sentences, opts.keyphrase_fn, opts.keyphrase_cache, progress=opts.progress, concurrency=opts.llm_concurrency
        )
    X = encode(sentences, opts)
    stages.done()
    stages.start("cluster")
    truth = [m.task_type for m in methods]
    if opts.algorithm == "kmeans":
        labels = clu.kmeans(X, opts.k, opts.seed)
    elif opts.algorithm == "dbscan":
        labels = clu.dbscan(X, opts.eps)
    else:
        raise ValueError(f"unknown algorithm {opts.algorithm!r}")
    sc = clu.scores(X, labels, truth, seed=opts.seed)
    stages.done()
    return X, labels, sc, sentences


def learn(
    data_dir: Path,
    out_dir: Path,
    alfred_root: Path,
    cache_dir: Path,
    opts: LearnOptions | None = None,
    on_progress: Callable[[str, float], None] | None = None,
) -> tuple[dict, DomainVersion]:
    opts = opts or LearnOptions()
    stages = Stages(opts.progress)
    report = lambda stage, frac: on_progress(stage, frac) if on_progress else None  # noqa: E731
    report("construct", 0.0)
    ontology, trajs, methods = construct_all(data_dir, alfred_root, cache_dir, opts, stages)
    if opts.encoder == "contrastive" and opts.method_encoder is None:
        stages.start("train encoder")
        opts.method_encoder, _ = contrastive_encoder(methods, cache_dir, opts.contrastive, opts.progress)
        stages.done()
    report("cluster", 0.3)
    X, labels, sc, _sentences = cluster_methods(methods, opts, stages)
    mapping = clu.cluster_task_types(labels, [m.task_type for m in methods])
    report("generalize", 0.6)
    stages.start("generalize")
    generals: list[GeneralMethod] = []
    for c in tqdm(sorted(mapping), desc="generalize", unit="cluster", disable=not opts.progress):
        if c < 0:
            continue  # DBSCAN's noise
        idx = np.flatnonzero(labels == c)
        centroid = X[idx].mean(axis=0)
        base_i = idx[int(np.argmin(((X[idx] - centroid) ** 2).sum(axis=1)))]
        params = [parameterize(methods[i]) for i in idx]
        generals.append(
            generalize(
                c,
                mapping[c]["task_type"],
                params,
                parameterize(methods[base_i]),
                1 if opts.faithful else opts.min_support,
                0.0 if opts.faithful else opts.min_share,
            )
        )
    stages.done()
    report("hddl", 0.8)
    stages.start("hddl")
    variants = learn_variants([s for m in methods for s in m.subtasks])
    classes = all_classes(ontology)
    files: dict[str, str] = {}
    domains: dict[str, list[str]] = {}
    roles: dict[str, list[str]] = {}
    for g in generals:
        name = f"cluster{g.cluster}_{g.task_type}"
        text, rs = domain(g, variants, classes, name)
        files[f"{name}.hddl"] = text
        files[f"{name}.json"] = json.dumps(g.to_json(), indent=1, sort_keys=True)
        domains.setdefault(g.task_type, []).append(f"{name}.hddl")
        roles[name] = list(rs)
    for t in sorted({m.task_type for m in methods} - set(domains)):  # a type no cluster is mostly: its biggest share
        c = max((g for g in generals), key=lambda g: mapping[g.cluster]["counts"].get(t, 0))
        domains[t] = [f"cluster{c.cluster}_{c.task_type}.hddl"]
    _check_parse(files)
    stages.done()
    summary = {
        "demonstrations": len(trajs),
        "methods": len(methods),
        "unnamed_methods": sum(not m.m_name for m in methods),  # goal sentences no template was read from
        "options": {
            k: v
            for k, v in vars(opts).items()
            if k not in ("embed_fn", "keyphrases", "keyphrase_fn", "keyphrase_cache", "progress", "namer_fn")
            and k not in ("method_encoder", "contrastive")
            and k not in ("namer_cache", "llm_concurrency")
        }
        | {"keyphrases": bool(opts.keyphrases), "held_out_floor_plans": sorted(opts.held_out_floor_plans)}
        | ({"contrastive": asdict(opts.contrastive)} if opts.encoder == "contrastive" else {}),
        "clustering": sc.as_dict() | {"task_types": {str(k): v for k, v in mapping.items()}},
        "recipes": sum(len(g.recipes) for g in generals),
        "common_methods": sum(len(g.commons) for g in generals),
        "simple_methods": {t: len(v) for t, v in variants.items()},
        "seconds": stages.seconds,
    }
    manifest = {
        "learner_version": LEARNER_VERSION,
        "inputs": {"data_dir": str(data_dir), "data_sha256": data_hash(data_dir), "options": summary["options"]},
        "metrics": {
            "clustering": sc.as_dict(),
            "recipes": summary["recipes"],
            "common_methods": summary["common_methods"],
        },
        "domains": {t: {"files": fs} for t, fs in sorted(domains.items())},
        "roles": roles,
        # what the world took in the demonstrations: the recipes put a knife where it was put
        # there (the fridge a slice goes to), and the problem must say the receptacle takes it
        "accepts": sorted(set().union(*(puts_beyond_lists(t, ontology) for t in trajs))),
    }
    version = write_version(out_dir, files, manifest)
    summary["version"] = version.version
    summary["domains"] = {t: [str(version.directory / f) for f in fs] for t, fs in sorted(domains.items())}
    report("done", 1.0)
    return summary, version


def _check_parse(files: dict[str, str]) -> None:
    """Every domain must parse before anything is written."""
    import tempfile

    from unified_planning.io import PDDLReader

    with tempfile.TemporaryDirectory() as tmp:
        for name, text in files.items():
            if name.endswith(".hddl"):
                path = Path(tmp) / name
                path.write_text(text)
                try:
                    PDDLReader().parse_problem(str(path))
                except Exception as exc:
                    raise ValueError(f"learned domain {name} does not parse: {str(exc)[:300]}") from None
