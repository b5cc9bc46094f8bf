"""The planner service process: gRPC `Plan` and `ListDomains` (protos/planner.proto). Loads the
learner's latest domains at start and again whenever a new version is announced on the bus."""

from __future__ import annotations

import math

import grpc
from prometheus_client import Counter

from ..common.bus import DOMAINS_KEY
from ..common.contracts import PlannerBusy, Scene
from ..common.domain_store import DomainStoreError
from ..common.goal import FormalGoal
from ..common.messages import DomainVersionAnnounced
from ..common.pb import planner_pb2, planner_pb2_grpc
from ..common.rpc import registration
from ..common.service import ServiceContext, ServiceSpec
from . import hddl
from .convert import public_reason, to_response
from .domains import DomainError, announced_directory
from .engine import PlannerEngine, make_engine


class PlannerServicer(planner_pb2_grpc.PlannerServicer):
    def __init__(self, engine: PlannerEngine, max_objects: int = 2000):
        self.engine = engine  # its deadline_s() holds the default and the maximum timeout
        self.max_objects = max_objects

    def _timeout(self, request, context) -> float:
        if math.isnan(request.timeout_s) or request.timeout_s < 0:
            context.abort(
                grpc.StatusCode.INVALID_ARGUMENT, "timeout_s must be a number >= 0 (0 = the planner's default)"
            )
        timeout = self.engine.deadline_s(request.timeout_s)  # inf and huge values clamped to the maximum
        remaining = context.time_remaining()
        if remaining is not None:  # the caller's gRPC deadline bounds the search too
            timeout = min(timeout, max(remaining - 0.05, 0.01))
        return timeout

    def Plan(self, request, context):
        timeout = self._timeout(request, context)
        if not request.goal.task_type:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "goal.task_type is empty")
        if len(request.scene.objects) > self.max_objects:
            context.abort(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"too_many_objects: the scene has {len(request.scene.objects)} objects, at most {self.max_objects}",
            )
        try:
            out = self.engine.plan(
                FormalGoal.from_proto(request.goal),
                Scene.from_proto(request.scene),
                backend=request.backend,
                timeout_s=timeout,
                cancelled=lambda: not context.is_active(),
            )
        except PlannerBusy as exc:
            context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, str(exc))
        return to_response(out)

    def PlanHDDL(self, request, context):
        timeout = self._timeout(request, context)
        if request.backend and request.backend not in hddl.BACKENDS:
            context.abort(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"backend {request.backend!r}; backends are {', '.join(hddl.BACKENDS)}",
            )
        try:
            hddl.check_text(request.domain, request.problem)
        except hddl.Unsupported:
            pass  # answered below as UNSUPPORTED, like any other construct a backend lacks
        except ValueError as exc:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))
        try:
            out = self.engine.plan_hddl(
                request.domain, request.problem, request.backend, timeout, cancelled=lambda: not context.is_active()
            )
        except PlannerBusy as exc:
            context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, str(exc))
        return planner_pb2.PlanHDDLResponse(
            outcome=planner_pb2.PlanOutcome.Value(out.outcome),
            reason=public_reason(out.reason),
            plan=out.plan,
            search_seconds=out.search_seconds,
            backend=out.backend,
            actions=len(out.actions),
        )

    def ListDomains(self, request, context):
        reg = self.engine.registry
        return planner_pb2.ListDomainsResponse(version=reg.version.version if reg.version else "", domains=reg.names())


def build(ctx: ServiceContext):
    engine = make_engine(ctx.config, ctx.log)
    default = engine.backends.get(engine.default_backend)
    if hasattr(default, "warm"):  # the default backend's processes start now; the others on first use
        default.warm(min(2, ctx.config.planner.max_concurrent))

    configured = ctx.config.resolve(ctx.config.planner.domains)
    # every domain parsed before serving (a second each): no plan waits for a parse, and a domain
    # that does not parse is logged at start. Not in a thread beside the requests: parsing holds
    # the interpreter, and a cancelled search's slot was freed late
    engine.registry.check()

    def on_domains(msg: DomainVersionAnnounced, key: str) -> None:
        current = engine.registry.version.version if engine.registry.version else ""
        try:
            directory = announced_directory(msg.directory, msg.version, msg.manifest_sha256, configured, current)
            if directory is None:
                ANNOUNCEMENTS.labels("current").inc()
                return
            engine.registry.load(directory, parse=True)  # parsed before it replaces the version in force
            ANNOUNCEMENTS.labels("loaded").inc()
        except (DomainStoreError, DomainError) as exc:
            ANNOUNCEMENTS.labels("refused").inc()
            ctx.log.error("announced domains refused", extra={"version": msg.version[:40], "error": str(exc)})

    ctx.bus.subscribe(DOMAINS_KEY, on_domains, expect=DomainVersionAnnounced)
    ctx.on_stop.append(engine.close)
    return [
        registration(
            planner_pb2,
            planner_pb2_grpc,
            "Planner",
            PlannerServicer(engine, ctx.config.planner.max_objects),
        )
    ]


ANNOUNCEMENTS = Counter(
    "htnlift_planner_announcements_total", "domain versions announced on the bus, by what the planner did", ["outcome"]
)
SPEC = ServiceSpec("planner", build)
