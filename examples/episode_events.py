"""Follow a robot's episodes on the bus: subscribe to `htnlift/<robot>/episode/event` and print
each event (start, explored, plan, replan, error, end) as it comes.

    python examples/episode_events.py [--connect tcp/127.0.0.1:7447] [--robot robot0] [--episodes 1]

Exits after --episodes episodes have ended (0: run until interrupted)."""

from __future__ import annotations

import argparse
import json
import queue
import sys

import zenoh

from htnlift.common.codec import CodecError, decode
from htnlift.common.messages import EpisodeEvent


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="the Zenoh router's endpoint")
    p.add_argument("--robot", default="robot0", help="whose episodes to follow ('*' for every robot)")
    p.add_argument("--episodes", type=int, default=1, help="stop after this many episodes have ended (0: never)")
    p.add_argument("--timeout", type=float, default=0, help="give up after this many seconds without an event")
    args = p.parse_args()

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    events: queue.Queue[EpisodeEvent] = queue.Queue(maxsize=1000)

    def on_sample(sample: zenoh.Sample) -> None:
        try:
            events.put_nowait(decode(sample.payload.to_bytes(), expect=EpisodeEvent))
        except (CodecError, queue.Full) as exc:  # a peer's bad payload is skipped, not fatal
            print(f"skipped a message on {sample.key_expr}: {exc}", file=sys.stderr)

    ended = 0
    with zenoh.open(conf) as session:
        session.declare_subscriber(f"htnlift/{args.robot}/episode/event", on_sample)
        print(f"following htnlift/{args.robot}/episode/event", flush=True)
        while args.episodes == 0 or ended < args.episodes:
            try:
                e = events.get(timeout=args.timeout or None)
            except queue.Empty:
                print(f"no event for {args.timeout:g} s", file=sys.stderr)
                return 1
            print(f"{e.robot} {e.episode_id} step {e.step:4d} {e.stage}: {e.detail}", flush=True)
            ended += e.stage == "end"
    return 0


if __name__ == "__main__":
    sys.exit(main())
