"""HTN search backends behind one interface: the in-process total-order search, Aries (through
unified-planning) and PANDA."""

from __future__ import annotations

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


class Backend(Protocol):
    name: str

    def solve(self, domain, problem, timeout_s: float, cancelled=None) -> SearchResult:
        """Search for a plan of problem (a ProblemIR) in domain (a LoadedDomain) within
        timeout_s, killing the search at the deadline or when cancelled() turns true."""
        ...

    def close(self) -> None: ...
