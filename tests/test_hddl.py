"""Any HDDL problem: IPC 2020 domains planned by every backend, each plan checked by PANDA's
independent verifier; constructs a backend lacks answered UNSUPPORTED with their name; the
in-process search killed at its deadline; `htnlift plan` and `verify`; PlanHDDL through a
running planner service, with its limits."""

from __future__ import annotations

import gc
import multiprocessing
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import grpc
import pytest

from htnlift.common.config import load_config
from htnlift.common.pb import planner_pb2, planner_pb2_grpc
from htnlift.planner import hddl
from htnlift.planner.backends.panda import find_panda
from htnlift.planner.engine import make_engine

from .helpers import PROJECT_ROOT, clean_env, spawn, stop, wait_serving, write_stack_config

IPC = PROJECT_ROOT.parent / "shared" / "ipc2020" / "total-order"
needs_ipc = pytest.mark.skipif(not IPC.is_dir(), reason=f"the IPC 2020 domains are not at {IPC}")
needs_panda = pytest.mark.skipif(find_panda() is None, reason="PANDA's binaries are missing: run `make panda`")
pytestmark = [needs_ipc, pytest.mark.timeout(600)]
BACKENDS = ("inprocess", "aries", "panda", "portfolio")

FORALL_DOMAIN = """(define (domain tiny) (:requirements :typing :hierarchy :universal-preconditions)
  (:types thing) (:predicates (done ?x - thing))
  (:task finish :parameters (?x - thing))
  (:method finish-it :parameters (?x - thing) :task (finish ?x) :ordered-subtasks (and (mark ?x)))
  (:action mark :parameters (?x - thing) :precondition () :effect (done ?x)))"""
FORALL_PROBLEM = """(define (problem p) (:domain tiny) (:objects a b - thing)
  (:htn :ordered-subtasks (and (finish a))) (:init) (:goal (forall (?x - thing) (done ?x))))"""
PARTIAL_DOMAIN = FORALL_DOMAIN.replace(
    ":ordered-subtasks (and (mark ?x))", ":subtasks (and (t1 (mark ?x)) (t2 (mark ?x)))"
)
PARTIAL_PROBLEM = FORALL_PROBLEM.replace("(:goal (forall (?x - thing) (done ?x)))", "(:goal (done a))")


def _files(domain: str, problem: str) -> tuple[Path, Path]:
    return IPC / domain / "domain.hddl", IPC / domain / problem


@pytest.fixture(scope="module")
def engine():
    eng = make_engine(load_config(None, env={}))
    yield eng
    eng.close()


def _plan(engine, backend: str, d: Path, p: Path, timeout_s: float = 20.0):
    return engine.plan_hddl(d.read_text(), p.read_text(), backend, timeout_s)


@needs_panda
@pytest.mark.parametrize(
    "domain,problem",
    [("Childsnack", "p01.hddl"), ("Depots", "p01.hddl"), ("Barman-BDI", "pfile01.hddl"), ("Transport", "pfile01.hddl")],
)
def test_every_backend_plans_and_the_verifier_accepts_every_plan(engine, tmp_path, domain, problem):
    d, p = _files(domain, problem)
    verifier = find_panda()["pandaPIparser"]
    for backend in BACKENDS:
        out = _plan(engine, backend, d, p)
        assert out.outcome == "PLAN", (backend, out.reason)
        plan = tmp_path / f"{backend}.plan"
        plan.write_text(out.plan)
        ok, said = hddl.verify(verifier, d, p, plan)
        assert ok, (backend, said[-1500:])
        assert out.actions and out.plan.startswith("==>") and "\nroot " in out.plan


@needs_panda
def test_aries_tree_follows_the_ordering_constraints_not_the_declaration_order(engine, tmp_path):
    """Transport's pfile09 declares its root tasks in one order and `:ordering` puts them in
    another: the tree's leaves must be the plan's actions in the plan's order."""
    d, p = _files("Transport", "pfile09.hddl")
    out = _plan(engine, "aries", d, p, timeout_s=30.0)
    assert out.outcome == "PLAN", out.reason
    plan = tmp_path / "aries.plan"
    plan.write_text(out.plan)
    ok, said = hddl.verify(find_panda()["pandaPIparser"], d, p, plan)
    assert ok, said[-1500:]


