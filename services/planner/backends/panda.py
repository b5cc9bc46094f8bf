"""PANDA (pandaPIparser, pandaPIgrounder, pandaPIengine), the dissertation's planner, as entered
in the IPC 2023 HTN track. It is built from source by `make panda` (deploy/panda/build.sh) into
a cache outside the clone; `planner.panda_bin_dir`, the PATH, or that cache supply the binaries.

One search runs parse, ground, search and plan conversion as one process group, killed at the
deadline. Output goes to files, not pipes, so a verbose engine can never block on a full pipe.
Each step runs under resource limits (limits_prefix: address space, CPU seconds, file size;
TMPDIR the search's own directory), so a method with many free parameters over many objects
ends in an ERROR naming the limit, not in the host's OOM killer or a full /tmp.
The engine's raw plan names compiled artefacts (method-precondition pseudo-actions), so it is
converted by `pandaPIparser -c` into the IPC 2020 HTN plan format, which is read here:

    ==>
    0 navigate start countertop_1
    1 pickup apple_1 countertop_1
    root 5
    5 solve apple_1 fridge_1 -> recipe0 6 1 7
    6 gotolocation countertop_1 -> goto 0
    <==
"""

from __future__ import annotations

import math
import os
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

from . import ERROR, PLAN, TIMEOUT, UNSOLVABLE, SearchResult, TreeNode, dies_with_parent

BINARIES = ("pandaPIparser", "pandaPIgrounder", "pandaPIengine")
# where `make panda` puts its build (<cache>/<source hash>/bin, <cache>/current the last one)
PANDA_CACHE = Path(os.environ.get("HTNLIFT_PANDA_CACHE", "~/.cache/htnlift/panda")).expanduser()
# The engine's search, chosen by measurement (docs/hddl.md): greedy best-first search on the
# relaxed composition heuristic rc2 with add, PANDA's IPC 2023 agile configuration.
ENGINE_ARGS = ("--gValue=none", "--heuristic=rc2(add)")
MAX_OUTPUT_BYTES = 4 << 20  # of a log or plan read back; more is cut (a plan is far smaller)
# what ended a step, by the signal in its exit status (128 + signal), for the reason
LIMIT_SIGNALS = {
    signal.SIGXCPU: "its CPU-time limit",
    signal.SIGXFSZ: "its file-size limit (planner.child_file_mib)",
    signal.SIGABRT: "an abort: out of memory under planner.child_memory_mib, or a crash",
    signal.SIGSEGV: "a segmentation fault: out of memory under planner.child_memory_mib, or a crash",
    signal.SIGKILL: "SIGKILL: its hard CPU-time limit, or the kernel's OOM killer",
}


def limits_prefix(memory_mib: int, cpu_s: int, file_mib: int) -> str:
    """The shell lines that put every later command under the limits (hard ones too: a step
    cannot raise them; CPU time soft at cpu_s, so SIGXCPU names it, and hard 5 s later) and keep
    its temporary files in the working directory."""
    cpu_s = max(cpu_s, 1)
    return (
        f"ulimit -v {max(memory_mib, 64) * 1024} -f {max(file_mib, 1) * 1024} -t {cpu_s + 5} "
        f"&& ulimit -S -t {cpu_s} || exit 105\n"
        'export TMPDIR="$PWD"\n'
    )


def find_panda(bin_dir: str = "") -> dict[str, str] | None:
    """The three binaries: from bin_dir when it is set, else the PATH, else the build cache;
    None when any is missing."""

    def complete(paths: dict[str, str | None]) -> dict[str, str] | None:
        ok = all(p and os.access(p, os.X_OK) for p in paths.values())
        return {k: str(v) for k, v in paths.items()} if ok else None

    if bin_dir:
        return complete({n: str(Path(bin_dir) / n) for n in BINARIES})
    return complete({n: shutil.which(n) for n in BINARIES}) or complete(
        {n: str(PANDA_CACHE / "current" / "bin" / n) for n in BINARIES}
    )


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
    # depth first with a stack of its own (a plan thousands of levels deep overflowed Python's
    # recursion), each id at most once: a cycle, or a node two parents share (a tree that
    # doubles at every level), is no decomposition tree
    placed: set[int] = set()
    stack = [(r, 0) for r in reversed(roots)]
    while stack:
        i, parent = stack.pop()
        if i in placed:
            raise ValueError(f"node {i} appears twice in the decomposition (a cycle or a shared node)")
        placed.add(i)
        idx = len(nodes)
        if i in methods:
            task, args, method, children = methods[i]
            nodes.append(TreeNode(task, args, method))
            nodes[parent].children.append(idx)
            stack.extend((c, idx) for c in reversed(children))
        elif i in actions:
            nodes.append(TreeNode(actions[i][0], actions[i][1]))
            nodes[parent].children.append(idx)
    return [actions[i] for i in order], nodes


