"""`htnlift bench robot`: what a robot on its own host sends the stack, and whether the stack's
map is the same for it (docs/robot.md).

Episodes of held-out train floor plans are explored (frontier, 300 actions, as map-eval) with
ground-truth and with noisy perception. Every frame is measured on the bus as schema 1 sent it
(float32 depth, int32 ids, raw) and as this build sends it (camera.depth_to_wire and ids_to_wire,
then the codec's zstd), and the compressors the registries offer are compared on the same frames.
Two maps are fed side by side from the same frames, one with the in-process float depth and one
with what vision decodes off the wire; their grids are compared cell for cell and their
map-eval figures side by side. The two-host rows (link cut, added delay) come from
`deploy/two-host.sh bench`, which runs episodes across network namespaces (root only)."""

from __future__ import annotations

import platform
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np

from ..common import codec
from ..common.alfred import load_ontology
from ..common.camera import DEPTH_WIRE_UNIT_M, depth_to_wire, ids_to_wire
from ..common.messages import AgentPose, CameraFrame
from ..controller.policy.exploration import explore
from ..sim.agent import AgentInterface
from ..sim.knowledge import load_split
from ..sim.perception import perception_with
from ..sim.world import World
from ..vision.frames import clean_depth
from ..vision.mapping import MapFeed, SemanticMap
from .reports import Headline, publish

COMMAND = "htnlift bench robot --out docs/robot.md"
EPISODES = 20  # per perception: an evenly spread sample of the held-out floor plans' trajectories
STEPS = 300
HELD_OUT_FLOOR_PLANS = 4  # train floor plans the sample comes from (never valid_seen: choices are made here)
SAMPLED_FRAMES = 200  # frames per perception the compressors are timed on
CUT_SCENE = "pick_and_place_simple-Book-None-SideTable-329/trial_T20190908_050633_745514"  # valid_seen
CUT_INSTRUCTION = "Place book on right bedside table"
CUT_CYCLES = 3


@dataclass
class _Run:
    frames: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # depth, ids as perceived
    depth_unit_m: float = DEPTH_WIRE_UNIT_M  # the sensor's (Observation.depth_unit_m)
    v1_bytes: list[int] = field(default_factory=list)
    v2_bytes: list[int] = field(default_factory=list)
    identical_maps: int = 0
    episodes: int = 0
    differing_cells: int = 0
    cells: int = 0  # every cell of every channel of every episode's grid
    figures: dict[str, list[tuple]] = field(default_factory=lambda: {"float": [], "wire": []})


def _frame(obs, depth, ids, unit: float) -> CameraFrame:
    p = obs.pose
    pose = AgentPose(p.x, p.y, p.z, p.rotation, p.horizon)
    return CameraFrame("robot", "episode", obs.step, pose, depth, ids, dict(obs.classes), 0.0, unit)


class _SideBySide(MapFeed):
    """The exploring feed (as in-process: depth at the bus's precision), which also feeds a map
    with the float depth as perceived (the reference) and one with the frame vision decodes off
    the bus, and counts both schemas' bytes."""

    def __init__(self, semantic_map: SemanticMap, float_map: SemanticMap, wire_map: SemanticMap, run: _Run) -> None:
        super().__init__(semantic_map)
        self.float_map, self.wire_map, self.run = float_map, wire_map, run

    def update(self, obs) -> None:
        super().update(obs)
        if obs.depth is None:
            return
        p = obs.pose
        pose = (p.x, p.y, p.z, p.rotation, p.horizon)
        v1 = codec.encode(_frame(obs, obs.depth.astype(np.float32), obs.instance_ids.astype(np.int32), 1.0), schema=1)
        self.run.v1_bytes.append(len(v1))
        self.float_map.update(clean_depth(codec.decode(v1, CameraFrame).depth), obs.instance_ids, obs.classes, pose)
        unit = self.run.depth_unit_m = obs.depth_unit_m
        v2 = codec.encode(_frame(obs, depth_to_wire(obs.depth, unit), ids_to_wire(obs.instance_ids), unit))
        self.run.v2_bytes.append(len(v2))
        f = codec.decode(v2, CameraFrame)
        self.wire_map.update(clean_depth(f.depth, f.depth_unit_m), f.instance_ids, f.classes, pose)
        self.run.frames.append((obs.depth.copy(), obs.instance_ids.copy()))


