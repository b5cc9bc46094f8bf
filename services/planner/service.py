"""The planner service process: gRPC `Plan` and `ListDomains` (protos/planner.proto). Loads the
learner's latest domains at start and again whenever a new version is announced on the bus."""
from __future__ import annotations

import grpc

from ..common.alfred import load_ontology
from ..common.bus import DOMAINS_KEY
from ..common.domain_store import DomainStoreError
from ..common.messages import DomainVersionAnnounced
from ..common.pb import planner_pb2, planner_pb2_grpc
from ..common.rpc import registration
from ..common.service import ServiceContext, ServiceSpec
from .backends.aries import AriesBackend
from .backends.inprocess import InProcessBackend
from .backends.panda import PandaBackend, find_panda
from .convert import to_response
from .domains import DomainError, DomainRegistry
from .engine import PlannerBusy, PlannerEngine


class PlannerServicer(planner_pb2_grpc.PlannerServicer):
    def __init__(self, engine: PlannerEngine, default_timeout_s: float):
        self.engine = engine
        self.default_timeout_s = default_timeout_s

    def Plan(self, request, context):
        timeout = request.timeout_s or self.default_timeout_s
        remaining = context.time_remaining()
        if remaining is not None:  # the caller's gRPC deadline bounds the search too
            timeout = min(timeout, max(remaining - 0.05, 0.01))
        if not request.goal.task_type:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "goal.task_type is empty")
        try:
            out = self.engine.plan(request.goal, request.scene, backend=request.backend, timeout_s=timeout,
                                   cancelled=lambda: not context.is_active())
        except PlannerBusy as exc:
            context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, str(exc))
        return to_response(out)

    def ListDomains(self, request, context):
        reg = self.engine.registry
        return planner_pb2.ListDomainsResponse(version=reg.version.version if reg.version else "", domains=reg.names())


def make_engine(config, log=None, strict: bool = False) -> PlannerEngine:
    """The planner with the configured domains; strict: a store that cannot be read raises."""
    ontology = load_ontology(config.alfred_path)
    registry = DomainRegistry(ontology)
    pc = config.planner
    path = config.resolve(pc.domains)
    try:
        registry.load(path)
    except (DomainStoreError, DomainError) as exc:
        if strict:
            raise
        if log:
            log.warning("no domains loaded yet", extra={"path": str(path), "error": str(exc)})
    backends = {"aries": AriesBackend(), "inprocess": InProcessBackend()}
    panda = find_panda(pc.panda_bin_dir)
    if panda:
        backends["panda"] = PandaBackend(panda)
    return PlannerEngine(ontology, registry, backends, max_concurrent=pc.max_concurrent,
                         default_timeout_s=pc.timeout_s, default_backend=pc.backend)


def build(ctx: ServiceContext):
    engine = make_engine(ctx.config, ctx.log)
    if engine.default_backend == "aries":  # otherwise its servers start on first use
        engine.backends["aries"].warm(min(2, ctx.config.planner.max_concurrent))

    def on_domains(msg: DomainVersionAnnounced, key: str) -> None:
        try:
            engine.registry.load(msg.directory)
        except (DomainStoreError, DomainError) as exc:
            ctx.log.error("announced domains could not be loaded", extra={"version": msg.version, "error": str(exc)})

    ctx.bus.subscribe(DOMAINS_KEY, on_domains, expect=DomainVersionAnnounced)
    ctx.on_stop.append(engine.close)
    return [registration(planner_pb2, planner_pb2_grpc, "Planner", PlannerServicer(engine, ctx.config.planner.timeout_s))]


SPEC = ServiceSpec("planner", build)
