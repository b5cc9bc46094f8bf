"""The learner service process: gRPC `Learn` (a background job), `Status` (its progress),
`GetDomains` (a version's HDDL). A new version is announced on the bus for the planners."""

from __future__ import annotations

import re
import threading
import uuid
from pathlib import Path

import grpc

from ..common.bus import DOMAINS_KEY
from ..common.domain_store import DomainStoreError, resolve, sha256_file
from ..common.logs import clip
from ..common.messages import DomainVersionAnnounced
from ..common.paths import PathRefused, checked_name, confine, public_error
from ..common.pb import learner_pb2, learner_pb2_grpc
from ..common.rpc import registration
from ..common.service import ServiceContext, ServiceSpec
from .pipeline import LearnOptions, learn, outdated

VERSION_NAME = re.compile(r"v\d{4,8}")  # the store's versions: v0001, v0002, ...


def forget_old_jobs(jobs: dict[str, dict], max_jobs: int) -> None:
    """The oldest finished jobs forgotten until at most max_jobs are left (a running or queued
    one is kept): Status remembers a bounded number, however many jobs callers start."""
    for job_id in [j for j, job in jobs.items() if job["state"] in ("done", "failed")]:
        if len(jobs) <= max(max_jobs, 1):
            break
        del jobs[job_id]


class LearnerServicer(learner_pb2_grpc.LearnerServicer):
    def __init__(self, ctx: ServiceContext):
        self.ctx = ctx
        self.jobs: dict[str, dict] = {}
        self._lock = threading.Lock()
        self.default_out = ctx.config.resolve(ctx.config.planner.domains)

    def Learn(self, request, context):
        roots = self.ctx.config.request_root_paths
        try:  # a caller names data and a store only inside the configured roots
            data = confine(request.data_dir or self.ctx.config.alfred_path / "json_2.1.0" / "train", roots, kind="dir")
            out = confine(request.out_dir, roots, kind="dir", must_exist=False) if request.out_dir else self.default_out
        except PathRefused as exc:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"{exc}")
        job_id = self._start(data, out, request.seed)
        if job_id is None:
            context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, "a learning job is already running")
        return learner_pb2.LearnResponse(job_id=job_id)

    def _start(self, data: Path, out: Path, seed: int) -> str | None:
        """A learning job in the background; None when one is already running."""
        with self._lock:
            if any(j["state"] in ("queued", "running") for j in self.jobs.values()):
                return None
            job_id = uuid.uuid4().hex[:12]
            self.jobs[job_id] = {"state": "queued", "stage": "", "progress": 0.0, "version": "", "error": ""}
            forget_old_jobs(self.jobs, self.ctx.config.learner.max_jobs)
        threading.Thread(target=self._run, args=(job_id, data, out, seed), daemon=True).start()
        return job_id

    def learn_if_empty(self) -> None:
        """A store with no version yet, or only one an older learner wrote, gets the default
        domains, learned from the train split (the old version stays in force meanwhile)."""
        why = "empty"
        try:
            if not outdated(resolve(self.default_out)):
                return
            why = "from an older learner"
        except DomainStoreError:
            pass
        data = self.ctx.config.alfred_path / "json_2.1.0" / "train"
        if not data.is_dir():
            self.ctx.log.warning(
                f"the domain store is {why} and there is no train split to learn from", extra={"data": str(data)}
            )
            return
        job_id = self._start(data, self.default_out, 0)
        self.ctx.log.info(
            f"the domain store is {why}: learning the default domains", extra={"job": job_id, "data": str(data)}
        )

    def _run(self, job_id: str, data: Path, out: Path, seed: int) -> None:
        job = self.jobs[job_id]
        job["state"] = "running"

        def progress(stage: str, frac: float) -> None:
            job["stage"], job["progress"] = stage, frac

        try:
            cfg = self.ctx.config
            _summary, version = learn(
                data,
                out,
                cfg.alfred_path,
                cfg.cache_path,
                LearnOptions(seed=seed, progress=False, encoder=cfg.learner.encoder),
                on_progress=progress,
            )
            job["version"] = version.version
            self.ctx.bus.publish(
                DOMAINS_KEY,
                DomainVersionAnnounced(
                    version.version,
                    str(version.directory),
                    version.manifest_sha256,
                    {t: ",".join(f.name for f in version.domain_files(t)) for t in version.task_types},
                ),
            )
            job["state"] = "done"
        except Exception as exc:  # the job fails; the last good version stays in force
            self.ctx.log.exception("learning failed", extra={"job": job_id})
            job["state"], job["error"] = "failed", public_error(f"{type(exc).__name__}: {exc}")

    def Status(self, request, context):
        job = self.jobs.get(request.job_id)
        if job is None:
            context.abort(grpc.StatusCode.NOT_FOUND, f"no job {clip(repr(request.job_id), 40)}")
        return learner_pb2.StatusResponse(job_id=request.job_id, **job)

    def GetDomains(self, request, context):
        if request.version:
            try:
                checked_name(request.version, VERSION_NAME, "version")
            except PathRefused as exc:
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))
        target = self.default_out / "versions" / request.version if request.version else self.default_out
        try:
            version = resolve(target)
        except DomainStoreError as exc:
            context.abort(grpc.StatusCode.NOT_FOUND, str(exc))
        files = [f for t in version.task_types for f in version.domain_files(t)]
        return learner_pb2.GetDomainsResponse(
            version=version.version,
            domains=[
                learner_pb2.DomainFile(name=f.name, hddl=f.read_text(), sha256=sha256_file(f))
                for f in dict.fromkeys(files)
            ],
        )


def build(ctx: ServiceContext):
    servicer = LearnerServicer(ctx)
    if ctx.config.learner.learn_on_empty_store:
        servicer.learn_if_empty()
    return [registration(learner_pb2, learner_pb2_grpc, "Learner", servicer)]


SPEC = ServiceSpec("learner", build)
