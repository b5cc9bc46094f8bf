"""The planner as other services and tools reach it: `local_planner` (in-process, the default of
every tool) or `RemotePlanner` (the running service); both satisfy `common.contracts.Planner`."""

from __future__ import annotations

from functools import partial

import grpc

from ..common.contracts import PlannerBusy, PlanOutcome, Scene, ServiceError
from ..common.goal import as_proto
from ..common.pb import planner_pb2, planner_pb2_grpc
from ..common.rpc import call, channel, link_of
from .backends.panda import parse_ipc_plan
from .convert import from_response
from .engine import HddlOutcome
from .engine import make_engine as local_planner

__all__ = ["PlannerBusy", "PlanOutcome", "RemotePlanner", "ServiceError", "local_planner"]


class RemotePlanner:
    """The running planner service. Every failure is a ServiceError naming the planner; a
    transient one is retried for retry_s first."""

    def __init__(self, target: str, rpc_margin_s: float = 2.0, retry_s: float = 15.0):
        self._channel = channel(target)
        self._stub = planner_pb2_grpc.PlannerStub(self._channel)
        self.link = link_of(target)
        self.margin, self.retry_s = rpc_margin_s, retry_s
        self.registry = _RemoteRegistry(self._stub)
        self.default_backend = ""  # the backend the service last reported using

    def plan(self, goal, scene: Scene, backend: str = "", timeout_s: float = 0.0, cancelled=None) -> PlanOutcome:
        req = planner_pb2.PlanRequest(goal=as_proto(goal), scene=scene.to_proto(), backend=backend, timeout_s=timeout_s)
        # wait_for_ready: a planner restarting (or a channel in reconnect backoff) gets the
        # request once it is up, within the same deadline; a planner that stays down is a
        # clear DEADLINE_EXCEEDED, not a hang
        resp = call(
            "planner",
            partial(self._stub.Plan, wait_for_ready=True),
            req,
            (timeout_s or 30.0) + self.margin,
            retry_s=self.retry_s,
            link=self.link,
        )
        out = from_response(resp)
        self.default_backend = out.backend or self.default_backend
        return out

    def plan_hddl(self, domain: str, problem: str, backend: str = "", timeout_s: float = 0.0) -> HddlOutcome:
        """A user's own HDDL domain and problem through the service's PlanHDDL."""
        req = planner_pb2.PlanHDDLRequest(domain=domain, problem=problem, backend=backend, timeout_s=timeout_s)
        resp = call(
            "planner",
            partial(self._stub.PlanHDDL, wait_for_ready=True),
            req,
            (timeout_s or 30.0) + self.margin,
            retry_s=self.retry_s,
            passthrough=_bad_request,
            link=self.link,
        )
        out = HddlOutcome(planner_pb2.PlanOutcome.Name(resp.outcome), resp.reason, resp.backend, resp.plan)
        if resp.plan:
            out.actions = parse_ipc_plan(resp.plan)[0]
        out.search_seconds = resp.search_seconds
        return out

    def close(self) -> None:
        self._channel.close()


def _bad_request(exc: grpc.RpcError) -> Exception | None:
    return ValueError(exc.details()) if exc.code() == grpc.StatusCode.INVALID_ARGUMENT else None


class _RemoteRegistry:
    def __init__(self, stub):
        self._stub = stub

    def _list(self) -> planner_pb2.ListDomainsResponse:
        return call("planner", self._stub.ListDomains, planner_pb2.ListDomainsRequest(), 5.0)

    @property
    def version(self):
        resp = self._list()
        return type("V", (), {"version": resp.version})() if resp.version else None

    def names(self) -> list[str]:
        return list(self._list().domains)