def test_the_in_process_tree_carries_no_unbound_variable(engine):
    """Depots' methods have parameters only a later primitive binds: each is bound in the tree."""
    d, p = _files("Depots", "p01.hddl")
    out = _plan(engine, "inprocess", d, p)
    assert out.outcome == "PLAN"
    objects = set(p.read_text().lower().split())
    for line in out.plan.splitlines():
        if "->" in line:
            args = line.split("->")[0].split()[2:]
            assert all(a.lower() in objects or a.lower().startswith(("truck", "hoist")) for a in args), line
            assert not any(a.startswith("_") for a in args), line


@pytest.mark.parametrize("backend", ["inprocess", "aries"])
def test_constructs_a_backend_lacks_are_unsupported_and_named(engine, backend):
    out = engine.plan_hddl(FORALL_DOMAIN, FORALL_PROBLEM, backend, 10)
    if backend == "inprocess":
        assert out.outcome == "UNSUPPORTED" and "forall" in out.reason
    else:  # Aries may take the quantified goal; then no plan reaches it (only a is marked)
        assert out.outcome in ("UNSUPPORTED", "UNSOLVABLE", "ERROR"), out.reason
    partial = engine.plan_hddl(PARTIAL_DOMAIN, PARTIAL_PROBLEM, "inprocess", 10)
    assert partial.outcome == "UNSUPPORTED" and "partially ordered" in partial.reason
    broken = engine.plan_hddl("(define (domain", PARTIAL_PROBLEM, backend, 10)
    assert broken.outcome == "UNSUPPORTED" and "reader" in broken.reason


@pytest.mark.parametrize("backend", BACKENDS)
def test_no_search_outlives_its_deadline(engine, backend):
    if backend in ("panda", "portfolio") and find_panda() is None:
        pytest.skip("PANDA's binaries are missing: run `make panda`")
    d, p = _files("Hiking", "p01.hddl")  # the in-process planner and Aries find nothing here for minutes
    # This process holds gigabytes of earlier tests' objects: a full collection set off by reading
    # the HDDL here (Aries's path reads it in this process) would be charged to the search. Frozen,
    # they are not scanned; a planner service's heap is a fraction of this.
    gc.collect()
    gc.freeze()
    before = _children()  # earlier tests' pools (joblib keeps its workers a while) are not this search's
    try:
        t0 = time.perf_counter()
        out = _plan(engine, backend, d, p, timeout_s=1.0)
        took = time.perf_counter() - t0
    finally:
        gc.unfreeze()
    assert took < 1.5, (backend, took, out.outcome)
    assert out.outcome in ("TIMEOUT", "PLAN"), out.reason
    assert not _children() - before, "a child process of the search outlived it"


def _children() -> set[int]:
    """This process's live multiprocessing children (Aries's servers are a pool that outlives any
    one search by design; a killed one is replaced)."""
    return {c.pid for c in multiprocessing.active_children() if c.is_alive()}


def _cli(*args: str, timeout: int = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "htnlift.cli", *args],
        cwd=PROJECT_ROOT,
        env=clean_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_htnlift_plan_and_verify_on_the_command_line(tmp_path):
    d, p = _files("Childsnack", "p01.hddl")
    out = tmp_path / "plan.txt"
    # a deadline for a loaded machine: this checks the command, not the search's speed (docs/hddl.md)
    run = _cli("plan", str(d), str(p), "--backend", "inprocess", "--timeout", "60", "--out", str(out))
    assert run.returncode == 0 and "PLAN (inprocess" in run.stderr, run.stderr
    assert out.read_text().startswith("==>")
    missing = _cli("plan", str(d), str(tmp_path / "none.hddl"))
    assert missing.returncode == 2 and "is not a file" in missing.stderr
    if find_panda() is None:
        return
    ok = _cli("verify", str(d), str(p), str(out))
    assert ok.returncode == 0 and ok.stdout.startswith("valid"), ok.stdout + ok.stderr
    bad = tmp_path / "bad.txt"
    bad.write_text(out.read_text().replace("\nroot", "\n999 make_sandwich sandw1 bread1 content1\nroot", 1))
    no = _cli("verify", str(d), str(p), str(bad))
    assert no.returncode == 1 and no.stdout.startswith("invalid"), no.stdout


@pytest.fixture
def planner(tmp_path):
    path, cfg = write_stack_config(tmp_path, planner={"domains": str(tmp_path / "none"), "timeout_s": 5})
    router = spawn(["router"], path, log=tmp_path / "router.log")
    proc = spawn(["serve", "planner"], path, log=tmp_path / "planner.log")
    try:
        wait_serving(cfg.planner.target, proc, timeout_s=60)
        with grpc.insecure_channel(cfg.planner.target) as ch:
            yield planner_pb2_grpc.PlannerStub(ch), cfg
    finally:
        stop(proc)
        stop(router)


