"""The controller's knowledge bases against a running controller (issue 37, finding 11): it kept
one per distinct data_dir without bound (about 450 MB each for the train split). Now it keeps
controller.max_knowledge_bases, the least recently used going first, and a bad data_dir (no
trajectories, or more than controller.max_trajectories) is refused before anything is evicted
for it. Each split here is one real ALFRED
trajectory, so a load is seconds; the log's "knowledge loaded" lines say what was loaded."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import grpc

from htnlift.common.pb import controller_pb2, controller_pb2_grpc

from ..alfred import ALFRED_ROOT, first_of, needs_alfred
from ..helpers import spawn, stop, wait_serving, write_stack_config

pytestmark = needs_alfred


def _loads(log: Path) -> list[str]:
    out = []
    for line in log.read_text().splitlines():
        if line.startswith("{") and '"knowledge loaded"' in line:
            out.append(Path(json.loads(line)["data_dir"]).name)
    return out


def test_knowledge_bases_are_bounded_and_a_bad_data_dir_evicts_none(tmp_path, measured):
    traj = first_of("pick_and_place_simple")
    trial = Path(traj.path).parent
    own = tmp_path / "splits"
    for split in ("a", "b", "c"):  # three splits of one trajectory each
        shutil.copytree(trial, own / split / trial.parent.name / trial.name)
    (own / "empty").mkdir()
    for i in range(4):  # more than controller.max_trajectories: as the ALFRED root would be
        shutil.copytree(trial, own / "all" / f"{trial.parent.name}-{i}" / trial.name)
    # no other service is running: each episode ends at its first calls (retried 0.5 s), after
    # its knowledge is loaded
    path, cfg = write_stack_config(
        tmp_path,
        request_roots=[str(ALFRED_ROOT), str(own)],
        controller={"max_knowledge_bases": 2, "max_trajectories": 3},
        llm={"retry_s": 0.5},
        vision={"retry_s": 0.5},
        planner={"retry_s": 0.5},
    )
    router = spawn(["router"], path, log=tmp_path / "router.log")
    log = tmp_path / "controller.log"
    proc = spawn(["serve", "controller"], path, log=log)
    try:
        wait_serving(cfg.controller.target, proc)
        with grpc.insecure_channel(cfg.controller.target) as ch:
            stub = controller_pb2_grpc.ControllerStub(ch)

            def run(split: str) -> None:
                scene = next((own / split).glob("*/*"))
                req = controller_pb2.RunEpisodeRequest(scene_path=str(scene), data_dir=str(own / split), max_steps=5)
                try:
                    stub.RunEpisode(req, timeout=120)
                except grpc.RpcError as exc:  # the episode's own failure (no llm), never the data_dir's
                    assert "bad_data_dir" not in exc.details(), exc.details()

            for split in ("a", "b", "a", "c", "a"):  # c evicts b (a was used since)
                run(split)
                for bad, why in (("empty", "no traj_data.json"), ("all", "too_large: 4 trajectories")):
                    try:
                        stub.RunEpisode(
                            controller_pb2.RunEpisodeRequest(scene_path=str(trial), data_dir=str(own / bad)), timeout=30
                        )
                        raise AssertionError(f"data_dir {bad} was accepted")
                    except grpc.RpcError as exc:
                        assert exc.code() == grpc.StatusCode.INVALID_ARGUMENT and "bad_data_dir" in exc.details()
                        assert why in exc.details() and str(tmp_path) not in exc.details()  # no server path
            run("b")  # b again: loaded anew, c goes
    finally:
        stop(proc)
        stop(router)
    loads = _loads(log)
    assert loads == ["a", "b", "c", "b"], loads
    measured(
        "RunEpisode over 3 data_dirs (a, b, a, c, a, b), an empty one and one of more than "
        "controller.max_trajectories between each, controller.max_knowledge_bases 2, against a running controller",
        f"loaded in turn {', '.join(loads)}: at most 2 kept, the least recently used going; "
        "the bad data_dirs refused INVALID_ARGUMENT bad_data_dir (no trajectories; too_large) 5 times each, "
        "evicting nothing",
    )
