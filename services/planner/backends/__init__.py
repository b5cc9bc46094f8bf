"""HTN search backends behind one interface: Aries (through unified-planning) and PANDA."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

PLAN, UNSOLVABLE, TIMEOUT, ERROR = "PLAN", "UNSOLVABLE", "TIMEOUT", "ERROR"


@dataclass
class TreeNode:
    task: str
    args: tuple[str, ...]
    method: str = ""                              # "" for a primitive action
    children: list[int] = field(default_factory=list)


@dataclass
class SearchResult:
    outcome: str
    reason: str = ""
    actions: list[tuple[str, tuple[str, ...]]] = field(default_factory=list)  # primitive (name, HDDL args)
    tree: list[TreeNode] = field(default_factory=list)                          # tree[0] is the root
    seconds: float = 0.0


class Backend(Protocol):
    name: str

    def solve(self, domain, problem, timeout_s: float, cancelled=None) -> SearchResult:
        """Search for a plan of problem (a ProblemIR) in domain (a LoadedDomain) within
        timeout_s, killing the search at the deadline or when cancelled() turns true."""
        ...

    def close(self) -> None: ...
