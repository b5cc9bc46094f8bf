"""Sixteen concurrent maximum-size requests to each service of a running stack (every service
with 4 worker threads, so 2 requests run at once): what does not fit is refused at once with
RESOURCE_EXHAUSTED, never queued or crashed; health answers in under 1 s throughout; a caller
that gives up frees its episode; the service is SERVING afterwards and answers an honest request."""

from __future__ import annotations

import time
from pathlib import Path

import grpc
import pytest

from htnlift.common.bus import Bus
from htnlift.common.messages import AgentPose, CameraFrame
from htnlift.common.pb import (
    controller_pb2,
    controller_pb2_grpc,
    learner_pb2,
    learner_pb2_grpc,
    llm_pb2,
    llm_pb2_grpc,
    vision_pb2,
    vision_pb2_grpc,
)
from htnlift.common.rpc import channel, health_status
from htnlift.sim.render import Renderer

from ..alfred import ALFRED_ROOT, VALID_SEEN, first_of, needs_alfred, world_of
from ..helpers import (
    HEALTH_UNDER_LOAD_S,
    burst,
    ensure_trained_parser,
    publish_until_mapped,
    spawn,
    stop,
    tally,
    wait_map_settled,
    wait_serving,
    wait_until,
    write_stack_config,
)

pytestmark = [needs_alfred, pytest.mark.timeout(900)]
BURST = 16  # concurrent callers (helpers.burst's default)
WORKERS = 4  # the admission limit is WORKERS - 2: two threads stay for health


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    from ..helpers import learned_domains

    ensure_trained_parser()
    tmp = tmp_path_factory.mktemp("burst")
    domains = learned_domains()
    path, cfg = write_stack_config(
        tmp,
        alfred_root=str(ALFRED_ROOT),
        request_roots=[str(ALFRED_ROOT), str(tmp)],
        **{name: {"workers": WORKERS} for name in ("llm", "vision", "controller", "learner")},
        planner={"domains": str(domains), "workers": WORKERS},
    )
    procs = {"router": spawn(["router"], path, log=tmp / "router.log")}
    for name in ("llm", "vision", "planner", "controller", "learner"):
        procs[name] = spawn(["serve", name], path, log=tmp / f"{name}.log")
    try:
        for name in ("llm", "vision", "planner", "controller", "learner"):
            wait_serving(cfg.service(name).target, procs[name], timeout_s=180)
        # the llm service loads (on a fresh clone: converts) its model after it first answers health;
        # one token waits for that, so no burst below shares the two cores with it
        with channel(cfg.llm.target) as ch:
            llm_pb2_grpc.LlmStub(ch).Generate(llm_pb2.GenerateRequest(prompt="Hi", max_tokens=1), timeout=300)
        yield cfg, tmp
    finally:
        for p in procs.values():
            stop(p)


def test_vision_full_maps(stack, measured):
    cfg, _tmp = stack
    w = world_of(first_of("pick_and_place_simple"))
    frame = Renderer(w).render()
    a = w.state.agent
    pose = AgentPose(a.x, a.y, a.z, a.rotation, a.horizon)
    key = vision_pb2.MapKey(robot="burst", episode_id="e1")
    with Bus(cfg.bus) as bus, channel(cfg.vision.target) as ch:
        stub = vision_pb2_grpc.VisionStub(ch)

        publish_until_mapped(
            bus, stub, lambda: CameraFrame("burst", "e1", 1, pose, frame.depth, frame.instance_ids, {}), 20
        )
        wait_map_settled(stub, key)
        whole = stub.GetMap(vision_pb2.GetMapRequest(key=key), timeout=10)

    def full_map(ch: grpc.Channel) -> str:  # every channel: the largest answer vision gives
        out = vision_pb2_grpc.VisionStub(ch).GetMap(vision_pb2.GetMapRequest(key=key), timeout=30)
        assert out.data == whole.data  # a busy service never answers with another map
        return "OK"

    codes, health_s = burst(cfg.vision.target, full_map)
    assert len(codes) == BURST and set(codes) <= {"OK", "RESOURCE_EXHAUSTED"}, codes
    assert max(health_s, default=0) < HEALTH_UNDER_LOAD_S, health_s
    measured(
        f"16 concurrent full-map GetMap requests ({len(whole.data) / 1e6:.1f} MB each)",
        f"{tally(codes)}; health answered in at most {max(health_s, default=0) * 1000:.0f} ms",
    )