def _figures(smap: SemanticMap, ontology, truth: dict[str, list[tuple[float, float]]], wanted: list[str]) -> tuple:
    inventory = smap.objects(ontology.receptacles, ontology.pickupable | ontology.movable_receptacles)
    have = {o.object_class for o in inventory}
    located = all(
        any(np.hypot(o.x - x, o.z - z) <= 0.5 for o in inventory if o.object_class == c for x, z in truth.get(c, []))
        for c in wanted
    )
    return (all(c in have for c in wanted), located, len(inventory))


def _episode(traj, kb, ontology, perception: str, seed: int, run: _Run) -> None:
    from .maps import goal_classes

    world = World(traj, kb)
    sensing = perception_with(perception, "", seed)
    agent = AgentInterface(world, render=True, perception=sensing)
    classes = sorted(ontology.world_classes)
    start = agent.last.pose
    smap, floats, wire = (SemanticMap(classes, (start.x, start.z)) for _ in range(3))
    explore("frontier", agent, _SideBySide(smap, floats, wire, run), STEPS, seed)
    if not np.array_equal(smap.array(), wire.array()):  # in-process and through the bus: one map
        raise AssertionError(f"{traj.path}: the map fed off the bus differs from the in-process map")
    a, b = floats.array(), wire.array()
    run.episodes += 1
    run.identical_maps += bool(np.array_equal(a, b))
    run.differing_cells += int((a != b).sum())
    run.cells += a.size
    truth: dict[str, list[tuple[float, float]]] = {}
    for o in world.state.objects.values():
        truth.setdefault(o.cls, []).append((float(o.pos[0]), float(o.pos[2])))
    wanted = goal_classes(traj)
    run.figures["float"].append(_figures(floats, ontology, truth, wanted))
    run.figures["wire"].append(_figures(wire, ontology, truth, wanted))


def _compressors() -> dict:
    import lz4.frame
    import zstandard

    return {
        "zlib 1": lambda b: zlib.compress(b, 1),
        "zlib 6": lambda b: zlib.compress(b, 6),
        "lz4": lz4.frame.compress,
        "zstd 1": zstandard.ZstdCompressor(level=1).compress,
        "zstd 3": zstandard.ZstdCompressor(level=3).compress,
        "zstd 9": zstandard.ZstdCompressor(level=9).compress,
    }


def _codec_bytes(array: np.ndarray) -> int:
    return len(msgpack.packb(codec._default(array)))  # the array as the codec writes it


def _compressor_rows(frames: list[tuple[np.ndarray, np.ndarray]], unit: float) -> list[tuple[str, float, float]]:
    """(compressor, bytes per frame, ms per frame) on depth_to_wire and ids_to_wire's arrays, as
    they are and with their bytes shuffled, and the codec's own choice (the smaller of the two)."""
    rows = []
    wire = [(depth_to_wire(d, unit), ids_to_wire(i)) for d, i in frames]
    plain = [(d.tobytes(), i.tobytes()) for d, i in wire]
    for name, compress in _compressors().items():
        t0 = time.perf_counter()
        size = sum(len(compress(d)) + len(compress(i)) for d, i in plain)
        ms = (time.perf_counter() - t0) * 1000 / len(wire)
        rows.append((name, size / len(wire), ms))
    zstd1 = _compressors()["zstd 1"]
    t0 = time.perf_counter()
    size = sum(
        len(zstd1(codec._shuffle(d.tobytes(), 2))) + len(zstd1(codec._shuffle(i.tobytes(), i.itemsize)))
        for d, i in wire
    )
    rows.append(("zstd 1, bytes shuffled", size / len(wire), (time.perf_counter() - t0) * 1000 / len(wire)))
    t0 = time.perf_counter()
    size = sum(_codec_bytes(d) + _codec_bytes(i) for d, i in wire)
    rows.append(
        ("the codec: zstd 1, the smaller of the two", size / len(wire), (time.perf_counter() - t0) * 1000 / len(wire))
    )
    return rows


