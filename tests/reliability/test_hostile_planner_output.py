"""A plan coming back through the running planner service, against hostile input (issue 37):
- finding 8: a PANDA build whose plan nests 5,000 compound tasks, or whose decomposition is a
  cycle, made the planner's conversion recurse past Python's limit and the client got UNKNOWN;
- finding 9: writing the plan back as the user spelled it kept a table of every word of the
  user's text, about 23 times the text, however short the plan.
No real planner here returns so deep a plan (PANDA's grounder runs out of memory on a walk of 600
nodes), so the engine here is a hostile one: three scripts in planner.panda_bin_dir standing for
PANDA's binaries, the engine printing the plan an attacker or a broken build would. The service
runs them exactly as it runs PANDA (the same script, limits and files)."""

from __future__ import annotations

import re
import textwrap
from contextlib import contextmanager
from pathlib import Path

import grpc
import pytest

from htnlift.common.pb import planner_pb2, planner_pb2_grpc
from htnlift.common.rpc import health_status

from ..helpers import chain_plan, spawn, stop, wait_serving, write_stack_config

# a tiny domain as a user might write it, in mixed case: the engines here print their plans
# lowercased (as unified-planning reads names), and the planner gives them back as written
DOMAIN = """(define (domain Tiny) (:requirements :hierarchy :typing)
 (:types Thing) (:predicates (Done ?t - Thing))
 (:task Solve :parameters (?t - Thing))
 (:method M :parameters (?t - Thing) :task (Solve ?t) :ordered-subtasks (and (t1 (Noop ?t))))
 (:action Noop :parameters (?t - Thing) :effect (Done ?t)))"""
PROBLEM = """(define (problem P) (:domain Tiny) (:objects A - Thing)
 (:htn :parameters () :ordered-subtasks (and (t0 (Solve A)))) (:init))"""


CYCLE = "==>\n0 noop a\nroot 1\n1 solve a -> m 2\n2 solve a -> m 1\n<==\n"


def _hostile_panda(bin_dir: Path, plan: str) -> None:
    """A parser that converts by copying, a grounder that writes nothing of note, an engine that
    says it found `plan`."""
    bin_dir.mkdir(parents=True)
    (bin_dir / "plan.txt").write_text("Found a solution with cost 1\n" + plan)
    scripts = {
        "pandaPIparser": 'if [ "$1" = -c ]; then cp "$2" "$3"; else : > "$3"; fi',
        "pandaPIgrounder": ': > "$3"',
        "pandaPIengine": f'cat "{bin_dir / "plan.txt"}"',
    }
    for name, body in scripts.items():
        path = bin_dir / name
        path.write_text(textwrap.dedent(f"#!/bin/sh\n{body}\n"))
        path.chmod(0o755)


@contextmanager
def _planner_with_engine(tmp_path: Path, plan: str):
    """A router and a planner service whose PANDA is the hostile engine printing `plan`."""
    bin_dir = tmp_path / "panda"
    _hostile_panda(bin_dir, plan)
    path, cfg = write_stack_config(tmp_path, planner={"domains": str(tmp_path / "none"), "panda_bin_dir": str(bin_dir)})
    router = spawn(["router"], path, log=tmp_path / "router.log")
    proc = spawn(["serve", "planner"], path, log=tmp_path / "planner.log")
    try:
        wait_serving(cfg.planner.target, proc, timeout_s=60)
        with grpc.insecure_channel(cfg.planner.target, options=[("grpc.max_send_message_length", -1)]) as ch:
            yield proc, cfg, planner_pb2_grpc.PlannerStub(ch)
    finally:
        stop(proc)
        stop(router)


@pytest.mark.parametrize(
    "plan, what", [(chain_plan(5000, "noop a", "solve a", "m"), "deep"), (CYCLE, "cycle")], ids=["5000-deep", "cycle"]
)
def test_a_hostile_planner_childs_plan_is_an_answer_not_unknown(plan, what, tmp_path, measured):
    with _planner_with_engine(tmp_path, plan) as (_, cfg, stub):
        req = planner_pb2.PlanHDDLRequest(domain=DOMAIN, problem=PROBLEM, backend="panda", timeout_s=30)
        resp = stub.PlanHDDL(req, timeout=60)  # an RpcError (UNKNOWN on 78a2562) fails the test here
        if what == "deep":
            assert resp.outcome == planner_pb2.PLAN, resp.reason
            assert resp.actions == 1 and resp.plan.count(" -> M ") == 5000
            result = f"PLAN: 1 action under 5,000 compound tasks, written back in the IPC format ({len(resp.plan)} B)"
        else:
            assert resp.outcome == planner_pb2.ERROR and "twice" in resp.reason, resp
            result = f"ERROR: {resp.reason[:120]}"
        assert health_status(cfg.planner.target, timeout_s=2) == "SERVING"
        measured(
            f"PlanHDDL (panda) whose engine prints a {'plan 5,000 tasks deep' if what == 'deep' else 'cyclic plan'}",
            result + "; the planner still SERVING (78a2562: RecursionError, UNKNOWN)",
        )


def _peak_rss_mb(pid: int) -> float:
    return int(re.search(r"VmHWM:\s+(\d+) kB", Path(f"/proc/{pid}/status").read_text()).group(1)) / 1024


SHORT_PLAN = "==>\n0 noop a\nroot 1\n1 solve a -> m 0\n<==\n"
# distinct names the plan never uses, in a comment: about 12 MB, under the 16 MiB a text may have
UNUSED_NAMES = 800_000


def test_a_short_plan_costs_the_planner_its_own_size_not_the_users_text(tmp_path, measured):
    """Finding 9 on the running planner: PlanHDDL with 12 MB of names the plan never uses. The
    planner's peak RSS is reset before the call (clear_refs 5) and read after it; what a request
    of this size must cost (its bytes as received, as a string, as written for PANDA's parser:
    a few copies of the text) is allowed, a table of its every word (23 x) is not."""
    domain = DOMAIN + "\n; " + " ".join(f"Object_{i}" for i in range(UNUSED_NAMES))
    mb = len(domain) / 2**20
    with _planner_with_engine(tmp_path, SHORT_PLAN) as (proc, cfg, stub):
        warm = planner_pb2.PlanHDDLRequest(domain=DOMAIN, problem=PROBLEM, backend="panda", timeout_s=30)
        assert stub.PlanHDDL(warm, timeout=60).outcome == planner_pb2.PLAN  # what any call first loads
        Path(f"/proc/{proc.pid}/clear_refs").write_text("5")  # the peak from here on
        before = _peak_rss_mb(proc.pid)
        req = planner_pb2.PlanHDDLRequest(domain=domain, problem=PROBLEM, backend="panda", timeout_s=30)
        resp = stub.PlanHDDL(req, timeout=60)
        grown = _peak_rss_mb(proc.pid) - before
        assert resp.outcome == planner_pb2.PLAN, resp.reason
        assert "0 Noop A" in resp.plan and "1 Solve A -> M 0" in resp.plan, resp.plan  # spelled as written
        assert grown < 6 * mb, f"peak RSS +{grown:.0f} MB for {mb:.1f} MB of text"
        assert health_status(cfg.planner.target, timeout_s=2) == "SERVING"
        measured(
            f"PlanHDDL whose domain has {mb:.1f} MB of names a one-action plan never uses",
            f"PLAN spelled as written; the planner's peak RSS +{grown:.0f} MB ({grown / mb:.1f} x the text; "
            f"a table of every word: about 23 x)",
        )
