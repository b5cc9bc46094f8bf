"""A user-space delay-and-loss proxy for TCP (the kernel's netem is absent here): each port it
listens on forwards to the same port of the target host, every chunk held `--delay-ms / 2` in
each direction, so a round trip gains `--delay-ms`. With `--loss P`, a chunk is held a further
`--rto-ms` (TCP's minimum retransmission timeout, 200 ms) with probability P, and the chunks
behind it wait: what a lost segment costs a TCP stream. Bounded: at most `--max-connections`
connections, and a direction stops reading while `--max-buffer` bytes wait in it.

    python deploy/delay_proxy.py --listen 198.18.0.11 --target 198.18.0.1 --ports 7447,50051 \\
        --delay-ms 50 [--loss 0.01]

Standard library only: it runs where the stack's venv does not."""

from __future__ import annotations

import argparse
import asyncio
import random
import signal
import sys
import time

CHUNK = 64 * 1024


class Link:
    def __init__(self, delay_s: float, loss: float, rto_s: float, max_buffer: int, seed: int) -> None:
        self.delay_s, self.loss, self.rto_s, self.max_buffer = delay_s, loss, rto_s, max_buffer
        self.rng = random.Random(seed)

    async def pipe(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """Copy reader to writer, each chunk released delay_s after it arrived (in order)."""
        queue: asyncio.Queue[tuple[float, bytes] | None] = asyncio.Queue()
        room = asyncio.Semaphore(max(self.max_buffer // CHUNK, 1))

        async def release() -> None:
            while (item := await queue.get()) is not None:
                due, data = item
                await asyncio.sleep(max(due - time.monotonic(), 0.0))
                writer.write(data)
                await writer.drain()
                room.release()
            writer.write_eof() if writer.can_write_eof() else None

        sender = asyncio.create_task(release())
        held_until = 0.0
        try:
            while data := await reader.read(CHUNK):
                await room.acquire()
                due = time.monotonic() + self.delay_s
                if self.loss and self.rng.random() < self.loss:
                    due += self.rto_s
                held_until = max(held_until, due)  # a stream delivers in order: nothing overtakes a held chunk
                await queue.put((held_until, data))
            await queue.put(None)
            await sender
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            sender.cancel()
            writer.close()


async def serve(args) -> None:
    link = Link(args.delay_ms / 2000, args.loss, args.rto_ms / 1000, args.max_buffer, args.seed)
    slots = asyncio.Semaphore(args.max_connections)

    def handler(port: int):
        async def on_connect(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            if slots.locked():
                writer.close()  # over the bound: refused, not queued
                return
            async with slots:
                try:
                    up_r, up_w = await asyncio.wait_for(asyncio.open_connection(args.target, port), 10)
                except (TimeoutError, OSError):
                    writer.close()
                    return
                await asyncio.gather(link.pipe(reader, up_w), link.pipe(up_r, writer))

        return on_connect

    servers = [await asyncio.start_server(handler(p), args.listen, p) for p in args.ports]
    print(
        f"delay_proxy: {args.listen} -> {args.target}, ports {args.ports}, +{args.delay_ms} ms RTT, loss {args.loss}",
        flush=True,
    )
    stop = asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        asyncio.get_running_loop().add_signal_handler(sig, stop.set)
    await stop.wait()
    for s in servers:
        s.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--listen", required=True, help="the address to listen on")
    ap.add_argument("--target", required=True, help="the address forwarded to (same ports)")
    ap.add_argument("--ports", required=True, help="comma-separated ports")
    ap.add_argument("--delay-ms", type=float, default=50.0, help="added round-trip time (default 50)")
    ap.add_argument("--loss", type=float, default=0.0, help="share of chunks held a retransmission timeout more")
    ap.add_argument("--rto-ms", type=float, default=200.0, help="what a lost chunk costs (default 200)")
    ap.add_argument("--max-connections", type=int, default=256)
    ap.add_argument("--max-buffer", type=int, default=8 * 1024 * 1024, help="bytes waiting per direction")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    try:
        args.ports = [int(p) for p in args.ports.split(",")]
    except ValueError:
        ap.error("--ports: comma-separated numbers")
    if not all(0 < p < 65536 for p in args.ports) or not 0 <= args.delay_ms <= 10_000 or not 0 <= args.loss < 1:
        ap.error("ports 1-65535, --delay-ms 0-10000, --loss in [0, 1)")
    asyncio.run(serve(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
