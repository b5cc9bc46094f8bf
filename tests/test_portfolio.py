"""The portfolio backend: the in-process search and PANDA at once under one deadline, the first
definitive answer kept and the other search killed, two search slots held, and a plan for a
user's HDDL returned only once PANDA's verifier accepts it."""

from __future__ import annotations

import multiprocessing
import threading
import time

import pytest

from htnlift.common.config import ConfigError, load_config
from htnlift.common.contracts import PlannerBusy
from htnlift.planner import hddl
from htnlift.planner.backends import PLAN, SearchResult
from htnlift.planner.backends.panda import find_panda
from htnlift.planner.backends.portfolio import WINS, PortfolioBackend
from htnlift.planner.engine import INFLIGHT, make_engine

from .helpers import wait_until
from .test_hddl import IPC, needs_ipc, needs_panda

pytestmark = [needs_ipc, needs_panda, pytest.mark.timeout(300)]


# a method whose precondition no state has: no plan, and an exhaustive search shows it
NEVER_READY_DOMAIN = """(define (domain tiny) (:requirements :typing :hierarchy :method-preconditions)
  (:types thing) (:predicates (done ?x - thing) (ready ?x - thing))
  (:task finish :parameters (?x - thing))
  (:method finish-it :parameters (?x - thing) :task (finish ?x) :precondition (ready ?x)
    :ordered-subtasks (and (mark ?x)))
  (:action mark :parameters (?x - thing) :precondition () :effect (done ?x)))"""
NEVER_READY_PROBLEM = """(define (problem p) (:domain tiny) (:objects a - thing)
  (:htn :ordered-subtasks (and (finish a))) (:init))"""


def _texts(domain: str, problem: str) -> tuple[str, str]:
    return (IPC / domain / "domain.hddl").read_text(), (IPC / domain / problem).read_text()


def _children() -> set[int]:
    return {c.pid for c in multiprocessing.active_children() if c.is_alive()}


@pytest.fixture(scope="module")
def engine():
    eng = make_engine(load_config(None, env={"HTNLIFT_PLANNER__MAX_CONCURRENT": "2"}))
    yield eng
    eng.close()


def test_the_first_plan_wins_and_the_other_search_is_killed(engine):
    """Hiking p01: PANDA plans it in a fraction of a second, the in-process search finds nothing
    for minutes. The portfolio answers at PANDA's speed, and the in-process child is gone."""
    dtext, ptext = _texts("Hiking", "p01.hddl")
    before = _children()
    wins = WINS.labels("panda", PLAN)._value.get()
    t0 = time.perf_counter()
    out = engine.plan_hddl(dtext, ptext, "portfolio", 60)
    took = time.perf_counter() - t0
    assert out.outcome == "PLAN" and out.backend == "portfolio", out.reason
    assert out.plan.startswith("==>") and took < 30, took  # not the in-process search's whole deadline
    assert WINS.labels("panda", PLAN)._value.get() == wins + 1
    assert not _children() - before, "the in-process search outlived the race"
    alone = engine.plan_hddl(dtext, ptext, "inprocess", 1)
    assert alone.outcome == "TIMEOUT", alone.reason  # the race was won, not a problem both solve


def test_a_plan_the_verifier_rejects_loses_the_race():
    """A member that answers at once with a plan of another problem: the verifier rejects it,
    the race goes on, and PANDA's plan for the problem is the answer."""
    panda = hddl.solve  # the real searches, through the same entry as PlanHDDL
    from htnlift.planner.backends.panda import PandaBackend

    other_d, other_p = _texts("Transport", "pfile01.hddl")
    backend = PandaBackend(find_panda())
    wrong = panda(backend, other_d, other_p, 20)
    assert wrong.outcome == PLAN, wrong.reason

    class Replay:
        name = "replay"

    dtext, ptext = _texts("Transport", "pfile02.hddl")
    portfolio = PortfolioBackend([Replay(), backend], backend)
    until = time.perf_counter() + 60
    judged: list[bool] = []
    replay_judged = threading.Event()

    def run(member, stop) -> SearchResult:
        if member.name == "replay":
            return SearchResult(PLAN, "", list(wrong.actions), list(wrong.tree), 0.001)
        assert replay_judged.wait(30)  # PANDA searches only once the replayed plan was judged
        return panda(member, dtext, ptext, 20, stop)

    def accept(res, stop):
        ok, said = hddl.verified(backend, dtext, ptext, res, until, stop)
        judged.append(ok)
        replay_judged.set()
        return ok, said

    out = portfolio.race(run, 60, accept=accept)
    assert judged == [False, True], judged  # the replayed plan rejected, then PANDA's accepted
    assert out.outcome == PLAN and out.reason.startswith("found by panda"), out.reason


def _in_background(engine, backend: str, timeout_s: float) -> threading.Thread:
    """A search by backend that runs to its deadline (Childsnack p25: neither member plans it in
    10 s), in a thread; returned once it holds its slots."""
    d, p = _texts("Childsnack", "p25.hddl")
    before = INFLIGHT._value.get()
    t = threading.Thread(target=engine.plan_hddl, args=(d, p, backend, timeout_s))
    t.start()
    wait_until(lambda: INFLIGHT._value.get() >= before + engine.slots_of(backend), 10, f"the {backend} search's slots")
    return t


