"""Generalized methods (dissertation 4.7.2, step 3): a cluster's parameterized methods merged
by longest common subsequence into recipes and common methods.

The base is the method nearest the cluster's centroid. Each further distinct method first has
every existing common method's body replaced by a call to it; then its longest common run of
calls (contiguous, so one call can stand for it) with any recipe, if at least MIN_RUN long,
becomes a new common method in both; then it is added as a recipe. Methods seen fewer than
`min_support` times, or in less than `min_share` of the cluster, are left out (the
demonstrations hold oddities, and every recipe costs search time)."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from .parameterize import Call, ParamMethod

MIN_RUN = 2


@dataclass(frozen=True)
class CommonRef:
    name: str
    args: tuple[str, ...]

    def __str__(self) -> str:
        return f"{self.name}({', '.join(self.args)})"


Token = Call | CommonRef


@dataclass
class Recipe:
    name: str
    body: list[Token]
    preconditions: tuple[tuple[str, tuple[str, ...]], ...]
    types: tuple[tuple[str, str], ...]
    has: tuple[str, ...]
    support: int


@dataclass
class GeneralMethod:
    cluster: int
    task_type: str  # the cluster's majority task type (for the manifest; never used to merge)
    recipes: list[Recipe] = field(default_factory=list)
    commons: dict[str, list[Token]] = field(default_factory=dict)

    def common_params(self, name: str) -> tuple[str, ...]:
        return tuple(dict.fromkeys(a for t in self.commons[name] for a in t.args))

    def to_json(self) -> dict:
        return {
            "cluster": self.cluster,
            "task_type": self.task_type,
            "recipes": {
                r.name: {
                    "m_name": "solve",
                    "subtasks": [str(t) for t in r.body],
                    "preconditions": [{"on" if p == "in" else p: list(a)} for p, a in r.preconditions]
                    + [{"has": list(r.has)}],
                    "types": dict(r.types),
                    "support": r.support,
                }
                for r in self.recipes
            },
            "common_methods": {
                n: {"m_name": n, "m_args": list(self.common_params(n)), "subtasks": [str(t) for t in b]}
                for n, b in self.commons.items()
            },
        }


def longest_common_run(a: list, b: list) -> tuple[int, int, int]:
    """(start in a, start in b, length) of the longest common contiguous run."""
    best = (0, 0, 0)
    prev = [0] * (len(b) + 1)
    for i in range(1, len(a) + 1):
        cur = [0] * (len(b) + 1)
        for j in range(1, len(b) + 1):
            if a[i - 1] == b[j - 1]:
                cur[j] = prev[j - 1] + 1
                if cur[j] > best[2]:
                    best = (i - cur[j], j - cur[j], cur[j])
        prev = cur
    return best


def replace_run(seq: list, body: list, ref) -> list:
    """Every occurrence of body in seq replaced by ref."""
    out, i, n = [], 0, len(body)
    while i < len(seq):
        if seq[i : i + n] == body:
            out.append(ref)
            i += n
        else:
            out.append(seq[i])
            i += 1
    return out


def merge(method: GeneralMethod, new: list[Token]) -> list[Token]:
    """Fold one more sequence of calls into the method's recipes and common methods; returns
    the new sequence as it is stored (with common-method calls)."""
    for name in sorted(method.commons, key=lambda n: -len(method.commons[n])):
        body = method.commons[name]
        new = replace_run(new, body, CommonRef(name, method.common_params(name)))
    best = None
    for r in method.recipes:
        i, j, n = longest_common_run(r.body, new)
        if n >= MIN_RUN and (best is None or n > best[3]):
            best = (r, i, j, n)
    if best is not None:
        r, i, j, n = best
        body = list(new[j : j + n])
        name = f"common{len(method.commons)}"
        method.commons[name] = body
        ref = CommonRef(name, method.common_params(name))
        for rr in method.recipes:
            rr.body = replace_run(rr.body, body, ref)
        new = replace_run(new, body, ref)
    return new


def generalize(
    cluster: int,
    task_type: str,
    methods: list[ParamMethod],
    base: ParamMethod | None,
    min_support: int = 2,
    min_share: float = 0.0,
) -> GeneralMethod:
    """Recipes and common methods of one cluster; base: its method nearest the centroid.
    A distinct method becomes a recipe when seen at least min_support times and in at least
    min_share of the cluster's methods: rare variants cost search time and add no coverage."""
    support = Counter(methods)
    floor = max(min_support, min_share * len(methods))
    kept = [m for m, c in support.items() if c >= floor] or [m for m, _c in support.most_common(1)]
    if base is not None and base in kept:
        kept.remove(base)
        order = [base]
    else:
        order = []
    order += sorted(kept, key=lambda m: (-support[m], " ".join(map(str, m.calls)), str(m.preconditions)))
    g = GeneralMethod(cluster, task_type)
    for m in order:
        body = merge(g, list(m.calls))
        if any(r.body == body and r.preconditions == m.preconditions for r in g.recipes):
            continue
        g.recipes.append(Recipe(f"recipe{len(g.recipes)}", body, m.preconditions, m.types, m.has, support[m]))
    return g