def _sample(trajs: list, n: int) -> list:
    plans = sorted({t.floor_plan for t in trajs})
    step = max(len(plans) // HELD_OUT_FLOOR_PLANS, 1)
    chosen = set(plans[::step][:HELD_OUT_FLOOR_PLANS])
    pool = [t for t in trajs if t.floor_plan in chosen]
    stride = max(len(pool) / n, 1)
    return [pool[int(i * stride)] for i in range(min(n, len(pool)))]


def measure(config, episodes: int = EPISODES, progress: bool = True) -> dict[str, _Run]:
    from tqdm import tqdm

    ontology = load_ontology(config.alfred_path)
    trajs, kb = load_split(config.alfred_path / "json_2.1.0" / "train", config.alfred_path, config.cache_path)
    sample = _sample(trajs, episodes)
    runs = {}
    for perception in ("gt", "noisy"):
        run = runs[perception] = _Run()
        for i, traj in enumerate(tqdm(sample, desc=f"robot frames, {perception}", unit="ep", disable=not progress)):
            _episode(traj, kb, ontology, perception, i, run)
    return runs


def _mean(values: list[int]) -> float:
    return float(np.mean(values)) if values else 0.0


def bench_robot(config, out: Path, episodes: int = EPISODES) -> None:
    t0 = time.perf_counter()
    runs = measure(config, episodes)
    lines = [
        "# The robot on its own host",
        "",
        f"Regenerate with `{COMMAND}` (took {{took}} s on this machine, {platform.processor() or platform.machine()}, "
        f"alone). Episodes: {episodes} per perception, an evenly spread sample of {HELD_OUT_FLOOR_PLANS} train floor "
        f"plans' trajectories, each explored by frontiers for at most {STEPS} actions.",
        "",
        "## Bytes from the robot",
        "",
        "Schema 1 sent each frame's depth as float32 metres and its instance ids as int32, raw. Schema 2 "
        "(`common/codec.py`) sends depth as uint16 in the sensor's unit (`camera.depth_to_wire`; half the depth's "
        "smallest error, `camera.depth_wire_unit`: 1 mm from the simulator's depth camera, 1 cm from the noisy "
        "estimate, whose error is at least 2 cm) and ids as uint16 when they fit (`camera.ids_to_wire`), each array "
        "as one zstd frame, of its bytes as they are or shuffled (every element's high byte, then its low byte), "
        "whichever is smaller, that the receiver bounds by the array's shape and dtype before decompressing.",
        "",
        "| perception | frames | schema 1 bytes / frame | schema 2 bytes / frame | schema 1 MB / episode | "
        "schema 2 MB / episode | fold |",
        "|---|---|---|---|---|---|---|",
    ]
    headline = {}
    for name, run in runs.items():
        v1, v2 = _mean(run.v1_bytes), _mean(run.v2_bytes)
        per_ep = len(run.v1_bytes) / max(run.episodes, 1)
        fold = v1 / v2 if v2 else 0.0
        headline[name] = fold
        lines.append(
            f"| {name} | {len(run.v1_bytes)} | {v1:,.0f} | {v2:,.0f} | {v1 * per_ep / 1e6:.1f} | "
            f"{v2 * per_ep / 1e6:.2f} | {fold:.1f}x |"
        )
    lines += [
        "",
        "Noisy perception's depth carries the modelled estimator's error (sigma 2 cm + 4% of the range, "
        "docs/perception.md) in every pixel: noise is what no lossless coder removes, so its frames shrink far less "
        "than a depth camera's. In millimetres they would carry the noise to a twentieth of its smallest sigma; "
        "in centimetres rounding adds at most 0.5 cm, a 48th of the noise's smallest variance.",
        "",
        f"## The compressor, chosen on these frames ({SAMPLED_FRAMES} per perception)",
        "",
        "| perception | compressor | bytes / frame | ms / frame (compress, depth and ids) |",
        "|---|---|---|---|",
    ]
    for name, run in runs.items():
        frames = run.frames[:: max(len(run.frames) // SAMPLED_FRAMES, 1)][:SAMPLED_FRAMES]
        for comp, size, ms in _compressor_rows(frames, run.depth_unit_m):
            lines.append(f"| {name} | {comp} | {size:,.0f} | {ms:.2f} |")
    lines += [
        "",
        f"The codec uses zstd level {codec.ZSTD_LEVEL}.",
        "",
        "## The map, fed from the wire",
        "",
        "Each episode feeds two maps from the same frames: the in-process float depth, and what vision decodes off "
        "the bus. Grids are compared cell for cell (every class channel, obstacles, explored); the figures are "
        "map-eval's per episode (targets found, targets located), and the instances the map holds at the end.",
        "",
        "| perception | episodes | identical grids | cells differing | targets found (float / wire) | "
        "located (float / wire) | instances (float / wire) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, run in runs.items():
        f, w = run.figures["float"], run.figures["wire"]
        lines.append(
            f"| {name} | {run.episodes} | {run.identical_maps} | "
            f"{run.differing_cells} ({run.differing_cells / max(run.cells, 1):.5%}) | "
            f"{sum(x[0] for x in f)} / {sum(x[0] for x in w)} | {sum(x[1] for x in f)} / {sum(x[1] for x in w)} | "
            f"{sum(x[2] for x in f)} / {sum(x[2] for x in w)} |"
        )
    lines += _two_host_section(config)
    took = round(time.perf_counter() - t0)
    lines = [line.replace("{took}", str(took)) for line in lines]
    fold = f"{headline.get('gt', 0):.0f}x fewer with ground-truth depth, {headline.get('noisy', 0):.1f}x with noisy"
    publish(
        out,
        lines,
        [Headline("robot: bytes sent per frame", fold, f"{episodes} episodes of train floor plans per perception")],
        fold=headline,
    )


DELAYS_MS = (0, 50, 200)
TWO_HOST_EPISODES = 4  # valid_seen episodes per link (measured, nothing chosen on them)


def _two_host_section(config) -> list[str]:
    """Episodes through deploy/two-host.sh's lab: directly, through the delay proxy, and with the
    robot's link cut mid-episode. Root only; without it the section says so."""
    import tempfile

    from .two_host import TwoHostLab, usable

    why = usable()
    head = ["", "## Across two hosts (`deploy/two-host.sh`)", ""]
    if why:
        return [*head, f"Not measured here: {why}. Run `{COMMAND}` as root from a checkout."]
    data = config.alfred_path / "json_2.1.0" / "valid_seen"
    lines = [
        *head,
        "The stack (router, llm, vision, planner) in one network namespace, the robot's controller in another, joined "
        "by veth pairs on a bridge, secured as docs/security.md says (gRPC and the bus over mutual TLS, the router's "
        "generated access control, the stack listening on 198.18.0.1 only). The operator runs "
        f"`htnlift eval --through-stack --limit {TWO_HOST_EPISODES}` on valid_seen from the robot's host. Added delay "
        "goes through `deploy/delay_proxy.py`, a user-space TCP proxy on the stack's second address (the kernel's "
        "netem is absent here): each chunk held half the delay each way; with loss, a chunk held a further 200 ms "
        "(TCP's minimum retransmission timeout) with that probability.",
        "",
        "| link | episodes | succeeded | same outcome, plan and steps as direct | seconds per episode | robot's bytes sent per episode |",
        "|---|---|---|---|---|---|",
    ]
    with (
        tempfile.TemporaryDirectory(prefix="htnlift-two-host-") as tmp,
        TwoHostLab(Path(tmp), config.alfred_path) as lab,
    ):
        direct = None
        for delay, loss in [(d, 0.0) for d in DELAYS_MS] + [(50, 0.01)]:
            lab.through_proxy(delay, loss)
            sent = lab.robot_tx_bytes()
            result = lab.eval_through_robot(data, TWO_HOST_EPISODES, Path(tmp) / f"eval-{delay}-{loss}.json")
            sent = lab.robot_tx_bytes() - sent
            eps = result["episodes_detail"]
            actions = [(e["success"], e["steps"], e["plan"]) for e in eps]  # eval's JSON keeps no actions
            direct = direct if direct is not None else actions
            same = sum(a == b for a, b in zip(actions, direct))
            secs = float(np.mean([e["seconds"] for e in eps])) if eps else 0.0
            label = "direct" if not delay else f"+{delay} ms round trip" + (f", {loss:.0%} loss" if loss else "")
            lines.append(
                f"| {label} | {len(eps)} | {sum(bool(e['success']) for e in eps)} | {same} | {secs:.1f} | "
                f"{sent / max(len(eps), 1) / 1e6:.2f} MB |"
            )
        robot = lab.robot_process()
        lines += ["", *_cut_link(lab, data)]
        lines += [
            "",
            "## The robot's host",
            "",
            "It runs one process, `htnlift serve controller`, configured by environment variables alone (the lab's "
            "`robot.env`: the robot's name, its certificate, the router's endpoint and three service addresses). "
            f"After the episodes above its RSS was {robot['rss_mb']:.0f} MB, with no torch loaded "
            f"({'libtorch mapped' if robot['torch'] else 'no libtorch in its memory map'}). It installs the htnlift "
            "package, whose dependencies still include torch for the stack's services. A real robot replaces the "
            "simulator by implementing `common.contracts.Agent`: `act(action, pixel=None, instance=None)` returning "
            "an `Observation` (pose, z-depth in metres, instance ids and their classes, the action's success and "
            "reason), plus `last`, `steps`, `failures` and the camera's `intrinsics`.",
        ]
    return lines


def _cut_link(lab, data: Path, cycles: int = CUT_CYCLES) -> list[str]:
    import json

    from ..common.rpc import dead_link_s

    robot = lab.robot_config()
    retry_s, keepalive_s = robot.vision.retry_s, robot.call_keepalive_s
    lab.through_proxy(0)
    run = ("run", "--scene", str(data / CUT_SCENE), "--json", CUT_INSTRUCTION)
    lines = [
        f"**The link cut**, {cycles} times two episodes in a row: `ip link set eth0 down` on the robot's host once a "
        "noisy-perception episode has sent 8 kB, the link restored when the episode has reported; after the second, "
        "the next episode (ground truth) at once, nothing restarted. A cut episode's map stays in vision (its reset "
        "cannot reach it) and two are a robot's quota: the controller frees them before its next episode. A report "
        f"is due once the retry budget ({retry_s:g} s, `vision.retry_s`) is spent, counted from the first request the "
        "link left unanswered, whichever calls and services find it dead after it, and the wait for a bus route "
        "to vision's frames (`common.rpc.Link`, the host's outage clock; the robot's log says when that request "
        "began). A request on a connection the cut left "
        f"open fails at most {dead_link_s(keepalive_s):g} s after it began (the robot's `call_keepalive_s` of "
        f"{keepalive_s:g} s: a ping every {keepalive_s:g} s during a call, the connection given up "
        f"{1.5 * keepalive_s:g} s after an unanswered one). Both times are to the report's printing by the "
        "operator's `htnlift run`, which prints it as it arrives and draws its picture after.",
        "",
        "| cut | reported after the cut | after the first unanswered request | its stage and reason | the next episode "
        "| its time (the command's) |",
        "|---|---|---|---|---|---|",
    ]
    for k in range(cycles):
        for j in range(2):
            report, ended, _ = lab.cut_mid_episode((*run[:-1], "--perception", "noisy", CUT_INSTRUCTION))
            outage = "not logged" if lab.last_outage_s is None else f"{lab.last_outage_s:.2f} s"
            if j == 0:
                lines.append(
                    f"| {2 * k + 1} | {ended:.1f} s | {outage} | `{report.get('failure_stage', '?')}`: "
                    f"{str(report.get('reason', ''))[:100]} | (cut again) | |"
                )
        t0 = time.monotonic()
        again = lab.operator(*run)
        second = json.loads(again.stdout[again.stdout.index("{") :]) if "{" in again.stdout else {}
        outcome = "succeeded" if second.get("success") else f"FAILED: {str(second.get('reason', ''))[:80]}"
        lines.append(
            f"| {2 * k + 2} | {ended:.1f} s | {outage} | `{report.get('failure_stage', '?')}`: "
            f"{str(report.get('reason', ''))[:100]} | "
            f"{outcome} | {time.monotonic() - t0:.1f} s |"
        )
    return lines
