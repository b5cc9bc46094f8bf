"""PANDA (pandaPIparser, pandaPIgrounder, pandaPIengine), the dissertation's planner: used when
its binaries are configured (`planner.panda_bin_dir`) or on the PATH. PANDA is not on any
package registry. The three steps run as one process group, killed at the deadline.

The engine prints a plan in the IPC 2020 HTN format between `==>` and `<==`:

    ==>
    0 navigate start countertop_1
    1 pickup apple_1 countertop_1
    root 5
    5 solve apple_1 fridge_1 -> recipe0 6 1 7
    6 gotolocation countertop_1 -> goto 0
    <==
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

from . import ERROR, PLAN, TIMEOUT, UNSOLVABLE, SearchResult, TreeNode

BINARIES = ("pandaPIparser", "pandaPIgrounder", "pandaPIengine")


def find_panda(bin_dir: str = "") -> dict[str, str] | None:
    """The three binaries, from bin_dir or the PATH; None when any is missing."""
    found = {}
    for name in BINARIES:
        path = str(Path(bin_dir) / name) if bin_dir else shutil.which(name)
        if not path or not os.access(path, os.X_OK):
            return None
        found[name] = path
    return found


def parse_ipc_plan(text: str) -> tuple[list[tuple[str, tuple[str, ...]]], list[TreeNode]]:
    """Primitive actions in plan order and the decomposition tree of an IPC-format plan."""
    if "==>" not in text:
        raise ValueError("no plan (no `==>` block) in PANDA's output")
    block = text.split("==>", 1)[1].split("<==", 1)[0]
    lines = [ln.strip() for ln in block.strip().splitlines() if ln.strip()]
    actions: dict[int, tuple[str, tuple[str, ...]]] = {}
    order: list[int] = []
    roots: list[int] = []
    methods: dict[int, tuple[str, tuple[str, ...], str, list[int]]] = {}
    for line in lines:
        if line.startswith("root"):
            roots = [int(x) for x in line.split()[1:]]
        elif "->" in line:
            head, tail = line.split("->", 1)
            hp, tp = head.split(), tail.split()
            methods[int(hp[0])] = (hp[1], tuple(hp[2:]), tp[0], [int(x) for x in tp[1:]])
        else:
            parts = line.split()
            actions[int(parts[0])] = (parts[1], tuple(parts[2:]))
            order.append(int(parts[0]))
    nodes = [TreeNode("root", ())]

    def add(i: int, parent: int) -> None:
        idx = len(nodes)
        if i in methods:
            task, args, method, children = methods[i]
            nodes.append(TreeNode(task, args, method))
            nodes[parent].children.append(idx)
            for c in children:
                add(c, idx)
        elif i in actions:
            nodes.append(TreeNode(actions[i][0], actions[i][1]))
            nodes[parent].children.append(idx)

    for r in roots:
        add(r, 0)
    return [actions[i] for i in order], nodes


class PandaBackend:
    name = "panda"

    def __init__(self, binaries: dict[str, str]):
        self.bin = binaries

    def command(self, workdir: Path) -> list[str]:
        p, g, e = (self.bin[n] for n in BINARIES)
        script = (
            f'"{p}" domain.hddl problem.hddl problem.parsed && "{g}" problem.parsed problem.psas && "{e}" problem.psas'
        )
        return ["bash", "-c", script]

    def solve(self, domain, problem, timeout_s: float, cancelled=None) -> SearchResult:
        start = time.perf_counter()
        with tempfile.TemporaryDirectory(prefix="htnlift-panda-") as tmp:
            work = Path(tmp)
            (work / "domain.hddl").write_text(domain.text)
            (work / "problem.hddl").write_text(problem.to_hddl(domain.info.name))
            proc = subprocess.Popen(
                self.command(work),
                cwd=work,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
                start_new_session=True,
            )
            deadline = start + timeout_s
            while proc.poll() is None:
                if time.perf_counter() >= deadline or (cancelled is not None and cancelled()):
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
                    why = (
                        "cancelled by the caller"
                        if cancelled is not None and cancelled()
                        else f"no plan within {timeout_s:.3g} s; search killed"
                    )
                    return SearchResult(TIMEOUT if "killed" in why else ERROR, why, seconds=time.perf_counter() - start)
                time.sleep(0.005)
            out = proc.stdout.read() if proc.stdout else ""
        seconds = time.perf_counter() - start
        return interpret_output(out, proc.returncode, seconds)


def interpret_output(out: str, returncode: int, seconds: float) -> SearchResult:
    if "==>" in out:
        try:
            actions, tree = parse_ipc_plan(out)
        except (ValueError, IndexError) as exc:
            return SearchResult(ERROR, f"cannot read PANDA's plan: {exc}", seconds=seconds)
        return SearchResult(PLAN, "", actions, tree, seconds)
    low = out.lower()
    if "unsolvable" in low or "no solution" in low:
        return SearchResult(UNSOLVABLE, "PANDA: proven unsolvable", seconds=seconds)
    tail = " ".join(out.strip().splitlines()[-3:])[:300]
    return SearchResult(ERROR, f"PANDA exited with {returncode}: {tail}", seconds=seconds)
