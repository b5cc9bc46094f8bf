"""In-process searches always stop: they run in worker processes, a worker that does not answer
by its deadline (here: one stopped with SIGSTOP, as a search stuck in one long step would be)
is killed, a cancelled search is killed within a second, and the next search gets a fresh
worker. Through the service, every search slot comes back (in-flight returns to zero)."""

from __future__ import annotations

import os
import re
import signal
import time
import urllib.request

import grpc
import pytest

from htnlift.common.alfred import load_ontology
from htnlift.common.goal import FormalGoal
from htnlift.common.pb import planner_pb2, planner_pb2_grpc
from htnlift.planner.backends.inprocess import InProcessBackend
from htnlift.planner.domains import DomainRegistry
from htnlift.planner.engine import PlannerEngine
from htnlift.sim.oracle import Oracle

from ..alfred import ALFRED_ROOT, first_of, needs_alfred, world_of
from ..helpers import spawn, stop, wait_serving, wait_until, write_stack_config
from ..planner_domains import write_domains

pytestmark = needs_alfred


def _problem(task_type: str, pred=lambda t: True):
    traj = first_of(task_type, pred)
    goal = FormalGoal.from_trajectory(traj)
    return goal, Oracle(world_of(traj), goal).scene_description()


@pytest.fixture(scope="module")
def engine(tmp_path_factory):
    ont = load_ontology(ALFRED_ROOT)
    reg = DomainRegistry(ont)
    reg.load(write_domains(tmp_path_factory.mktemp("stops") / "v1", ont, hard=True))
    backend = InProcessBackend()
    eng = PlannerEngine(
        ont, reg, {"inprocess": backend}, max_concurrent=2, default_timeout_s=5.0, default_backend="inprocess"
    )
    yield eng, backend
    eng.close()


def _alive(pid: int) -> bool:
    """Running (a zombie waiting to be reaped has stopped already)."""
    try:
        return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def _stopped_worker(backend: InProcessBackend) -> int:
    backend.pool.close()
    backend.warm(1)
    (pid,) = backend.pool.pids()
    os.kill(pid, signal.SIGSTOP)  # alive, never answers
    return pid


def test_a_worker_that_does_not_answer_is_killed_at_its_deadline(engine, measured):
    eng, backend = engine
    goal, scene = _problem("pick_and_place_simple")
    assert eng.plan(goal, scene, timeout_s=5).outcome == "PLAN"
    pid = _stopped_worker(backend)
    start = time.perf_counter()
    out = eng.plan(goal, scene, timeout_s=1.0)
    took = time.perf_counter() - start
    assert out.outcome == "TIMEOUT" and "killed" in out.reason, out.reason
    assert took < 1.5, took
    wait_until(lambda: not _alive(pid), 2, "the stuck worker gone")
    again = eng.plan(goal, scene, timeout_s=5)  # a fresh worker
    assert again.outcome == "PLAN" and pid not in backend.pool.pids()
    measured(
        "in-process search whose worker hangs (SIGSTOP), deadline 1 s",
        f"killed; TIMEOUT after {took:.2f} s; the next search PLAN",
    )


def test_a_cancelled_search_is_killed_within_a_second(engine, measured):
    eng, backend = engine
    goal, scene = _problem("pick_and_place_simple")
    pid = _stopped_worker(backend)
    asked = time.perf_counter() + 0.3
    out = eng.plan(goal, scene, timeout_s=30, cancelled=lambda: time.perf_counter() > asked)
    assert out.outcome == "ERROR" and "cancelled" in out.reason
    freed = time.perf_counter() - asked
    assert freed < 1.0
    measured("in-process search cancelled by its caller", f"worker killed {freed:.2f} s after the cancel")
    wait_until(lambda: not _alive(pid), 2, "the cancelled worker gone")


def test_a_long_search_stops_itself_at_its_deadline_and_keeps_its_worker(engine, measured):
    eng, backend = engine
    goal, scene = _problem("pick_cool_then_place_in_recep", lambda t: not t.pddl_params.object_sliced)
    eng.plan(goal, scene, timeout_s=0.5)
    before = backend.pool.pids()
    start = time.perf_counter()
    out = eng.plan(goal, scene, timeout_s=1.0)
    took = time.perf_counter() - start
    assert took < 1.5
    assert out.outcome == "TIMEOUT" and "stopped" in out.reason, out.reason
    measured("in-process hard search, deadline 1 s", f"stopped itself after {took:.2f} s")
    assert backend.pool.pids() == before  # it stopped itself: nothing to kill


def _inflight(cfg) -> float:
    text = urllib.request.urlopen(f"http://127.0.0.1:{cfg.planner.metrics_port}/metrics", timeout=5).read().decode()
    return float(re.search(r"^htnlift_planner_inflight (\S+)$", text, re.M).group(1))


