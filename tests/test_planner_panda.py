"""The PANDA backend: its command line and its reading of the IPC 2020 plan format; a real run
whenever PANDA's binaries are on the PATH (PANDA is not on any package registry)."""

from __future__ import annotations

import pytest

from htnlift.planner.backends import ERROR, PLAN, UNSOLVABLE
from htnlift.planner.backends.panda import PandaBackend, find_panda, interpret_output, parse_ipc_plan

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


def test_interprets_outcomes():
    assert interpret_output(IPC_PLAN, 0, 0.1).outcome == PLAN
    assert interpret_output("Grounding...\nProblem unsolvable\n", 0, 0.1).outcome == UNSOLVABLE
    bad = interpret_output("Segmentation fault\n", 139, 0.1)
    assert bad.outcome == ERROR and "139" in bad.reason
    assert interpret_output("==>\n0 navigate\nroot x\n<==", 0, 0.1).outcome == ERROR  # malformed plan


def test_command_line(tmp_path):
    bins = {n: f"/opt/panda/{n}" for n in ("pandaPIparser", "pandaPIgrounder", "pandaPIengine")}
    cmd = PandaBackend(bins).command(tmp_path)
    assert cmd[:2] == ["bash", "-c"]
    assert cmd[2] == (
        '"/opt/panda/pandaPIparser" domain.hddl problem.hddl problem.parsed && '
        '"/opt/panda/pandaPIgrounder" problem.parsed problem.psas && "/opt/panda/pandaPIengine" problem.psas'
    )
    assert find_panda(str(tmp_path)) is None  # no binaries there


@pytest.mark.skipif(find_panda() is None, reason="PANDA's binaries are not on the PATH")
def test_real_panda_solves_a_problem(tmp_path):  # pragma: no cover - only where PANDA is installed
    from htnlift.common.alfred import load_ontology
    from htnlift.planner.domains import parse_domain
    from htnlift.planner.problem import build_problem

    from .alfred import ALFRED_ROOT
    from .planner_domains import write_domains
    from .test_planner_service import _request

    ont = load_ontology(ALFRED_ROOT)
    d = write_domains(tmp_path / "v1", ont)
    dom = parse_domain(d / "pick_and_place_simple.hddl", "pick_and_place_simple", ont)
    req = _request()
    res = PandaBackend(find_panda()).solve(dom, build_problem(req.goal, req.scene, dom.info, ont), 30)
    assert res.outcome == PLAN and res.actions
