"""The whole stack, `htnlift up` with its real supervisor and five services, attacked as issue 37's
done-when says, each attack beside an honest robot's work:

- hostile bus payloads of 8 MiB, one at a time, on every key a service subscribes to (a body of
  empty maps that would inflate 69 times, a schema string of 8 MiB, random bytes, a frame of the
  wrong shape): no service's RSS rises by more than 50 MB, no log by more than 64 kB;
- frames from 1,000 invented robot names in a burst: the honest robot's map is never evicted and
  every one of its frames is mapped (frames of unlisted robots take at most their share of
  vision's time, the rest refused, so it keeps up and Zenoh never gives up on its link);
- 64 stalled uploads held at every service at once (each one cancelled is replaced at once):
  every service's health answers SERVING within 1 s throughout; an honest episode through the
  controller (which calls the llm, vision and the planner, each flooded) ends as it does without
  the flood; the supervisor restarts nothing, though it is configured to restart a service
  unhealthy for 3 s."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import grpc
import msgpack
import numpy as np
import pytest

from htnlift.common.alfred import load_ontology
from htnlift.common.bus import DOMAINS_KEY, Bus, camera_key
from htnlift.common.codec import encode
from htnlift.common.config import MIB, SERVICE_NAMES, load_config
from htnlift.common.messages import AgentPose, CameraFrame
from htnlift.common.pb import controller_pb2, controller_pb2_grpc, vision_pb2, vision_pb2_grpc
from htnlift.common.rpc import channel, health_status
from htnlift.evaluation.episodes import episodes_of
from htnlift.sim.knowledge import load_split

from ..alfred import ALFRED_ROOT, VALID_SEEN, needs_alfred
from ..helpers import PROJECT_ROOT, clean_env, ensure_trained_parser, learned_domains, wait_until, write_stack_config

pytestmark = [needs_alfred, pytest.mark.timeout(1800)]
STALLED = 64  # per service, held at once
# a real RPC of each service: the flood's calls send their headers, never their message
FLOODED_METHOD = {
    "llm": "/htnlift.v1.Llm/Generate",
    "vision": "/htnlift.v1.Vision/GetMap",
    "planner": "/htnlift.v1.Planner/Plan",
    "controller": "/htnlift.v1.Controller/RunEpisode",
    "learner": "/htnlift.v1.Learner/Status",
}


def _cli(path: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "htnlift.cli", "--config", str(path), *args],
        cwd=PROJECT_ROOT,
        env=clean_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


class Flood:
    """STALLED calls per service whose message never comes, each replaced as soon as it ends."""

    def __init__(self, targets: dict[str, str]) -> None:
        self.release = threading.Event()
        self.channels = {
            name: grpc.insecure_channel(t, options=[("grpc.use_local_subchannel_pool", 1)])
            for name, t in targets.items()
        }
        self.started = {name: 0 for name in targets}
        self.codes: dict[str, dict[str, int]] = {name: {} for name in targets}
        self.details: dict[str, str] = {}  # the first refusal's details, by code
        self._ended: list[str] = []
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _never(self):
        self.release.wait()
        return
        yield

    def _start(self, name: str) -> None:
        call = self.channels[name].stream_unary(
            FLOODED_METHOD[name], request_serializer=bytes, response_deserializer=bytes
        )
        future = call.future(self._never(), timeout=600)
        self.started[name] += 1
        future.add_done_callback(lambda f, name=name: self._done(name, f))

    def _done(self, name: str, future) -> None:
        exc = future.exception()
        code = exc.code().name if isinstance(exc, grpc.RpcError) else "OK"
        with self._cond:
            self.codes[name][code] = self.codes[name].get(code, 0) + 1
            if isinstance(exc, grpc.RpcError):
                self.details.setdefault(code, str(exc.details())[:120])
            self._ended.append(name)
            self._cond.notify()

    def _run(self) -> None:
        for name in self.channels:
            for _ in range(STALLED):
                self._start(name)
        while not self.release.is_set():
            with self._cond:
                self._cond.wait_for(lambda: self._ended or self.release.is_set(), timeout=0.5)
                ended, self._ended = self._ended, []
            if self.release.is_set():
                return
            if ended:
                time.sleep(0.02)  # a refused call is replaced too, but not in a hot loop
            for name in ended:  # one stalled call ended: another takes its place
                self._start(name)

    def __enter__(self) -> Flood:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.release.set()
        self._thread.join(10)
        for ch in self.channels.values():
            ch.close()


def _episode(cfg, traj, annotation: int) -> dict:
    with grpc.insecure_channel(cfg.controller.target) as ch:
        resp = controller_pb2_grpc.ControllerStub(ch).RunEpisode(
            controller_pb2.RunEpisodeRequest(
                scene_path=str(Path(traj.path).parent), annotation=annotation, data_dir=str(VALID_SEEN)
            ),
            timeout=600,
        )
    report = json.loads(resp.report_json)
    return {k: report[k] for k in ("success", "goal", "plan", "steps", "actions")}


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    ensure_trained_parser()
    tmp = tmp_path_factory.mktemp("attacked")
    path, cfg = write_stack_config(
        tmp,
        planner={"domains": str(learned_domains())},
        alfred_root=str(ALFRED_ROOT),
        # a service unhealthy for 3 s would be restarted: "nothing restarted" means something here
        supervisor={"stop_grace_s": 4, "health_period_s": 1.0, "unhealthy_after_s": 3.0},
    )
    up = _cli(path, "up")
    try:
        assert up.returncode == 0, up.stdout + up.stderr
        yield path, cfg, _services(path)
    finally:
        down = _cli(path, "down")
        assert down.returncode == 0, down.stderr


def _services(path: Path) -> dict[str, dict]:
    return {s["name"]: s for s in json.loads(_cli(path, "status", "--json").stdout)["services"]}


def _status_mb(pid: int, field: str) -> float:
    text = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(rf"{field}:\s+(\d+) kB", text).group(1)) / 1024


def _rss_mb(pid: int) -> float:
    """The process's own resident memory: VmRSS less the shared memory it maps. On one host
    Zenoh hands a large message over in its publisher's shared-memory segments (16 MiB each,
    /dev/shm/*.zenoh), which the receiver maps once and which are the publisher's memory, not
    the receiver's; they are reported beside (_shm_mb), not hidden."""
    return _status_mb(pid, "VmRSS") - _status_mb(pid, "RssShmem")


def _shm_mb(pid: int) -> float:
    return _status_mb(pid, "RssShmem")


def _hostile_payloads() -> dict[str, bytes]:
    """8 MiB each, as a hostile peer would put them on the bus."""
    n = 8 * MIB

    def envelope(body_header: bytes, body: bytes, schema: object = 1) -> bytes:
        head = msgpack.packb({"schema": schema, "type": "CameraFrame"})[1:]  # the map's entries, no header
        return b"\x83" + head + msgpack.packb("body") + body_header + body

    return {
        "a body of 8 Mi empty maps (decoded whole: ~550 MB)": envelope(b"\xdd" + n.to_bytes(4, "big"), b"\x80" * n),
        "a schema string of 8 MiB": msgpack.packb({"schema": "x" * n, "type": "CameraFrame", "body": {}}),
        "8 MiB of random bytes": np.random.default_rng(0).bytes(n),
        "a well-formed frame of the wrong shape (1448 x 1448 depth)": encode(
            CameraFrame(
                "robot0",
                "hostile",
                1,
                AgentPose(0.0, 0.9, 0.0, 0.0, 30.0),
                np.ones((1448, 1448), np.float32),
                np.zeros((1, 1), np.int32),
                {},
                time.time(),
            )
        ),
    }


def _frame(ont, robot: str, episode: str, step: int) -> CameraFrame:
    depth = np.ones((ont.frame_h, ont.frame_w), np.float32)
    ids = np.zeros((ont.frame_h, ont.frame_w), np.int32)
    return CameraFrame(robot, episode, step, AgentPose(0.0, 0.9, 0.0, 0.0, 30.0), depth, ids, {}, time.time())


def _dropped(cfg) -> dict[str, float]:
    text = urllib.request.urlopen(f"http://127.0.0.1:{cfg.vision.metrics_port}/metrics", timeout=5).read().decode()
    pattern = r'htnlift_bus_dropped_total\{kind="camera_frame",reason="(\w+)",service="vision"\} (\S+)'
    return {m.group(1): float(m.group(2)) for m in re.finditer(pattern, text)}


def _mapped_steps(stub, robot: str, episode: str) -> int:
    key = vision_pb2.MapKey(robot=robot, episode_id=episode)
    try:
        return stub.GetMap(vision_pb2.GetMapRequest(key=key, channel="explored"), timeout=10).step
    except grpc.RpcError as exc:
        assert exc.code() == grpc.StatusCode.NOT_FOUND, exc
        return 0


def test_hostile_8_mib_payloads_and_1000_invented_robots_against_the_running_stack(stack, measured):
    path, cfg, before = stack
    pids = {name: before[name]["pid"] for name in SERVICE_NAMES}
    logs = {name: cfg.run_path / "logs" / f"{name}.log" for name in SERVICE_NAMES}
    ont = load_ontology(ALFRED_ROOT)
    with Bus(cfg.bus) as bus, channel(cfg.vision.target) as ch:
        stub = vision_pb2_grpc.VisionStub(ch)
        step = 0

        def honest_frame(timeout_s: float, what: str) -> None:
            """One more honest frame, published once, and waited for: vision reads its frames in
            order, so once it is mapped, everything published before it has been read."""
            nonlocal step
            step += 1
            bus.publish(camera_key(cfg.robot), _frame(ont, cfg.robot, "honest", step))
            wait_until(lambda: _mapped_steps(stub, cfg.robot, "honest") >= step, timeout_s, what, period_s=0.1)

        for _ in range(11):  # the map's first updates settle the allocator: not the attack's doing
            honest_frame(30, "the honest robot's frame mapped")
        rss0 = {name: _rss_mb(pid) for name, pid in pids.items()}
        shm0 = {name: _shm_mb(pid) for name, pid in pids.items()}
        log0 = {name: p.stat().st_size for name, p in logs.items()}
        payloads = _hostile_payloads()
        rss_rise = {name: 0.0 for name in SERVICE_NAMES}
        for _ in range(3):
            for payload in payloads.values():  # one at a time, on every key a service subscribes to
                bus.session.put(camera_key(cfg.robot), payload)
                bus.session.put(DOMAINS_KEY, payload)
                # vision has read it once the honest frame after it is mapped (in order on the
                # bus); the planner reads its key on a thread of its own
                honest_frame(60, "an honest frame mapped after a hostile payload")
                time.sleep(0.3)
                for name, pid in pids.items():
                    rss_rise[name] = max(rss_rise[name], _rss_mb(pid) - rss0[name])
        log_rise = {name: p.stat().st_size - log0[name] for name, p in logs.items()}
        shm_rise = {name: _shm_mb(pid) - shm0[name] for name, pid in pids.items()}

        # 1,000 invented robot names, one full frame each, interleaved with the honest robot's frames
        invented = 1000
        for i in range(invented):
            bus.publish(camera_key(f"invented{i}"), _frame(ont, f"invented{i}", "e", 1))
            if i % 100 == 99:
                assert _mapped_steps(stub, cfg.robot, "honest") >= step, f"the honest map evicted after {i + 1}"
        honest_frame(120, "an honest frame mapped after the invented robots")
        kept_steps = _mapped_steps(stub, cfg.robot, "honest")
        refused = _dropped(cfg).get("unlisted_busy", 0)
    after = _services(path)
    for name in SERVICE_NAMES:
        assert after[name]["pid"] == pids[name] and after[name]["restarts"] == 0, (name, after[name])
        assert rss_rise[name] < 50, f"{name}: RSS +{rss_rise[name]:.0f} MB after the hostile payloads"
        assert log_rise[name] < 64 * 1024, f"{name}: its log grew {log_rise[name]} bytes"
    assert kept_steps == step  # every honest frame mapped, none lost to an eviction
    assert refused > invented / 2  # the burst took no more than its share of vision
    worst = max(rss_rise, key=rss_rise.get)
    measured(
        f"{len(payloads)} kinds of 8 MiB hostile payload, one at a time, 3 of each on the camera and domain keys, "
        "at `htnlift up`",
        f"largest rise of a service's own RSS {rss_rise[worst]:+.0f} MB ({worst}), of Zenoh's shared memory it maps "
        f"{max(shm_rise.values()):+.0f} MB; logs grew at most "
        f"{max(log_rise.values()) / 1024:.1f} kB; no restarts; the honest robot kept mapping",
    )
    measured(
        f"{invented} invented robot names, one full frame each, beside an honest robot's episode",
        f"the honest map never evicted; all {kept_steps} of its frames mapped; {refused:.0f} invented frames "
        "refused past the unlisted robots' share of vision's time",
    )


def test_64_stalled_uploads_at_every_service_hold_no_health_check_no_episode_and_no_restart(stack, measured):
    path, cfg, before = stack
    trajs, _ = load_split(VALID_SEEN, ALFRED_ROOT, load_config(None).cache_path)
    traj, annotation = episodes_of(trajs, 1)[0]
    quiet = _episode(cfg, traj, annotation)  # the same episode without the flood

    worst: dict[str, float] = {name: 0.0 for name in SERVICE_NAMES}
    unhealthy: list[tuple[str, str, float]] = []
    probing = threading.Event()

    def probe() -> None:
        while not probing.is_set():
            for name in SERVICE_NAMES:
                t0 = time.perf_counter()
                status = health_status(cfg.service(name).health_target, timeout_s=1.0)
                took = time.perf_counter() - t0
                worst[name] = max(worst[name], took)
                # SERVING is an answer within the check's 1 s deadline; `took` adds this process's
                # own delays (channel setup and close, its flood threads' turn at the GIL): on
                # CI one check answered SERVING and took 1.46 s here
                if status != "SERVING":
                    unhealthy.append((name, status, took))
            time.sleep(0.2)

    prober = threading.Thread(target=probe, daemon=True)
    with Flood({name: cfg.service(name).target for name in SERVICE_NAMES}) as flood:
        time.sleep(2.0)  # every service holds its 64 stalled calls
        prober.start()
        t0 = time.perf_counter()
        flooded = _episode(cfg, traj, annotation)
        episode_s = time.perf_counter() - t0
        time.sleep(max(0.0, 8.0 - episode_s))  # past unhealthy_after_s whatever the episode took
        probing.set()
        prober.join(10)
        started = dict(flood.started)
        codes = {name: dict(c) for name, c in flood.codes.items()}
        details = dict(flood.details)
    after = _services(path)
    assert not unhealthy, unhealthy[:10]
    assert flooded == quiet  # the honest episode went through every flooded service unchanged
    for name in SERVICE_NAMES:
        assert after[name]["restarts"] == 0 and after[name]["pid"] == before[name]["pid"], (name, after[name])
        # each stalled call ended cancelled (its slot taken, or its read deadline), or was refused
        refusals = {"CANCELLED", "DEADLINE_EXCEEDED", "RESOURCE_EXHAUSTED", "UNAVAILABLE"}
        assert started[name] >= STALLED and set(codes[name]) <= refusals, (name, codes, details)
    measured(
        f"{STALLED} stalled uploads held at each of the five services at once under `htnlift up` "
        "(each one cancelled replaced at once), an honest episode through the controller meanwhile",
        f"health SERVING throughout, slowest check {max(worst.values()):.2f} s; the episode "
        f"({flooded['steps']} steps, {episode_s:.0f} s) as without the flood; no restarts; stalled calls "
        f"started per service: {started}; how they ended: {codes}; {details}",
    )
