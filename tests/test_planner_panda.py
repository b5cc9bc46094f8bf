"""The PANDA backend: its command line and its reading of the IPC 2020 plan format and of its
runs; real runs on the learned ALFRED schema with the binaries `make panda` builds (PANDA is on
no package registry; the tests skip with the reason when it has not been built)."""

from __future__ import annotations

import subprocess
import time

import pytest

from htnlift.planner.backends import ERROR, PLAN, TIMEOUT, UNSOLVABLE
from htnlift.planner.backends.panda import PandaBackend, find_panda, interpret_run, parse_ipc_plan

from .helpers import chain_plan

# the IPC 2020 HTN plan format, as pandaPIengine prints it (ids, actions, root, decompositions)
IPC_PLAN = """Searching with ...
Found a solution with cost 4
==>
0 navigate start countertop_1
1 pickup apple_1 countertop_1
2 navigate countertop_1 fridge_1
3 put apple_1 fridge_1 floor
root 4
4 solve apple_1 fridge_1 -> recipe0 5 6 7 8
5 gotolocation countertop_1 -> goto 0
6 pickupobject apple_1 -> pickup-plain 1
7 gotolocation fridge_1 -> goto 2
8 putobject apple_1 fridge_1 -> put-plain 3
<==
"""


def test_reads_the_ipc_plan_format():
    actions, tree = parse_ipc_plan(IPC_PLAN)
    assert actions == [
        ("navigate", ("start", "countertop_1")),
        ("pickup", ("apple_1", "countertop_1")),
        ("navigate", ("countertop_1", "fridge_1")),
        ("put", ("apple_1", "fridge_1", "floor")),
    ]
    root = tree[0]
    solve = tree[root.children[0]]
    assert solve.task == "solve" and solve.method == "recipe0" and solve.args == ("apple_1", "fridge_1")
    kids = [tree[i] for i in solve.children]
    assert [k.method for k in kids] == ["goto", "pickup-plain", "goto", "put-plain"]
    assert tree[kids[1].children[0]].task == "pickup" and tree[kids[1].children[0]].method == ""


def test_interprets_runs():
    plan = IPC_PLAN[IPC_PLAN.index("==>") :]
    assert interpret_run(0, {"engine": "Found a solution"}, plan, 0.1).outcome == PLAN
    unsolvable = interpret_run(0, {"grounder": "", "engine": "Problem is unsolvable"}, "", 0.1)
    assert unsolvable.outcome == UNSOLVABLE
    crashed = interpret_run(103, {"engine": "Segmentation fault"}, "", 0.1)
    assert crashed.outcome == ERROR and "engine" in crashed.reason and "Segmentation" in crashed.reason
    assert interpret_run(0, {}, "==>\n0 navigate\nroot x\n<==", 0.1).outcome == ERROR  # malformed plan


def test_a_plan_deeper_than_python_recursion_reads_and_converts_back(measured):
    """Issue 37, finding 8: the conversions recursed, so a plan 5,000 levels deep raised a
    RecursionError nothing caught (the client got UNKNOWN)."""
    from htnlift.planner.hddl import ipc_plan

    actions, tree = parse_ipc_plan(chain_plan(5000))
    assert actions == [("noop", ())] and len(tree) == 5002
    assert parse_ipc_plan(ipc_plan(actions, tree)) == (actions, tree)  # and back, through the verifier's format
    same_order = parse_ipc_plan(IPC_PLAN)
    assert parse_ipc_plan(ipc_plan(*same_order)) == same_order
    measured(
        "a PANDA plan 5,000 compound tasks deep",
        "read, and written back in the verifier's format (main: RecursionError, UNKNOWN)",
    )


