"""Helpers for tests that run real processes: a router, services, the supervisor, on
127.0.0.1 with free ports."""

from __future__ import annotations

import gc
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

import grpc
import yaml

from htnlift.common.config import SERVICE_NAMES, Config, load_config
from htnlift.common.rpc import channel, health_status

PROJECT_ROOT = Path(__file__).resolve().parents[1]
PROJECT_CACHE = load_config(None, env={}).cache_path


_PORTS_HANDED_OUT: set[int] = set()
# below Linux's ephemeral range (32768-60999): a port the kernel picks with bind(0) may be given
# to an outgoing connection (a Zenoh client, a gRPC channel) before the server binds it
_ALL_TEST_PORTS = range(20000, 32000)


def _worker_ports(ports: range) -> range:
    """This pytest-xdist worker's share of the test ports (gw0, gw1, ...; all of them without
    xdist): two workers each checking a port free and handing it out, before either service
    binds it, once gave both the same port (planner: "Address already in use")."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1") or 1)
    if not worker.startswith("gw") or not worker[2:].isdigit() or count <= 1:
        return ports
    share = len(ports) // count
    start = ports.start + int(worker[2:]) % count * share
    return range(start, start + share)


_TEST_PORTS = _worker_ports(_ALL_TEST_PORTS)


def chain_plan(depth: int, action: str = "noop", task: str = "t{i}", method: str = "m{i}") -> str:
    """A plan in the IPC 2020 format whose one action sits `depth` compound tasks deep: task and
    method are formats of the level i (1 at the root)."""
    lines = ["==>", f"0 {action}", "root 1"]
    lines += [f"{i} {task.format(i=i)} -> {method.format(i=i)} {i + 1}" for i in range(1, depth)]
    lines += [f"{depth} {task.format(i=depth)} -> {method.format(i=depth)} 0", "<=="]
    return "\n".join(lines) + "\n"


def free_port() -> int:
    """A port free now on 127.0.0.1, outside the ephemeral range, never handed out twice."""
    rng = random.Random(os.getpid() ^ time.monotonic_ns())
    for _ in range(1000):
        port = rng.choice(_TEST_PORTS)
        if port in _PORTS_HANDED_OUT:
            continue
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        _PORTS_HANDED_OUT.add(port)
        return port
    raise AssertionError(f"no free port in {_TEST_PORTS}")


def wait_until(pred: Callable[[], bool], timeout_s: float, what: str, period_s: float = 0.1) -> float:
    start = time.time()
    while time.time() - start < timeout_s:
        if pred():
            return time.time() - start
        time.sleep(period_s)
    raise AssertionError(f"timed out after {timeout_s}s waiting for {what}")


def write_stack_config(tmp: Path, **extra) -> tuple[Path, Config]:
    """A config file with every port free and the run dir under tmp."""
    router = f"tcp/127.0.0.1:{free_port()}"
    data = {
        "run_dir": str(tmp / "run"),
        "cache_dir": str(PROJECT_CACHE),  # trained parsers and converted models are shared across tests
        "log_format": "json",
        "bus": {"mode": "client", "connect": [router]},
        "router": {"listen": [router]},
        "supervisor": {"stop_grace_s": 4},
    }
    for name in SERVICE_NAMES:
        data[name] = {"grpc_port": free_port(), "metrics_port": free_port(), "health_port": free_port()}
    data["learner"]["learn_on_empty_store"] = False  # a test that wants it says so
    # the stacks' tests run the learner's jobs, not its encoder's training (tests/test_contrastive.py)
    data["learner"]["encoder"] = "tfidf"
    for key, value in extra.items():
        data.setdefault(key, {}).update(value) if isinstance(value, dict) else data.__setitem__(key, value)
    path = tmp / "htnlift.yaml"
    path.write_text(yaml.safe_dump(data))
    return path, load_config(path, env={})


def clean_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("HTNLIFT_")}
    env.update(extra)
    return env


def spawn(
    args: list[str], config_path: Path | None, env: dict[str, str] | None = None, log: Path | None = None
) -> subprocess.Popen:
    argv = [sys.executable, "-m", "htnlift.cli"] + (["--config", str(config_path)] if config_path else []) + args
    out = log.open("ab") if log else subprocess.DEVNULL
    proc = subprocess.Popen(argv, cwd=PROJECT_ROOT, env=env or clean_env(), stdout=out, stderr=subprocess.STDOUT)
    proc.log_path = log  # type: ignore[attr-defined]
    return proc


def run_cli(args: list[str], timeout_s: float) -> subprocess.CompletedProcess:
    """`htnlift ARGS` to completion in a clean environment, output captured."""
    return subprocess.run(
        [sys.executable, "-m", "htnlift.cli", *args], capture_output=True, text=True, timeout=timeout_s, env=clean_env()
    )


def stop(proc: subprocess.Popen, timeout_s: float = 10) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def wait_serving(target: str, proc: subprocess.Popen | None = None, timeout_s: float = 30) -> None:
    """Wait for SERVING; if the process dies first, fail at once with its log."""

    def ready() -> bool:
        if proc is not None and proc.poll() is not None:
            log = getattr(proc, "log_path", None)
            text = log.read_text()[-3000:] if log and log.exists() else "(no log)"
            raise AssertionError(f"process for {target} exited with {proc.returncode}:\n{text}")
        return health_status(target, timeout_s=0.5) == "SERVING"

    wait_until(ready, timeout_s, f"{target} SERVING")


@contextmanager
def cache_lock(name: str) -> Iterator[None]:
    """One test process at a time trains a shared artifact (pytest-xdist runs two): the other
    waits, then finds it in the cache instead of training it beside the first."""
    import fcntl

    PROJECT_CACHE.mkdir(parents=True, exist_ok=True)
    with open(PROJECT_CACHE / f".{name}.lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def ensure_trained_parser() -> None:
    """Train (once, into the shared cache) the learned parser the llm service loads, so a
    service's first request does not wait minutes for it."""
    from htnlift.llm.learned import load_learned_parser

    with cache_lock("parser"):
        load_learned_parser(load_config(None, env={}).training_split, PROJECT_CACHE)