def test_through_the_service_a_cancelled_search_frees_its_slot(tmp_path, measured):
    ont = load_ontology(ALFRED_ROOT)
    domains = write_domains(tmp_path / "domains" / "v1", ont, hard=True)
    path, cfg = write_stack_config(tmp_path, planner={"domains": str(domains), "backend": "inprocess"})
    router = spawn(["router"], path, log=tmp_path / "router.log")
    proc = spawn(["serve", "planner"], path, log=tmp_path / "planner.log")
    try:
        wait_serving(cfg.planner.target, proc, timeout_s=60)
        goal, scene = _problem("pick_cool_then_place_in_recep", lambda t: not t.pddl_params.object_sliced)
        req = planner_pb2.PlanRequest(goal=goal.to_proto(), scene=scene.to_proto(), timeout_s=30, backend="inprocess")
        with grpc.insecure_channel(cfg.planner.target) as ch:
            stub = planner_pb2_grpc.PlannerStub(ch)
            call = stub.Plan.future(req, timeout=60)
            wait_until(lambda: _inflight(cfg) == 1, 5, "the search running")
            time.sleep(0.5)
            call.cancel()  # the caller gives up long before the search's own deadline
            gave_up = time.monotonic()
            wait_until(lambda: _inflight(cfg) == 0, 3, "the slot freed")
            freed = time.monotonic() - gave_up
            assert freed < 1.0
            measured("a 30 s in-process search whose client cancelled it after 0.5 s", f"slot free {freed:.2f} s later")
            short = planner_pb2.PlanRequest(
                goal=goal.to_proto(), scene=scene.to_proto(), timeout_s=1.0, backend="inprocess"
            )
            start = time.perf_counter()
            out = stub.Plan(short, timeout=10)
            assert time.perf_counter() - start < 1.5 and out.outcome == planner_pb2.TIMEOUT
            assert _inflight(cfg) == 0
    finally:
        stop(proc)
        stop(router)


def _descendants(pid: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                ppid = int(open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            children.setdefault(ppid, []).append(int(d))
    out, todo = [], [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


@pytest.mark.parametrize("backend", ["aries", "inprocess"])
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_a_planner_stopped_mid_search_leaves_no_solver_behind(tmp_path, measured, backend, sig):
    import threading

    ont = load_ontology(ALFRED_ROOT)
    domains = write_domains(tmp_path / "domains" / "v1", ont, hard=True)
    path, cfg = write_stack_config(tmp_path, planner={"domains": str(domains), "backend": backend})
    router = spawn(["router"], path, log=tmp_path / "router.log")
    proc = spawn(["serve", "planner"], path, log=tmp_path / "planner.log")
    try:
        wait_serving(cfg.planner.target, proc, timeout_s=60)
        goal, scene = _problem("pick_cool_then_place_in_recep", lambda t: not t.pddl_params.object_sliced)
        req = planner_pb2.PlanRequest(goal=goal.to_proto(), scene=scene.to_proto(), timeout_s=60, backend=backend)

        def search() -> None:
            with grpc.insecure_channel(cfg.planner.target) as ch:
                try:
                    planner_pb2_grpc.PlannerStub(ch).Plan(req, timeout=60)
                except grpc.RpcError:
                    pass

        threading.Thread(target=search, daemon=True).start()
        time.sleep(1.5)  # the search is running
        solvers = _descendants(proc.pid)
        assert solvers, "no solver process to watch"
        proc.send_signal(sig)
        proc.wait(30)
        left = wait_until(lambda: not [p for p in solvers if _alive(p)], 10, "every solver process gone")
        measured(
            f"{sig.name} of the planner during a 60 s {backend} search",
            f"its {len(solvers)} solver processes gone within {left:.1f} s",
        )
    finally:
        stop(proc)
        stop(router)


HDDL_DOMAIN = """(define (domain d) (:requirements :hierarchy :typing) (:types thing) (:predicates (p ?x - thing))
  (:task t :parameters (?x - thing))
  (:method m :parameters (?x - thing) :task (t ?x) :ordered-subtasks (a ?x))
  (:action a :parameters (?x - thing) :precondition () :effect (p ?x)))"""


def _hddl_problem(n: int) -> str:
    objects = " ".join(f"o{i}" for i in range(n))
    init = " ".join(f"(p o{i})" for i in range(1, n))
    return (
        f"(define (problem q) (:domain d) (:objects {objects} - thing) (:htn :ordered-subtasks (t o0)) (:init {init}))"
    )


def test_a_user_hddl_text_is_read_in_a_child_killed_at_its_deadline(measured):
    """Issue 37, finding 4: with aries, unified-planning read the text in the planner's gRPC
    thread, outside any killable process (3,000 objects, timeout_s 0.5, a caller that had gone:
    4.8 s). hddl.solve_up_text reads it, and turns Aries's answer into the plan, in a child
    killed at the deadline or on cancel; the planner's process never reads the text."""
    import multiprocessing

    from htnlift.planner.backends import PLAN
    from htnlift.planner.backends.aries import AriesBackend
    from htnlift.planner.hddl import solve_up_text

    aries = AriesBackend(slots=1)
    try:
        honest = solve_up_text(aries, HDDL_DOMAIN, _hddl_problem(3), 30.0)  # (and warms the fork server)
        assert honest.outcome == PLAN and honest.actions == [("a", ("o0",))], honest
        assert [(n.task, n.method) for n in honest.tree[1:]] == [("t", "m"), ("a", "")], honest.tree
        big = _hddl_problem(20_000)
        before = {c.pid for c in multiprocessing.active_children()}
        t = time.perf_counter()
        out = solve_up_text(aries, HDDL_DOMAIN, big, 0.5)
        took = time.perf_counter() - t
        assert out.outcome == "TIMEOUT" and "reader killed" in out.reason, out
        assert took < 1.5, took
        t = time.perf_counter()
        gone = solve_up_text(aries, HDDL_DOMAIN, big, 30.0, cancelled=lambda: time.perf_counter() - t > 0.2)
        assert gone.outcome == "ERROR" and "cancelled" in gone.reason
        assert time.perf_counter() - t < 1.5
        assert not {c.pid for c in multiprocessing.active_children() if c.is_alive()} - before
        broken = solve_up_text(aries, "(define (domain", _hddl_problem(3), 30.0)
        assert broken.outcome == "UNSUPPORTED" and "reader" in broken.reason, broken
    finally:
        aries.close()
    measured(
        "an HDDL problem of 20,000 objects read for aries, timeout_s 0.5; the same with a caller gone",
        f"TIMEOUT after {took:.2f} s, the reader killed; cancelled within 1.5 s",
    )
