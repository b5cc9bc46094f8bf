"""Learner jobs over gRPC (review of issue 37, finding 17: the bound was tested on a dict): Learn
after Learn, each job failing at once, Status keeps the newest learner.max_jobs and answers
NOT_FOUND for the oldest, and a failed job's error names no server path. A real gRPC server on
127.0.0.1 in this process, the learning itself replaced by a failure (a real one takes minutes)."""

from __future__ import annotations

import logging
from types import SimpleNamespace

import grpc

from htnlift.common.config import Config
from htnlift.common.pb import learner_pb2, learner_pb2_grpc
from htnlift.common.rpc import RpcServer, channel, registration
from htnlift.learner import service

from .helpers import wait_until


def test_status_remembers_the_newest_max_jobs_and_their_errors_name_no_path(tmp_path, monkeypatch):
    def learn(data, out, *args, **kwargs):
        raise FileNotFoundError(f"{data}/traj_data.json vanished")

    monkeypatch.setattr(service, "learn", learn)
    config = Config(run_dir=str(tmp_path / "run"), alfred_root=str(tmp_path / "alfred"))
    config.request_roots = [str(tmp_path)]
    config.learner.max_jobs = 4
    (tmp_path / "data").mkdir()
    ctx = SimpleNamespace(config=config, log=logging.getLogger("test"), bus=None)
    srv = RpcServer("learnertest", "127.0.0.1", 0, [registration(learner_pb2, learner_pb2_grpc, "Learner",
                                                                 service.LearnerServicer(ctx))])  # fmt: skip
    srv.start()
    try:
        with channel(f"127.0.0.1:{srv.port}") as ch:
            stub = learner_pb2_grpc.LearnerStub(ch)

            def status(job_id: str):
                return stub.Status(learner_pb2.StatusRequest(job_id=job_id), timeout=5)

            ids = []
            for _ in range(7):
                job = stub.Learn(learner_pb2.LearnRequest(data_dir=str(tmp_path / "data")), timeout=5).job_id
                wait_until(lambda job=job: status(job).state == "failed", 10, "the job failed")
                ids.append(job)
            for old in ids[:3]:
                try:
                    status(old)
                    raise AssertionError(f"job {old} remembered beyond learner.max_jobs")
                except grpc.RpcError as exc:
                    assert exc.code() == grpc.StatusCode.NOT_FOUND
            last = status(ids[-1])
            assert last.state == "failed" and "vanished" in last.error and str(tmp_path) not in last.error
            assert all(status(j).state == "failed" for j in ids[3:])
    finally:
        srv.stop(0)