DEFAULT_DOMAINS = load_config(None, env={}).resolve(load_config(None, env={}).planner.domains)


def learned_domains() -> Path:
    """The default domain store (planner.domains, what `make up` plans with), learned from the
    train split into it once when it has no version this learner wrote. Learned with TF-IDF, not
    the default contrastive encoder: the two encoders' domains give the same episodes action for
    action (docs/encoders.md), and TF-IDF learns them in seconds where the encoder's first training
    takes minutes; the contrastive path is tested in tests/test_contrastive.py and by the holdout."""
    from htnlift.common.domain_store import DomainStoreError, resolve
    from htnlift.learner.pipeline import LearnOptions, learn, outdated

    with cache_lock("domains"):
        try:
            if not outdated(resolve(DEFAULT_DOMAINS)):
                return DEFAULT_DOMAINS
        except DomainStoreError:
            pass
        cfg = load_config(None, env={})
        learn(
            cfg.training_split.directory,
            DEFAULT_DOMAINS,
            cfg.alfred_path,
            PROJECT_CACHE,
            LearnOptions(progress=False, encoder="tfidf"),
        )
    return DEFAULT_DOMAINS


def burst(target: str, call: Callable[[grpc.Channel], str], n: int = 16) -> tuple[list[str], list[float]]:
    """n callers at once, each on its own channel; returns their status codes and how long
    each health check took while any of them was still waiting."""
    codes: list[str] = []
    health_s: list[float] = []
    ready = threading.Barrier(n)

    def one(_i: int) -> None:
        with channel(target) as ch:
            grpc.channel_ready_future(ch).result(timeout=10)
            ready.wait()
            try:
                codes.append(call(ch))
            except grpc.RpcError as exc:
                codes.append(exc.code().name)

    # Late in a whole run this process holds gigabytes of earlier tests' objects; a full collection
    # set off by the answers arriving would be charged to a health check. Frozen, they are not scanned.
    gc.collect()
    gc.freeze()
    try:
        with ThreadPoolExecutor(n) as pool:
            futures = [pool.submit(one, i) for i in range(n)]
            while not all(f.done() for f in futures):
                start = time.perf_counter()
                status = health_status(target, timeout_s=5)
                health_s.append(time.perf_counter() - start)
                assert status == "SERVING", status
                time.sleep(0.1)
            for f in futures:
                f.result()
    finally:
        gc.unfreeze()
    return codes, health_s


