"""PlanOutcome <-> PlanResponse: the one place the planner's result meets its wire form."""

from __future__ import annotations

from ..common.contracts import PlanOutcome, TreeNode
from ..common.paths import public_error
from ..common.pb import common_pb2, planner_pb2


def public_reason(reason: str) -> str:
    """A search's reason as a caller may read it: no server or temp path (a reader's error names
    the temporary file it read), and no longer than 2,000 characters."""
    return public_error(reason)


def to_response(out: PlanOutcome) -> planner_pb2.PlanResponse:
    resp = planner_pb2.PlanResponse(
        outcome=planner_pb2.PlanOutcome.Value(out.outcome),
        reason=public_reason(out.reason),
        search_seconds=out.search_seconds,
        backend=out.backend,
        domain=out.domain,
        domain_version=out.version,
    )
    resp.steps.extend(common_pb2.PlanStep(action=a, args=list(args)) for a, args in out.steps)
    resp.tree.extend(
        planner_pb2.DecompositionNode(task=n.task, args=list(n.args), method=n.method, children=n.children)
        for n in out.tree
    )
    return resp


def from_response(resp: planner_pb2.PlanResponse) -> PlanOutcome:
    return PlanOutcome(
        outcome=planner_pb2.PlanOutcome.Name(resp.outcome),
        reason=resp.reason,
        steps=[(s.action, tuple(s.args)) for s in resp.steps],
        tree=[TreeNode(n.task, tuple(n.args), n.method, list(n.children)) for n in resp.tree],
        search_seconds=resp.search_seconds,
        backend=resp.backend,
        domain=resp.domain,
        version=resp.domain_version,
    )
