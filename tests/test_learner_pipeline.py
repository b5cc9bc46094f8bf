"""`htnlift learn` on a small real sample: the JSON it reports, versioned and atomic output,
determinism, and domains that unified-planning parses and Aries solves problems with."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time

import pytest

from htnlift.common.alfred import TASK_TYPES, find_trajectories, load_ontology
from htnlift.common.domain_store import LATEST, resolve
from htnlift.common.goal import FormalGoal
from htnlift.evaluation.plans import execute_by_teleport
from htnlift.planner.backends.aries import AriesBackend
from htnlift.planner.domains import DomainRegistry
from htnlift.planner.engine import PlannerEngine
from htnlift.sim.oracle import Oracle

from .alfred import ALFRED_ROOT, copy_train_sample, needs_alfred, valid_seen, world_of
from .helpers import PROJECT_ROOT

pytestmark = needs_alfred


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    """Eight train demonstrations of each task type, under opaque names."""
    return copy_train_sample(tmp_path_factory.mktemp("train_sample"), 8)


def _learn(sample, out, *extra):
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "htnlift.cli",
            "learn",
            "--data",
            str(sample),
            "--out",
            str(out),
            "--json",
            str(out / "summary.json"),
            *(() if "--encoder" in extra else ("--encoder", "tfidf")),  # the encoder: tests/test_contrastive.py
            *extra,
        ],
        cwd=PROJECT_ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads((out / "summary.json").read_text()), p


def test_learn_writes_a_version_with_a_manifest(sample, tmp_path):
    out = tmp_path / "store"
    summary, p = _learn(sample, out)
    assert summary["demonstrations"] == 56 and summary["methods"] >= 56 * 3
    for key in ("silhouette", "davies_bouldin", "calinski_harabasz", "ari", "nmi", "purity", "clusters"):
        assert key in summary["clustering"]
    assert (
        summary["recipes"] >= 7
        and "common_methods" in summary
        and set(summary["seconds"]) >= {"construct", "cluster", "hddl"}
    )
    assert "construct" in p.stderr  # progress bars
    version = resolve(out)
    assert version.version == "v0001" == (out / LATEST).read_text().strip()
    m = version.manifest
    assert set(m["domains"]) == set(TASK_TYPES) and m["inputs"]["data_sha256"] and m["metrics"]["clustering"]
    assert all(len(h) == 64 for h in m["files"].values())
    for paths in summary["domains"].values():
        assert all(p.endswith(".hddl") for p in paths)

    again, _ = _learn(sample, out)
    assert resolve(out).version == "v0002"
    first = {n: (out / "versions" / "v0001" / n).read_text() for n in m["files"]}
    second = {n: (out / "versions" / "v0002" / n).read_text() for n in m["files"]}
    assert first == second  # same input, same seed, same output

    bad = subprocess.run(
        [sys.executable, "-m", "htnlift.cli", "learn", "--data", str(tmp_path / "nowhere"), "--out", str(out)],
        cwd=PROJECT_ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and resolve(out).version == "v0002"  # the last good version stays


def test_learned_domains_plan_and_execute(sample, tmp_path):
    out = tmp_path / "store"
    _learn(sample, out)
    ont = load_ontology(ALFRED_ROOT)
    reg = DomainRegistry(ont)
    reg.load(out)
    assert reg.check() == {}  # every domain of the version parses
    engine = PlannerEngine(
        ont, reg, {"aries": AriesBackend()}, max_concurrent=2, default_timeout_s=5.0, default_backend="aries"
    )
    try:
        solved = 0
        for traj in [t for t in valid_seen() if t.task_type == "pick_and_place_simple"][:3]:
            w = world_of(traj)
            oracle = Oracle(w, FormalGoal.from_trajectory(traj))
            res = engine.plan(FormalGoal.from_trajectory(traj), oracle.scene_description(), timeout_s=20)
            if res.outcome == "PLAN" and execute_by_teleport(oracle, res.steps) is None and oracle.score().success:
                solved += 1
        assert solved >= 2
    finally:
        engine.close()


def test_learner_service_learns_and_announces(sample, tmp_path, measured):
    import time

    import grpc

    from htnlift.common.bus import DOMAINS_KEY, Bus
    from htnlift.common.messages import DomainVersionAnnounced
    from htnlift.common.pb import learner_pb2, learner_pb2_grpc
    from htnlift.stack.router import router_reachable

    from .helpers import spawn, stop, wait_serving, wait_until, write_stack_config

    path, cfg = write_stack_config(tmp_path, request_roots=[str(tmp_path), str(sample)])
    router = spawn(["router"], path, log=tmp_path / "router.log")
    proc = spawn(["serve", "learner"], path, log=tmp_path / "learner.log")
    heard = []
    try:
        wait_until(lambda: router_reachable(cfg), 15, "router")
        wait_serving(cfg.learner.target, proc)
        with Bus(cfg.bus) as bus, grpc.insecure_channel(cfg.learner.target) as ch:
            bus.subscribe(DOMAINS_KEY, lambda m, k: heard.append(m), expect=DomainVersionAnnounced)
            time.sleep(0.5)
            stub = learner_pb2_grpc.LearnerStub(ch)
            job = stub.Learn(
                learner_pb2.LearnRequest(data_dir=str(sample), out_dir=str(tmp_path / "store")), timeout=10
            ).job_id
            with pytest.raises(grpc.RpcError) as busy:
                stub.Learn(learner_pb2.LearnRequest(data_dir=str(sample), out_dir=str(tmp_path / "store")), timeout=10)
            assert busy.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            wait_until(
                lambda: stub.Status(learner_pb2.StatusRequest(job_id=job), timeout=5).state in ("done", "failed"),
                300,
                "learning done",
                period_s=0.5,
            )
            st = stub.Status(learner_pb2.StatusRequest(job_id=job), timeout=5)
            assert st.state == "done" and st.version == "v0001" and st.progress == 1.0, st.error
            wait_until(lambda: heard, 10, "announcement")
            assert heard[0].version == "v0001" and heard[0].directory.endswith("v0001")
            with pytest.raises(grpc.RpcError):
                stub.GetDomains(learner_pb2.GetDomainsRequest(version="v9999"), timeout=5)
            with pytest.raises(grpc.RpcError) as bad:
                stub.Learn(learner_pb2.LearnRequest(data_dir=str(tmp_path / "nowhere")), timeout=10)
            assert bad.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            # paths and names a caller gives are confined to the configured roots
            for req, code in [
                (learner_pb2.LearnRequest(data_dir="/"), "outside_roots"),
                (learner_pb2.LearnRequest(data_dir=str(tmp_path / ".." / "..")), "outside_roots"),
                (learner_pb2.LearnRequest(data_dir=str(sample), out_dir="/etc/htnlift"), "outside_roots"),
                (learner_pb2.LearnRequest(data_dir=str(sample / "d001" / "traj_data.json")), "not_a_directory"),
            ]:
                with pytest.raises(grpc.RpcError) as bad:
                    stub.Learn(req, timeout=10)
                assert bad.value.code() == grpc.StatusCode.INVALID_ARGUMENT and code in bad.value.details()
                measured(f"Learn {str(req).strip().replace(chr(10), ', ')[:80]}", f"INVALID_ARGUMENT {code}")
            with pytest.raises(grpc.RpcError) as bad:
                stub.GetDomains(learner_pb2.GetDomainsRequest(version="../../../etc"), timeout=5)
            assert bad.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "bad_name" in bad.value.details()
            measured("GetDomains version='../../../etc'", "INVALID_ARGUMENT bad_name")
    finally:
        stop(proc)
        stop(router)


def test_faithful_domains_keep_every_recipe_and_parse_in_pandas_parser(sample, tmp_path):
    """--faithful: the dissertation's unpruned domains (every recipe, roles from NL2FL) are at
    least as large as the pruned ones, and PANDA's own parser reads both."""
    from htnlift.planner.backends.panda import find_panda

    pruned, _ = _learn(sample, tmp_path / "pruned")
    faithful, _ = _learn(sample, tmp_path / "faithful", "--faithful")
    assert faithful["options"]["faithful"] and not pruned["options"]["faithful"]
    assert faithful["recipes"] > pruned["recipes"]
    panda = find_panda()
    if panda is None:
        pytest.skip("PANDA's binaries are missing: run `make panda`")
    for store in (tmp_path / "pruned", tmp_path / "faithful"):
        version = resolve(store)
        for hddl in sorted(version.directory.glob("*.hddl")):
            parsed = tmp_path / "parsed"
            run = subprocess.run(
                [panda["pandaPIparser"], str(hddl), str(_empty_problem(hddl, tmp_path)), str(parsed)],
                capture_output=True,
                text=True,
                timeout=120,
            )
            assert run.returncode == 0 and parsed.exists(), (hddl.name, run.stdout[-800:] + run.stderr[-800:])