def test_controller_longest_episodes(stack, measured):
    cfg, _tmp = stack
    traj = first_of("pick_two_obj_and_place")
    req = controller_pb2.RunEpisodeRequest(
        scene_path=str(Path(traj.path).parent),
        annotation=0,
        data_dir=str(VALID_SEEN),
        max_steps=cfg.controller.max_steps,
        max_failures=cfg.controller.max_failures,
        explore_steps=cfg.controller.max_steps,
    )

    def longest_episode(ch: grpc.Channel) -> str:  # the caller gives up after 5 s
        controller_pb2_grpc.ControllerStub(ch).RunEpisode(req, timeout=5)
        return "OK"

    codes, health_s = burst(cfg.controller.target, longest_episode)
    assert len(codes) == BURST and "RESOURCE_EXHAUSTED" in codes, codes
    assert set(codes) <= {"OK", "RESOURCE_EXHAUSTED", "DEADLINE_EXCEEDED"}, codes
    assert max(health_s) < HEALTH_UNDER_LOAD_S, health_s
    # the callers that gave up stop their episodes: the controller is free again within seconds
    stub = controller_pb2_grpc.ControllerStub(channel(cfg.controller.target))
    short = controller_pb2.RunEpisodeRequest(
        scene_path=req.scene_path, annotation=0, data_dir=req.data_dir, max_steps=5, explore_steps=2
    )
    start = time.perf_counter()

    def free() -> bool:
        try:
            stub.RunEpisode(short, timeout=30)
            return True
        except grpc.RpcError as exc:
            assert exc.code() is grpc.StatusCode.RESOURCE_EXHAUSTED, exc
            return False

    wait_until(free, 30, "the controller free after its callers gave up", period_s=0.2)
    freed_s = time.perf_counter() - start
    assert freed_s < 10, freed_s
    measured(
        f"16 concurrent RunEpisode requests at the step caps ({cfg.controller.max_steps} steps), callers gone after 5 s",
        f"{tally(codes)}; health at most {max(health_s) * 1000:.0f} ms; controller free {freed_s:.1f} s after",
    )


def test_llm_longest_generations(stack, measured):
    cfg, _tmp = stack
    prompt = ("Put a washed apple in the fridge. " * 200)[: cfg.llm.max_input_chars]
    req = llm_pb2.GenerateRequest(prompt=prompt, max_tokens=cfg.llm.max_tokens_cap, temperature=0.0)

    def longest_generation(ch: grpc.Channel) -> str:
        out = llm_pb2_grpc.LlmStub(ch).Generate(req, timeout=120)
        assert out.completion_tokens <= cfg.llm.max_tokens_cap
        return "OK"

    codes, health_s = burst(cfg.llm.target, longest_generation)
    assert len(codes) == BURST and "RESOURCE_EXHAUSTED" in codes, codes
    assert set(codes) <= {"OK", "RESOURCE_EXHAUSTED"}, codes
    assert max(health_s) < HEALTH_UNDER_LOAD_S, health_s
    with channel(cfg.llm.target) as ch:
        honest = llm_pb2_grpc.LlmStub(ch).ParseInstruction(
            llm_pb2.ParseInstructionRequest(goal="Put a clean apple in the fridge."), timeout=60
        )
    assert honest.goal.task_type
    measured(
        f"16 concurrent Generate requests of {len(prompt)} characters and {cfg.llm.max_tokens_cap} tokens",
        f"{tally(codes)}; health at most {max(health_s) * 1000:.0f} ms; then parses as before",
    )


def test_learner_whole_train_jobs(stack, measured):
    cfg, tmp = stack
    req = learner_pb2.LearnRequest(data_dir=str(ALFRED_ROOT / "json_2.1.0" / "train"), out_dir=str(tmp / "learned"))

    def whole_train(ch: grpc.Channel) -> str:
        learner_pb2_grpc.LearnerStub(ch).Learn(req, timeout=30)
        return "OK"

    codes, health_s = burst(cfg.learner.target, whole_train)
    # one job runs; every other caller is told at once that one is running
    assert codes.count("OK") == 1 and codes.count("RESOURCE_EXHAUSTED") == BURST - 1, codes
    assert max(health_s, default=0) < HEALTH_UNDER_LOAD_S, health_s
    busy_health: list[float] = []
    for _ in range(20):  # while the job learns, on both cores
        start = time.perf_counter()
        assert health_status(cfg.learner.target, timeout_s=5) == "SERVING"
        busy_health.append(time.perf_counter() - start)
        time.sleep(0.1)
    assert max(busy_health) < HEALTH_UNDER_LOAD_S, busy_health
    measured(
        "16 concurrent Learn requests over the whole train split",
        f"{tally(codes)}; health at most {max(health_s + busy_health) * 1000:.0f} ms while the job runs",
    )