@pytest.mark.parametrize(
    "plan",
    [
        "==>\n0 noop\nroot 1\n1 t -> m 2\n2 u -> n 1\n<==\n",  # a cycle
        "==>\n0 noop\nroot 1\n1 t -> m 1 0\n<==\n",  # a node its own child
        "==>\n0 noop\nroot 1\n" + "".join(f"{i} t -> m {i + 1} {i + 1}\n" for i in range(1, 20)) + "20 t -> m 0\n<==\n",
    ],
    ids=["cycle", "self", "doubling"],  # the doubling one made 2**19 nodes (each level doubles them)
)
def test_a_cyclic_or_shared_decomposition_is_an_error_not_a_crash(plan, request, measured):
    with pytest.raises(ValueError, match="twice") as err:
        parse_ipc_plan(plan)
    assert interpret_run(0, {}, plan, 0.1).outcome == ERROR
    shape = {
        "cycle": "a cycle of two tasks",
        "self": "a task its own child",
        "doubling": "20 levels, each node shared twice (2**19 nodes)",
    }
    measured(f"a PANDA plan with {shape[request.node.callspec.id]}", f"ERROR: {err.value}")


def test_a_cyclic_tree_is_refused_by_the_verifier_format(measured):
    from htnlift.common.contracts import TreeNode
    from htnlift.planner.hddl import ipc_plan

    tree = [TreeNode("root", (), "", [1]), TreeNode("t", (), "m", [2]), TreeNode("u", (), "n", [1])]
    with pytest.raises(ValueError, match="twice") as err:
        ipc_plan([], tree)
    measured("a search tree with a cycle, written in the verifier's format", f"ValueError: {err.value}")


def test_command_line_writes_each_step_to_its_own_file(tmp_path):
    bins = {n: f"/opt/panda/{n}" for n in ("pandaPIparser", "pandaPIgrounder", "pandaPIengine")}
    cmd = PandaBackend(bins).command()
    assert cmd[:2] == ["bash", "-c"]
    script = cmd[2]
    assert '"/opt/panda/pandaPIparser" domain.hddl problem.hddl problem.parsed > parser.log' in script
    assert "\"/opt/panda/pandaPIengine\" '--gValue=none' '--heuristic=rc2(add)' problem.psas > engine.log" in script
    assert '"/opt/panda/pandaPIparser" -c engine.log plan.txt' in script  # the plan converted, not read raw
    assert find_panda(str(tmp_path)) is None  # no binaries there


@pytest.mark.skipif(find_panda() is None, reason="PANDA's binaries are missing: run `make panda`")
def test_real_panda_solves_a_learned_schema_problem_and_its_actions_are_alfred_actions(tmp_path):
    from htnlift.common.alfred import load_ontology
    from htnlift.common.alfred.hddl import EXECUTION
    from htnlift.common.contracts import Scene
    from htnlift.common.goal import FormalGoal
    from htnlift.planner.domains import parse_domain
    from htnlift.planner.problem import build_problem

    from .alfred import ALFRED_ROOT
    from .planner_domains import write_domains
    from .test_planner_service import _request

    ont = load_ontology(ALFRED_ROOT)
    d = write_domains(tmp_path / "v1", ont)
    dom = parse_domain(d / "pick_and_place_simple.hddl", "pick_and_place_simple", ont)
    req = _request()
    backend = PandaBackend(find_panda())
    res = backend.solve(
        dom, build_problem(FormalGoal.from_proto(req.goal), Scene.from_proto(req.scene), dom.info, ont), 30
    )
    assert res.outcome == PLAN and res.actions
    assert all(name in EXECUTION for name, _args in res.actions)  # no compiled pseudo-actions
    assert res.tree[0].children  # the decomposition came back too
    cut = build_problem(FormalGoal.from_proto(req.goal), Scene.from_proto(req.scene), dom.info, ont)
    cut.init = [f for f in cut.init if f[0] != "at"]  # the agent is nowhere: nothing can start
    t0 = time.perf_counter()
    hopeless = backend.solve(dom, cut, 2.0)  # PANDA's progression search seldom proves unsolvability
    # or its memory share runs out first (it grows by about 1 GiB a second): an error naming the limit
    ended = hopeless.outcome in (UNSOLVABLE, TIMEOUT) or "planner.child_memory_mib" in hopeless.reason
    assert ended and time.perf_counter() - t0 < 2.5, hopeless.reason