def test_plan_hddl_through_the_service_with_its_limits(planner):
    stub, cfg = planner
    d, p = _files("Childsnack", "p01.hddl")
    req = planner_pb2.PlanHDDLRequest(domain=d.read_text(), problem=p.read_text(), backend="inprocess", timeout_s=20)
    resp = stub.PlanHDDL(req, timeout=60)
    assert resp.outcome == planner_pb2.PLAN and resp.actions > 0 and resp.plan.startswith("==>")
    unsupported = stub.PlanHDDL(
        planner_pb2.PlanHDDLRequest(domain=FORALL_DOMAIN, problem=FORALL_PROBLEM, backend="inprocess"), timeout=60
    )
    assert unsupported.outcome == planner_pb2.UNSUPPORTED and "forall" in unsupported.reason
    for bad, why in (
        (planner_pb2.PlanHDDLRequest(domain="", problem=p.read_text()), "empty"),
        (planner_pb2.PlanHDDLRequest(domain="x" * (hddl.MAX_TEXT_BYTES + 1), problem="y"), "limit"),
        (planner_pb2.PlanHDDLRequest(domain="d", problem="p", backend="../../bin/sh"), "backends are"),
    ):
        with pytest.raises(grpc.RpcError) as err:
            stub.PlanHDDL(bad, timeout=30)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and why in err.value.details()
    metrics = urllib.request.urlopen(f"http://127.0.0.1:{cfg.planner.metrics_port}/metrics", timeout=5).read().decode()
    assert 'htnlift_planner_search_seconds_count{backend="inprocess",domain="hddl",outcome="PLAN"} 1.0' in metrics


@needs_panda
def test_plans_of_learned_alfred_domains_pass_the_verifier(engine, tmp_path):
    """The learned domains and the problems the planner builds for valid_seen goals are HDDL that
    PANDA reads, and every backend's plan for them passes its verifier."""
    from htnlift.common.alfred import load_ontology
    from htnlift.common.domain_store import resolve
    from htnlift.common.goal import FormalGoal
    from htnlift.planner.domains import DomainRegistry
    from htnlift.planner.problem import build_problem
    from htnlift.sim.oracle import Oracle

    from .alfred import ALFRED_ROOT, first_of, world_of
    from .helpers import learned_domains

    ontology = load_ontology(ALFRED_ROOT)
    registry = DomainRegistry(ontology)
    registry.load(resolve(learned_domains()).directory)
    verifier = find_panda()["pandaPIparser"]
    for task_type in ("pick_and_place_simple", "pick_heat_then_place_in_recep", "pick_and_place_with_movable_recep"):
        traj = first_of(task_type)
        goal = FormalGoal.from_trajectory(traj)
        scene = Oracle(world_of(traj), goal).scene_description()
        dom = registry.for_task(task_type)[0]
        problem_text = build_problem(goal, scene, dom.info, ontology).to_hddl(dom.info.name)
        d, p = tmp_path / f"{task_type}-domain.hddl", tmp_path / f"{task_type}-problem.hddl"
        d.write_text(dom.text)
        p.write_text(problem_text)
        for backend in BACKENDS:
            out = engine.plan_hddl(dom.text, problem_text, backend, 20)
            assert out.outcome == "PLAN", (task_type, backend, out.reason)
            plan = tmp_path / f"{task_type}-{backend}.plan"
            plan.write_text(out.plan)
            ok, said = hddl.verify(verifier, d, p, plan)
            assert ok, (task_type, backend, said[-1500:])


@needs_ipc
@needs_panda
def test_the_plan_command_bench_sets_each_runs_wall_time_beside_its_search(tmp_path):
    ipc = tmp_path / "ipc" / "Childsnack"
    ipc.mkdir(parents=True)
    for name in ("domain.hddl", "p01.hddl"):
        (ipc / name).write_text((IPC / "Childsnack" / name).read_text())
    out = tmp_path / "plan-command.md"
    p = _cli("bench", "plan-command", "--ipc", str(ipc.parent), "--per-domain", "1", "--out", str(out), timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    row = next(line for line in out.read_text().splitlines() if line.startswith("| Childsnack | p01.hddl |"))
    outcome, search, wall, beyond = (cell.strip().removesuffix(" s") for cell in row.split("|")[3:7])
    assert outcome == "PLAN" and float(wall) > float(search) > 0 and float(beyond) > 0, row