class PandaBackend:
    name = "panda"

    def __init__(
        self,
        binaries: dict[str, str],
        engine_args: tuple[str, ...] = ENGINE_ARGS,
        memory_mib: int = 4096,
        file_mib: int = 1024,
    ):
        self.bin = binaries
        self.engine_args = tuple(engine_args)
        self.memory_mib, self.file_mib = memory_mib, file_mib

    def command(self, cpu_s: int = 600) -> list[str]:
        """Parse, ground, search, convert: each step's output in its own file of the work dir,
        under the limits; a step ended by a signal exits the script with its status (128 + it)."""
        p, g, e = (self.bin[n] for n in BINARIES)
        engine = " ".join(f"'{a}'" for a in self.engine_args)
        # each step dies with the shell, as the shell dies with the planner (dies_with_parent)
        w = " ".join(f"'{a}'" for a in dies_with_parent([]))

        def failed(code: int) -> str:
            return f"|| exit $(( $? > 128 ? $? : {code} ))"

        script = limits_prefix(self.memory_mib, cpu_s, self.file_mib) + (
            f'{w} "{p}" domain.hddl problem.hddl problem.parsed > parser.log 2>&1 {failed(101)}\n'
            f'{w} "{g}" -q problem.parsed problem.psas > grounder.log 2>&1 {failed(102)}\n'
            f'{w} "{e}" {engine} problem.psas > engine.log 2>&1 {failed(103)}\n'
            f'grep -q "^==>" engine.log || exit 0\n'
            f'{w} "{p}" -c engine.log plan.txt > convert.log 2>&1 {failed(104)}\n'
        )
        return ["bash", "-c", script]

    def solve(self, domain, problem, timeout_s: float, cancelled=None) -> SearchResult:
        """A problem of a learned ALFRED domain (a LoadedDomain and a ProblemIR)."""
        return self.solve_text(domain.text, problem.to_hddl(domain.info.name), timeout_s, cancelled)

    def solve_text(self, domain_text: str, problem_text: str, timeout_s: float, cancelled=None) -> SearchResult:
        """Any HDDL domain and problem, as text."""
        start = time.perf_counter()
        with tempfile.TemporaryDirectory(prefix="htnlift-panda-") as tmp:
            work = Path(tmp)
            (work / "domain.hddl").write_text(domain_text)
            (work / "problem.hddl").write_text(problem_text)
            proc = subprocess.Popen(
                dies_with_parent(self.command(cpu_s=math.ceil(timeout_s) + 5)),  # its deadline ends it first
                cwd=work,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                start_new_session=True,  # its own process group: killed as one
            )
            deadline = start + timeout_s
            try:
                while proc.poll() is None:
                    if cancelled is not None and cancelled():
                        return SearchResult(ERROR, "cancelled by the caller", seconds=time.perf_counter() - start)
                    if time.perf_counter() >= deadline:
                        return SearchResult(
                            TIMEOUT,
                            f"no plan within {timeout_s:.3g} s; search killed",
                            seconds=time.perf_counter() - start,
                        )
                    time.sleep(0.005)
            finally:
                if proc.poll() is None:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
            seconds = time.perf_counter() - start
            logs = {name: _read(work / f"{name}.log") for name in ("parser", "grounder", "engine", "convert")}
            plan = _read(work / "plan.txt")
        return interpret_run(proc.returncode, logs, plan, seconds)

    def close(self) -> None:
        """Nothing outlives a search: each runs in its own process group, killed at its end."""


def _read(path: Path) -> str:
    try:
        with path.open("rb") as fh:
            return fh.read(MAX_OUTPUT_BYTES).decode(errors="replace")
    except FileNotFoundError:
        return ""


def _tail(text: str, lines: int = 3) -> str:
    return " ".join(text.strip().splitlines()[-lines:])[:300]


def interpret_run(returncode: int, logs: dict[str, str], plan: str, seconds: float) -> SearchResult:
    """The outcome of one run from its exit code, its logs and the converted plan."""
    if returncode > 128:
        try:
            sig = signal.Signals(returncode - 128)
        except ValueError:
            sig = None
        what = LIMIT_SIGNALS.get(sig, sig.name if sig else f"status {returncode}")
        return SearchResult(ERROR, f"a PANDA step was ended by {what}", seconds=seconds)
    if returncode == 105:
        return SearchResult(ERROR, "PANDA's resource limits could not be set", seconds=seconds)
    step = {101: "parser", 102: "grounder", 103: "engine", 104: "convert"}.get(returncode)
    if step is not None:
        return SearchResult(ERROR, f"PANDA's {step} exited with an error: {_tail(logs[step])}", seconds=seconds)
    if "==>" in plan:
        try:
            actions, tree = parse_ipc_plan(plan)
        except (ValueError, IndexError) as exc:
            return SearchResult(ERROR, f"cannot read PANDA's plan: {exc}", seconds=seconds)
        return SearchResult(PLAN, "", actions, tree, seconds)
    said = (logs.get("grounder", "") + logs.get("engine", "")).lower()
    if "unsolvable" in said or "no solution" in said:
        return SearchResult(UNSOLVABLE, "PANDA: proven unsolvable", seconds=seconds)
    return SearchResult(ERROR, f"PANDA gave no plan: {_tail(logs.get('engine', ''))}", seconds=seconds)
