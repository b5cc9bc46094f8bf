"""What a planner child prints is untrusted too (issue 37, finding 8, against the running planner
service): a PANDA build whose plan nests 5,000 compound tasks, or whose decomposition is a cycle,
made the planner's conversion recurse past Python's limit and the client got UNKNOWN. No real
planner here returns so deep a plan (PANDA's grounder runs out of memory on a walk of 600 nodes),
so the engine here is a hostile one: three scripts in planner.panda_bin_dir standing for PANDA's
binaries, the engine printing the plan an attacker or a broken build would. The service runs
them exactly as it runs PANDA (the same script, limits and files)."""

from __future__ import annotations

import textwrap
from pathlib import Path

import grpc
import pytest

from htnlift.common.pb import planner_pb2, planner_pb2_grpc
from htnlift.common.rpc import health_status

from ..helpers import spawn, stop, wait_serving, write_stack_config

DOMAIN = """(define (domain tiny) (:requirements :hierarchy :typing)
 (:types thing) (:predicates (done ?t - thing))
 (:task solve :parameters (?t - thing))
 (:method m :parameters (?t - thing) :task (solve ?t) :ordered-subtasks (and (t1 (noop ?t))))
 (:action noop :parameters (?t - thing) :effect (done ?t)))"""
PROBLEM = """(define (problem p) (:domain tiny) (:objects a - thing)
 (:htn :parameters () :ordered-subtasks (and (t0 (solve a)))) (:init))"""


def _deep(depth: int) -> str:
    lines = ["==>", "0 noop a", "root 1"]
    lines += [f"{i} solve a -> m {i + 1}" for i in range(1, depth)]
    return "\n".join(lines + [f"{depth} solve a -> m 0", "<=="]) + "\n"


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


@pytest.mark.parametrize("plan, what", [(_deep(5000), "deep"), (CYCLE, "cycle")], ids=["5000-deep", "cycle"])
def test_a_hostile_planner_childs_plan_is_an_answer_not_unknown(plan, what, tmp_path, measured):
    bin_dir = tmp_path / "panda"
    _hostile_panda(bin_dir, plan)
    path, cfg = write_stack_config(tmp_path, planner={"domains": str(tmp_path / "none"), "panda_bin_dir": str(bin_dir)})
    router = spawn(["router"], path, log=tmp_path / "router.log")
    proc = spawn(["serve", "planner"], path, log=tmp_path / "planner.log")
    try:
        wait_serving(cfg.planner.target, proc, timeout_s=60)
        with grpc.insecure_channel(cfg.planner.target) as ch:
            stub = planner_pb2_grpc.PlannerStub(ch)
            req = planner_pb2.PlanHDDLRequest(domain=DOMAIN, problem=PROBLEM, backend="panda", timeout_s=30)
            resp = stub.PlanHDDL(req, timeout=60)  # an RpcError (UNKNOWN on 78a2562) fails the test here
        if what == "deep":
            assert resp.outcome == planner_pb2.PLAN, resp.reason
            assert resp.actions == 1 and resp.plan.count(" -> m ") == 5000
            result = f"PLAN: 1 action under 5,000 compound tasks, written back in the IPC format ({len(resp.plan)} B)"
        else:
            assert resp.outcome == planner_pb2.ERROR and "twice" in resp.reason, resp
            result = f"ERROR: {resp.reason[:120]}"
        assert health_status(cfg.planner.target, timeout_s=2) == "SERVING"
        measured(
            f"PlanHDDL (panda) whose engine prints a {'plan 5,000 tasks deep' if what == 'deep' else 'cyclic plan'}",
            result + "; the planner still SERVING (78a2562: RecursionError, UNKNOWN)",
        )
    finally:
        stop(proc)
        stop(router)