def _empty_problem(domain_file, tmp_path):
    """A problem with no objects and the domain's top task left out: enough for the parser to
    read the domain."""
    import re

    name = re.search(r"\(define \(domain ([^\s)]+)", domain_file.read_text()).group(1)
    p = tmp_path / f"{domain_file.stem}-problem.hddl"
    p.write_text(f"(define (problem p) (:domain {name}) (:objects) (:htn :ordered-subtasks (and)) (:init))\n")
    return p


def test_nl2fl_roles_are_the_templates_object_and_location():
    from htnlift.learner.construct import nl2fl_goal

    assert nl2fl_goal(("Apple", "Microwave"), "Put the apple in the microwave.") == (
        "Apple",
        "Microwave",
        "",
        "",
        False,
    )
    assert nl2fl_goal(("Bread",), "Cut the bread with a knife.")[4] is True
    assert nl2fl_goal((), "Do it.") == ("", "", "", "", False)


def test_a_learner_with_an_empty_store_learns_the_default_domains_on_start(sample, tmp_path):
    """learner.learn_on_empty_store (on by default): a fresh `make up` gets domains with no
    `htnlift learn`. Here the ALFRED root's train split is the sample."""
    from htnlift.common.domain_store import resolve

    from .helpers import spawn, stop, wait_serving, wait_until, write_stack_config

    root = tmp_path / "alfred"
    (root / "json_2.1.0").mkdir(parents=True)
    (root / "json_2.1.0" / "train").symlink_to(sample)
    for name in ("layouts", "ontology.json"):
        (root / name).symlink_to(ALFRED_ROOT / name)
    store = tmp_path / "store"
    path, cfg = write_stack_config(
        tmp_path, alfred_root=str(root), planner={"domains": str(store)}, learner={"learn_on_empty_store": True}
    )
    router = spawn(["router"], path, log=tmp_path / "router.log")
    try:
        proc = spawn(["serve", "learner"], path, log=tmp_path / "learner.log")
        try:
            wait_serving(cfg.learner.target, proc)
            wait_until(lambda: (store / "LATEST").exists(), 300, "the default domains learned", period_s=0.5)
            assert resolve(store).version == "v0001"
        finally:
            stop(proc)
        # a store that has a version is left alone
        proc = spawn(["serve", "learner"], path, log=tmp_path / "learner-2.log")
        try:
            wait_serving(cfg.learner.target, proc)
            time.sleep(2)
            assert resolve(store).version == "v0001" and not (store / "versions" / "v0002").exists()
        finally:
            stop(proc)
    finally:
        stop(router)


