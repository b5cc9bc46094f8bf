"""HTN search backends behind one interface: the in-process total-order search, Aries (through
unified-planning) and PANDA."""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from typing import Protocol

from ...common.contracts import ERROR, PLAN, TIMEOUT, UNSOLVABLE, TreeNode

__all__ = ["ERROR", "PLAN", "TIMEOUT", "UNSOLVABLE", "Backend", "SearchResult", "TreeNode"]


@dataclass
class SearchResult:
    outcome: str
    reason: str = ""
    actions: list[tuple[str, tuple[str, ...]]] = field(default_factory=list)  # primitive (name, HDDL args)
    tree: list[TreeNode] = field(default_factory=list)  # tree[0] is the root
    seconds: float = 0.0
    # UNSOLVABLE within a bound of the search (its depth), not a proof that no plan exists
    bounded: bool = False
    # the plan in the IPC 2020 format, once written (a portfolio's verified plan: written once)
    plan_text: str = ""


class Backend(Protocol):
    name: str

    def solve(self, domain, problem, timeout_s: float, cancelled=None) -> SearchResult:
        """Search for a plan of problem (a ProblemIR) in domain (a LoadedDomain) within
        timeout_s, killing the search at the deadline or when cancelled() turns true."""
        ...

    def close(self) -> None: ...


def dies_with_parent(argv: list[str]) -> list[str]:
    """argv run so that it is killed when the thread that started it dies (util-linux's
    setpriv --pdeathsig): a planner killed with SIGKILL leaves no solver behind. preexec_fn
    would do the same but is unsafe in a process with threads."""
    setpriv = shutil.which("setpriv")
    return [setpriv, "--pdeathsig", "KILL", "--", *argv] if setpriv else argv