def test_a_portfolio_search_holds_two_slots_taken_at_once_or_not_at_all(engine):
    """While a portfolio search runs, both of the engine's slots are taken; with one taken by
    another search the portfolio is refused and the free one stays free; with one slot
    configured it is refused with the reason, as a planner's default too."""
    dtext, ptext = _texts("Hiking", "p01.hddl")
    t = _in_background(engine, "portfolio", 3)
    with pytest.raises(PlannerBusy):
        engine.plan_hddl(dtext, ptext, "inprocess", 5)
    t.join(30)
    assert INFLIGHT._value.get() == 0
    t = _in_background(engine, "inprocess", 3)
    with pytest.raises(PlannerBusy):
        engine.plan_hddl(dtext, ptext, "portfolio", 5)
    assert INFLIGHT._value.get() == 1  # the one free slot it took is back
    assert engine.plan_hddl(dtext, ptext, "panda", 10).outcome == PLAN
    t.join(30)
    one = make_engine(load_config(None, env={"HTNLIFT_PLANNER__MAX_CONCURRENT": "1"}))
    try:
        refused = one.plan_hddl(dtext, ptext, "portfolio", 5)  # never admitted: an answer, not busy
        assert refused.outcome == "ERROR" and "holds 2 search slots" in refused.reason
    finally:
        one.close()
    # as a default it is refused when the planner starts, with the reason
    env = {"HTNLIFT_PLANNER__MAX_CONCURRENT": "1", "HTNLIFT_PLANNER__HDDL_BACKEND": "portfolio"}
    with pytest.raises(ConfigError, match="planner.hddl_backend: a portfolio search holds 2 search slots"):
        make_engine(load_config(None, env=env))
    with pytest.raises(ConfigError, match="planner.backend: unknown backend 'fastest'"):
        make_engine(load_config(None, env={"HTNLIFT_PLANNER__BACKEND": "fastest"}))


def test_a_learned_alfred_domain_plans_alike_with_the_portfolio(engine):
    """An episode's problem: the portfolio's plan is one of its members' plans, for the same goal."""
    from htnlift.common.domain_store import resolve
    from htnlift.common.goal import FormalGoal
    from htnlift.sim.oracle import Oracle

    from .alfred import first_of, world_of
    from .helpers import learned_domains

    engine.registry.load(resolve(learned_domains()).directory)
    traj = first_of("pick_heat_then_place_in_recep")
    goal = FormalGoal.from_trajectory(traj)
    scene = Oracle(world_of(traj), goal).scene_description()
    alone = {b: engine.plan(goal, scene, b, 30) for b in ("inprocess", "panda")}
    out = engine.plan(goal, scene, "portfolio", 30)
    assert out.outcome == PLAN and out.backend == "portfolio", out.reason
    assert out.steps in [a.steps for a in alone.values() if a.outcome == PLAN]


def test_an_unsolvable_the_depth_bound_cut_short_is_no_proof(engine):
    """Towers pfile_09 (nine discs) needs 511 moves: the in-process search, bounded at 400
    task-network entries a branch, finds none and says it was bounded; the portfolio does not
    take that as the answer and waits for PANDA's plan. An exhaustive UNSOLVABLE is no bound's."""
    from htnlift.planner.backends.search import MAX_DEPTH

    dtext, ptext = _texts("Towers", "pfile_09.hddl")
    alone = hddl.solve(engine.backends["inprocess"], dtext, ptext, 30)
    assert alone.outcome == "UNSOLVABLE" and alone.bounded and f"within a depth of {MAX_DEPTH}" in alone.reason, alone
    out = engine.plan_hddl(dtext, ptext, "portfolio", 60)
    assert out.outcome == PLAN and out.reason.startswith("found by panda"), out.reason
    exhausted = hddl.solve(engine.backends["inprocess"], NEVER_READY_DOMAIN, NEVER_READY_PROBLEM, 30)
    assert exhausted.outcome == "UNSOLVABLE" and not exhausted.bounded, exhausted
    both = engine.plan_hddl(NEVER_READY_DOMAIN, NEVER_READY_PROBLEM, "portfolio", 30)
    assert both.outcome == "UNSOLVABLE", both.reason


def test_the_verifier_on_a_users_text_is_confined_and_stops_when_told():
    """The portfolio's verifier reads a user's text, as a PANDA search does: a plan it accepts is
    accepted, a garbled or empty plan is refused with why (no verdict, how it ended), and a
    cancel stops it at once."""
    from htnlift.planner.backends.panda import PandaBackend

    dtext, ptext = _texts("Transport", "pfile01.hddl")
    roomy = PandaBackend(find_panda())
    found = hddl.solve(roomy, dtext, ptext, 30)
    assert found.outcome == PLAN, found.reason
    plan = hddl.ipc_plan(found.actions, found.tree, hddl.original_case(dtext, ptext))
    assert roomy.verify_text(dtext, ptext, plan, 30)[0]
    for garbled in ("\x00\xff garbage" * 1000, ""):
        ok, said = roomy.verify_text(dtext, ptext, garbled, 30)
        assert not ok and said.startswith("the verifier gave no verdict: it ended by"), said
    wrong = plan.replace("\nroot", "\n999 drive truck-0 city-loc-0 city-loc-1\nroot", 1)
    ok, said = roomy.verify_text(dtext, ptext, wrong, 30)
    assert not ok and said.endswith("Plan verification result: false"), said
    t0 = time.perf_counter()
    ok, said = roomy.verify_text(dtext, ptext, plan, 30, cancelled=lambda: True)
    assert not ok and said == "cancelled by the caller" and time.perf_counter() - t0 < 5