def test_the_llm_namer_names_methods_by_nl2fl_of_the_goal_and_loses_nothing_on_a_crash(tmp_path):
    """`learn --namer llm`: each distinct goal sentence is asked once of the real model (the
    template prompt with its one-shot sentence), the names' arguments are ALFRED classes, a run
    that dies part-way keeps the answers it had, and a rerun asks only for the rest."""
    from htnlift.common.config import load_config
    from htnlift.learner.pipeline import LearnOptions, Stages, construct_all, names_cache_file
    from htnlift.llm.engine import LanguageEngine

    data = tmp_path / "train"
    for i, p in enumerate(find_trajectories(ALFRED_ROOT / "json_2.1.0" / "train")[:2]):
        (data / f"t{i}").mkdir(parents=True)
        shutil.copy(p, data / f"t{i}" / "traj_data.json")
    engine = LanguageEngine(load_config(None))
    asked: list[str] = []

    def generate(req):
        asked.append(req.messages[-1].content)
        if len(asked) == 3:
            raise RuntimeError("the backend died")
        return engine.generate(req)

    cache = names_cache_file(tmp_path, "llm", "smollm2")
    opts = LearnOptions(namer="llm", namer_fn=generate, namer_cache=cache, llm_concurrency=1, progress=False)
    with pytest.raises(RuntimeError, match="died"):
        construct_all(data, ALFRED_ROOT, tmp_path, opts, Stages(False))
    assert len(json.loads(cache.read_text())) == 2  # the two answers before the crash are kept

    asked.clear()
    opts.namer_fn = lambda req: asked.append(req.messages[-1].content) or engine.generate(req)
    ontology, trajs, methods = construct_all(data, ALFRED_ROOT, tmp_path, opts, Stages(False))
    goals = {a.task_desc for t in trajs for a in t.annotations}
    assert len(asked) == len(goals) - 2 and len(set(asked)) == len(asked)
    classes = ontology.objects | ontology.receptacles
    assert all(set(m.m_args) <= classes for m in methods)
    assert sum(bool(m.m_name) for m in methods) >= len(methods) // 2  # most answers are templates
    assert set(json.loads(cache.read_text())) == goals

    opts.namer_fn = lambda req: pytest.fail("asked again")
    _o, _t, again = construct_all(data, ALFRED_ROOT, tmp_path, opts, Stages(False))
    assert [(m.m_name, m.m_args) for m in again] == [(m.m_name, m.m_args) for m in methods]


def test_a_names_cache_with_entries_of_the_wrong_shape_names_them_again(tmp_path):
    """The names cache is input: entries that are not [name, [args]] are derived again, not used."""
    from htnlift.learner.pipeline import LearnOptions, goal_namer

    classes = frozenset(load_ontology(ALFRED_ROOT).world_classes)
    goals = ["Put an apple in the fridge.", "Look at a book under the lamp.", "Rinse a mug."]
    cache = tmp_path / "names.json"
    cache.write_text(json.dumps({goals[0]: "rm -rf /", goals[1]: [1, [2]], goals[2]: ["rinse", ["Mug"]]}))
    namer = goal_namer(goals, classes, LearnOptions(progress=False), cache)
    assert namer(goals[0]).m_args == ("Apple", "Fridge") and namer(goals[1]).m_name == "look"
    assert namer(goals[2]).m_args == ("Mug",)  # a good entry is kept
    assert all(isinstance(v[0], str) for v in json.loads(cache.read_text()).values())