def test_a_plan_is_spelled_as_written_at_the_cost_of_its_own_names(measured):
    """Issue 37, finding 9: the table of every word of the text cost about 23 times the text
    (4.2 MB of HDDL: +97 MB); only the plan's own names are kept now."""
    import tracemalloc

    from htnlift.planner.hddl import ipc_plan, original_case, plan_names

    actions, tree = parse_ipc_plan(IPC_PLAN)
    domain = "(define (domain D) (:action Navigate ...) (:task SOLVE ...)) " + " ".join(
        f"Object_{i}" for i in range(300_000)
    )  # 3.6 MB of distinct names the plan never uses
    problem = "(:objects Apple_1 CounterTop_1 Fridge_1 Start Floor)"
    tracemalloc.start()
    spell = original_case(domain, problem, names=plan_names(actions, tree))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 1024 * 1024, f"{peak / 2**20:.1f} MB"
    text = ipc_plan(actions, tree, spell)
    assert "0 Navigate Start CounterTop_1" in text and "4 SOLVE Apple_1 Fridge_1 -> recipe0" in text
    measured(
        f"a plan spelled as written, from {len(domain) / 1e6:.1f} MB of HDDL with 300,000 names it never uses",
        f"peak {peak / 1024:.0f} KiB (tracemalloc; a table of every word: about 23 x the text)",
    )


@pytest.mark.parametrize(
    "step, limits, named",
    [
        ("head -c 3000000 /dev/zero > big.out", (256, 30, 1), "file-size limit"),  # 3 MB under a 1 MiB cap
        ("bash -c 'while :; do :; done'", (256, 1, 16), "CPU-time limit"),  # a second of CPU
    ],
    ids=["file-size", "cpu"],
)
def test_a_step_a_limit_ends_is_an_error_naming_the_limit(tmp_path, step, limits, named, measured):
    """Issue 37, finding 5: PANDA ran with no memory, CPU-time or file-size limit. Each step of
    the script runs under limits_prefix; here real programs exceed them in the same script form."""
    from htnlift.planner.backends.panda import limits_prefix

    script = limits_prefix(*limits) + f"{step} || exit $(( $? > 128 ? $? : 101 ))\n"
    t = time.perf_counter()
    proc = subprocess.run(["bash", "-c", script], cwd=tmp_path, timeout=20)
    took = time.perf_counter() - t
    assert took < 10
    out = interpret_run(proc.returncode, {}, "", 0.1)
    assert out.outcome == ERROR and named in out.reason, (proc.returncode, out.reason)
    assert (tmp_path / "big.out").stat().st_size <= 1 << 20 if "big" in step else True
    memory_mib, cpu_s, file_mib = limits
    measured(
        f"a PANDA step `{step}` under ulimit -v {memory_mib} MiB, -t {cpu_s} s, -f {file_mib} MiB",
        f"ended after {took:.1f} s: {out.outcome}, {out.reason[:100]}",
    )


def test_the_panda_script_sets_its_limits_and_temp_dir_first(measured):
    bins = {n: f"/opt/panda/{n}" for n in ("pandaPIparser", "pandaPIgrounder", "pandaPIengine")}
    script = PandaBackend(bins, memory_mib=2048, file_mib=512).command(cpu_s=65)[2]
    first, second = script.splitlines()[:2]
    assert first.startswith(f"ulimit -v {2048 * 1024} -f {512 * 1024} -t 70 && ulimit -S -t 65")
    assert second == 'export TMPDIR="$PWD"'
    measured("PANDA's script (memory 2048 MiB, file 512 MiB, deadline 65 s)", f"starts `{first}`, then `{second}`")
