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
import re
import resource
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

from ...common.config import PANDA_FILES_PER_SEARCH, PlannerConfig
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


STEPS = {101: "parser", 102: "grounder", 103: "engine", 104: "convert"}  # by the script's exit code


def _within_hard(limit: int, value: int, unit: int) -> int:
    """value (in units of `unit` bytes or seconds), or this process's hard limit when that is
    lower: ulimit cannot raise a hard limit, and every search would fail to start."""
    hard = resource.getrlimit(limit)[1]
    return value if hard == resource.RLIM_INFINITY else max(min(value, hard // unit), 1)


def limits_prefix(memory_mib: int, cpu_s: int, file_mib: int) -> str:
    """The shell lines that put every later command under the limits (hard ones too: a step
    cannot raise them; CPU time soft at cpu_s, so SIGXCPU names it, and hard 5 s later) and keep
    its temporary files in the working directory. A limit this process has lower already is
    kept (the bash child inherits it)."""
    cpu_s = max(cpu_s, 1)
    memory_kib = _within_hard(resource.RLIMIT_AS, max(memory_mib, 64) * 1024, 1024)
    file_blocks = _within_hard(resource.RLIMIT_FSIZE, max(file_mib, 1) * 1024, 1024)
    cpu_hard = _within_hard(resource.RLIMIT_CPU, cpu_s + 5, 1)
    return (
        f"ulimit -v {memory_kib} -f {file_blocks} -t {cpu_hard} "
        f"&& ulimit -S -t {min(cpu_s, cpu_hard)} || exit 105\n"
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
        memory_mib: int = PlannerConfig.child_memory_mib,
        file_mib: int = PlannerConfig.child_file_mib,
    ):
        self.bin = binaries
        self.engine_args = tuple(engine_args)
        self.memory_mib, self.file_mib = memory_mib, file_mib

    def command(self, cpu_s: int = 600) -> list[str]:
        """Parse, ground, search, convert: each step's output in its own file of the work dir,
        under the limits. A step that fails writes its name and raw exit status to `status`
        (interpret_run reads it: 128 + N is a signal only when N is one), and a step ended by a
        signal exits the script with its status (128 + it)."""
        p, g, e = (self.bin[n] for n in BINARIES)
        engine = " ".join(f"'{a}'" for a in self.engine_args)
        # each step dies with the shell, as the shell dies with the planner (dies_with_parent)
        w = " ".join(f"'{a}'" for a in dies_with_parent([]))

        def failed(code: int) -> str:
            return f'|| {{ s=$?; echo "{STEPS[code]} $s" > status; exit $(( s > 128 ? s : {code} )); }}'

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
            need = PANDA_FILES_PER_SEARCH * self.file_mib << 20
            free = shutil.disk_usage(work).free
            if free < need:  # files of child_file_mib each would fill it (an evicted pod, a full /tmp)
                return SearchResult(
                    ERROR,
                    f"not enough free space for a PANDA search: {free >> 20} MiB free in its temporary "
                    f"directory, {need >> 20} MiB needed ({PANDA_FILES_PER_SEARCH} files of planner.child_file_mib)",
                    seconds=time.perf_counter() - start,
                )
            (work / "domain.hddl").write_text(domain_text)
            (work / "problem.hddl").write_text(problem_text)
            # its CPU limit is its deadline + 5: the deadline ends it first
            stopped, returncode = _run(self.command(cpu_s=math.ceil(timeout_s) + 5), work, start + timeout_s, cancelled)
            if stopped == "cancelled":
                return SearchResult(ERROR, "cancelled by the caller", seconds=time.perf_counter() - start)
            if stopped:
                why = f"no plan within {timeout_s:.3g} s; search killed"
                return SearchResult(TIMEOUT, why, seconds=time.perf_counter() - start)
            seconds = time.perf_counter() - start
            logs = {name: _read(work / f"{name}.log") for name in STEPS.values()}
            plan = _read(work / "plan.txt")
            status = _read(work / "status")
        return interpret_run(returncode, logs, plan, seconds, status)

    def verify_text(
        self, domain_text: str, problem_text: str, plan_text: str, timeout_s: float, cancelled=None
    ) -> tuple[bool, str]:
        """PANDA's verifier (`pandaPIparser -v`) on a plan of any HDDL texts, confined as a search
        is (the same limits, its own process group killed at timeout_s or on cancel): a user's
        text reaches it through the portfolio. (valid, what it said)."""
        with tempfile.TemporaryDirectory(prefix="htnlift-verify-") as tmp:
            work = Path(tmp)
            free = shutil.disk_usage(work).free
            if free < PANDA_FILES_PER_SEARCH * self.file_mib << 20:
                return (
                    False,
                    f"not enough free space to verify a plan: {free >> 20} MiB free in its temporary directory",
                )
            for name, text in (("domain.hddl", domain_text), ("problem.hddl", problem_text), ("plan.txt", plan_text)):
                (work / name).write_text(text)
            w = " ".join(f"'{a}'" for a in dies_with_parent([]))
            script = limits_prefix(self.memory_mib, math.ceil(timeout_s) + 5, self.file_mib) + (
                f'{w} "{self.bin["pandaPIparser"]}" -v domain.hddl problem.hddl plan.txt > verify.log 2>&1\n'
            )
            stopped, status = _run(["bash", "-c", script], work, time.perf_counter() + timeout_s, cancelled)
            said = _read(work / "verify.log")
        if stopped == "cancelled":
            return False, "cancelled by the caller"
        if stopped:
            return False, f"the verifier did not answer within {timeout_s:.0f} s"
        valid, said = verdict(said)
        if not valid and "Plan verification result" not in said:  # it ended without a verdict
            sig = _signal(status or 0)
            ended = LIMIT_SIGNALS.get(sig, sig.name) if sig else f"exit status {status}"
            return False, f"the verifier gave no verdict: it ended by {ended}: {_tail(said)}"
        return valid, said

    def close(self) -> None:
        """Nothing outlives a search: each runs in its own process group, killed at its end."""


def _run(argv: list[str], work: Path, deadline: float, cancelled) -> tuple[str, int | None]:
    """argv run in work as its own process group (killed as one), dying with this thread; killed
    at deadline (time.perf_counter) or when cancelled() turns true. (why it was stopped:
    "deadline", "cancelled" or "" when it ended by itself; its exit status)."""
    proc = subprocess.Popen(
        dies_with_parent(argv),
        cwd=work,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    stopped = ""
    try:
        while proc.poll() is None:
            if cancelled is not None and cancelled():
                stopped = "cancelled"
                break
            if time.perf_counter() >= deadline:
                stopped = "deadline"
                break
            time.sleep(0.005)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return stopped, proc.returncode


def verdict(said: str) -> tuple[bool, str]:
    """The verifier's output read: (valid, what it said without its colours)."""
    said = re.sub(r"\x1b\[[0-9;]*m", "", said[-4000:])
    return "Plan verification result: true" in said, said.strip()


def _read(path: Path) -> str:
    try:
        with path.open("rb") as fh:
            return fh.read(MAX_OUTPUT_BYTES).decode(errors="replace")
    except FileNotFoundError:
        return ""


def _tail(text: str, lines: int = 3) -> str:
    return " ".join(text.strip().splitlines()[-lines:])[:300]


def _signal(status: int) -> signal.Signals | None:
    """The signal a shell's status 128 + N names, or None when N is no signal (a program's own
    exit(-1) is status 255, not signal 127)."""
    if status <= 128:
        return None
    try:
        return signal.Signals(status - 128)
    except ValueError:
        return None


def interpret_run(returncode: int, logs: dict[str, str], plan: str, seconds: float, status: str = "") -> SearchResult:
    """The outcome of one run from its exit code, the failed step's `status` line ("<step>
    <raw status>", when one failed), its logs and the converted plan."""
    step, raw = None, returncode
    parts = status.split()
    if len(parts) == 2 and parts[0] in STEPS.values() and parts[1].isdigit():
        step, raw = parts[0], int(parts[1])
    elif returncode in STEPS:
        step = STEPS[returncode]
    tail = _tail(logs.get(step, "")) if step else ""
    who = f"PANDA's {step}" if step else "a PANDA step"
    sig = _signal(raw)
    if sig is not None:
        what = LIMIT_SIGNALS.get(sig, sig.name)
        return SearchResult(ERROR, f"{who} was ended by {what}" + (f": {tail}" if tail else ""), seconds=seconds)
    if returncode == 105:
        return SearchResult(ERROR, "PANDA's resource limits could not be set", seconds=seconds)
    if step is not None:
        return SearchResult(ERROR, f"{who} exited with an error (status {raw}): {tail}", seconds=seconds)
    if returncode > 128:
        return SearchResult(ERROR, f"a PANDA step exited with status {returncode}", seconds=seconds)
    if returncode < 0:  # the script itself, by a signal (the kernel's OOM killer, most likely)
        name = _signal(128 - returncode)
        return SearchResult(
            ERROR, f"the PANDA script was ended by {name.name if name else returncode}", seconds=seconds
        )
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
