"""`htnlift bench soak`: many episodes through the running stack (started with `htnlift up`),
with every service's resident memory and open file descriptors sampled as they go: a leak shows
as a slope. Writes docs/soak.md. The episodes cycle through the split's annotations, evenly
spread over task types, each through the controller service's RunEpisode."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from ..common.config import Config
from ..common.pb import controller_pb2_grpc
from ..common.rpc import channel
from ..controller.scoring import remote_episode
from ..sim.knowledge import load_split
from .episodes import episodes_of
from .reports import Headline, publish

COMMAND = "htnlift up && htnlift bench soak --data ../shared/alfred/json_2.1.0/valid_seen --episodes 500"
SECURED_COMMAND = "deploy/soak-tls.sh 500"  # the same, the stack secured as docs/security.md says


def _sample(pid: int) -> tuple[float, int]:
    """(RSS in MB, open file descriptors) of a live process."""
    status = Path(f"/proc/{pid}/status").read_text()
    rss = next(int(line.split()[1]) for line in status.splitlines() if line.startswith("VmRSS:")) / 1024
    return rss, len(os.listdir(f"/proc/{pid}/fd"))


def _service_pids(config: Config) -> dict[str, int]:
    from ..stack.supervisor import STATE_FILE, same_process

    state = json.loads((config.run_path / STATE_FILE).read_text())["children"]
    pids = {n: c["pid"] for n, c in state.items() if n != "router" and same_process(c.get("pid"), c.get("start"))}
    if not pids:
        raise RuntimeError("no running stack found: start it with `htnlift up` (same config) first")
    return pids


def _security(config: Config) -> str:
    """How the soak's calls and the bus were secured, from the configuration it ran with."""
    if not config.tls.enabled:
        grpc_part = "gRPC in plaintext (no identities, so no authorisation policy)"
    else:
        from ..stack.certs import certificate_name

        grpc_part = (
            f"gRPC over mutual TLS, the soak calling as `{certificate_name(config.tls.cert_file)}`, with the "
            f"authorisation policy on (auth.run_episode {config.auth.run_episode}, auth.reset {config.auth.reset}, "
            f"auth.learn {config.auth.learn})"
        )
    if not config.bus.tls_ca_file:
        bus_part = "the bus in plaintext"
    else:
        acl = "its access control generated from fleet" if config.bus.tls_mutual and config.fleet.hosts else "no ACL"
        bus_part = f"the bus over {'mutual ' if config.bus.tls_mutual else ''}TLS with {acl}"
    return f"{grpc_part}; {bus_part}"


def bench_soak(config: Config, data: Path, episodes: int, out: Path, every: int = 25) -> dict:
    from tqdm import tqdm

    pids = _service_pids(config)
    trajs, _kb = load_split(data, config.alfred_path, config.cache_path)
    pool = episodes_of(trajs)
    stub = controller_pb2_grpc.ControllerStub(channel(config.controller.target))
    samples = [{"episode": 0, **{n: _sample(p) for n, p in pids.items()}}]
    done, ok, errors = 0, 0, []
    result: dict = {}
    start = time.perf_counter()
    for k in tqdm(range(episodes), desc="soak", unit="episode"):
        traj, i = pool[(k * 7919) % len(pool)]  # a fixed stride through every annotation
        try:
            report = remote_episode(stub, traj, i, str(data))
            ok += report.success
        except Exception as exc:  # counted and shown: a soak reports what failed, it does not stop
            errors.append(f"{type(exc).__name__}: {str(exc)[:160]}")
        done += 1
        if done % every == 0 or done == episodes:
            samples.append({"episode": done, **{n: _sample(p) for n, p in pids.items()}})
            result = {
                "episodes": done,
                "planned": episodes,
                "successes": ok,
                "errors": errors,
                "seconds": time.perf_counter() - start,
                "pids_unchanged": _service_pids(config) == pids,
                "security": _security(config),
                "samples": samples,
            }
            # after every sample: a stopped soak keeps its figures
            publish(out, render(result, list(pids)).splitlines(), [_headline(result, list(pids))], **result)
    return result


def _headline(r: dict, names: list[str]) -> Headline:
    # growth after the first 50 episodes (models and caches load on first use): a leak's slope
    warm, last = r["samples"][min(2, len(r["samples"]) - 1)], r["samples"][-1]
    growth = max(last[n][0] - warm[n][0] for n in names) if names else 0.0
    return Headline(
        "soak: episodes through the running stack",
        f"{r['episodes']} episodes ({r['successes']} succeeded), {len(r['errors'])} call errors, services "
        + ("never restarted" if r["pids_unchanged"] else "RESTARTED")
        + f"; RSS after the first {warm['episode']} episodes grew {growth:.0f} MB at most",
        "valid_seen's annotations in turn, through `htnlift up`"
        + (" with mutual TLS and the policy on" if "mutual TLS" in r.get("security", "") else ""),
    )


def render(r: dict, names: list[str]) -> str:
    first, last = r["samples"][0], r["samples"][-1]
    warm = r["samples"][min(2, len(r["samples"]) - 1)]  # after the first 50 episodes: caches filled
    lines = [
        "# Soak: episodes through the running stack",
        "",
        f"Regenerate with `{SECURED_COMMAND if 'mutual TLS' in r.get('security', '') else COMMAND}` (took {r['seconds'] / 60:.0f} min on this machine, 2 cores, alone). "
        f"{r['episodes']} of {r['planned']} planned episodes through the controller service; "
        f"{r['successes']} succeeded; "
        f"{len(r['errors'])} ended in an error of the call itself. "
        f"The services were never restarted during the run: {'yes' if r['pids_unchanged'] else 'NO'}.",
        "",
        f"Transport: {r.get('security', 'not recorded')}.",
        "",
        "| service | RSS MB at 0 / after 50 / at the end | file descriptors at 0 / at the end |",
        "| --- | --- | --- |",
    ]
    for n in names:
        lines.append(
            f"| {n} | {first[n][0]:.0f} / {warm[n][0]:.0f} / {last[n][0]:.0f} | {first[n][1]} / {last[n][1]} |"
        )
    lines += ["", "Every sample (RSS MB, file descriptors):", "", "| episodes | " + " | ".join(names) + " |"]
    lines.append("| ---: | " + " | ".join("---" for _ in names) + " |")
    for s in r["samples"]:
        lines.append(f"| {s['episode']} | " + " | ".join(f"{s[n][0]:.0f}, {s[n][1]}" for n in names) + " |")
    if r["errors"]:
        lines += ["", "Errors:", ""] + [f"- {e}" for e in r["errors"][:20]]
    return "\n".join(lines) + "\n"