# A service whose health waited behind its work would answer after a whole request (seconds to
# minutes here); on two loaded cores a free health thread still answers well within this.
HEALTH_UNDER_LOAD_S = 2.0


def tally(codes: list[str]) -> str:
    return ", ".join(f"{codes.count(c)} {c}" for c in sorted(set(codes)))


@contextmanager
def serving_llm(tmp: Path, timeout_s: float = 90, **llm: object) -> Iterator[tuple]:
    """A router and the llm service (settings `llm` over the test defaults, an OpenAI port of its
    own) as processes; yields (Llm stub, config, config path, OpenAI port)."""
    from htnlift.common.pb import llm_pb2_grpc

    ensure_trained_parser()
    openai_port = free_port()
    path, cfg = write_stack_config(tmp, llm={"openai_port": openai_port, **llm})
    router = spawn(["router"], path, log=tmp / "router.log")
    proc = spawn(["serve", "llm"], path, log=tmp / "llm.log")
    try:
        wait_serving(cfg.llm.target, proc, timeout_s=timeout_s)
        with channel(cfg.llm.target) as ch:
            yield llm_pb2_grpc.LlmStub(ch), cfg, path, openai_port
    finally:
        stop(proc)
        stop(router)


def chat(text: str):
    """One user message."""
    from htnlift.common.pb import llm_pb2

    return [llm_pb2.ChatMessage(role="user", content=text)]


def publish_until_mapped(bus, stub, frame: Callable[[], object], timeout_s: float = 20) -> None:
    """Publish camera frames (made by `frame`, a CameraFrame each time) until the vision service
    has mapped one: a subscription made just now may miss the first frames."""
    from htnlift.common.bus import camera_key
    from htnlift.common.pb import vision_pb2

    def mapped() -> bool:
        f = frame()
        bus.publish(camera_key(f.robot), f)
        key = vision_pb2.MapKey(robot=f.robot, episode_id=f.episode_id)
        try:
            return stub.GetMap(vision_pb2.GetMapRequest(key=key, channel="explored"), timeout=5).step >= 1
        except grpc.RpcError:
            return False

    wait_until(mapped, timeout_s, "a frame mapped", period_s=0.3)


def wait_map_settled(stub, key, timeout_s: float = 20, quiet_s: float = 1.0) -> int:
    """Wait until the vision service has taken in every frame in flight: its map's step count
    unchanged for quiet_s (publish_until_mapped leaves frames queued, and each one integrated
    adds obstacle votes). Returns the step count."""
    from htnlift.common.pb import vision_pb2

    def step() -> int:
        return stub.GetMap(vision_pb2.GetMapRequest(key=key, channel="explored"), timeout=5).step

    last, since = step(), time.monotonic()
    deadline = since + timeout_s
    while time.monotonic() < deadline:
        time.sleep(0.2)
        now = step()
        if now != last:
            last, since = now, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            return now
    raise AssertionError(f"the map was still changing after {timeout_s} s (step {last})")


def start_prometheus(tmp: Path, config: dict) -> tuple[subprocess.Popen, int]:
    """A real Prometheus (Debian's, on the PATH) with `config` as its configuration, its data and
    log under tmp, listening on a free 127.0.0.1 port: (its process, that port)."""
    import shutil

    (tmp / "prometheus.yml").write_text(yaml.safe_dump(config))
    port = free_port()
    server = subprocess.Popen(
        [
            str(shutil.which("prometheus")),
            f"--config.file={tmp / 'prometheus.yml'}",
            f"--storage.tsdb.path={tmp / 'tsdb'}",
            f"--web.listen-address=127.0.0.1:{port}",
        ],
        stdout=(tmp / "prometheus.log").open("wb"),
        stderr=subprocess.STDOUT,
    )
    return server, port
