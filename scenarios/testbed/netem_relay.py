"""A userspace TCP relay that adds one-way delay, jitter and loss stalls to the links it carries.

This machine's kernel has no `netem` qdisc, so the network-namespace harness (scenarios.testbed.netns) rate-limits
with `tbf` on the veths and routes every dialled zenoh link through this relay for the rest.  One process
serves every link of a topology: it listens on one address per link (`listen`) and forwards each accepted
connection to the link's `target`, byte for byte (TLS stays end to end: the relay sees ciphertext only).

Per direction of each connection, every chunk read (at most CHUNK_BYTES) is released to the other side at

    release = max(previous release, arrival + delay + U(0, jitter)) [+ LOSS_STALL_S with probability p_chunk]

so bytes keep their order (a TCP stream cannot reorder; what netem's reordering would cost TCP is not
modelled), jitter only ever adds delay, and a "lost" chunk holds back everything behind it, as a
retransmission does (head-of-line blocking).  Loss cannot be emulated on a TCP stream (the relay's own
sockets never lose a byte): it is approximated as a retransmission stall.  A chunk of n bytes counts as
ceil(n / MSS_BYTES) segments, each lost with probability `loss`, so p_chunk = 1 - (1 - loss)^segments, and
a lost chunk waits LOSS_STALL_S more (Linux's minimum retransmission timeout).  That overstates what a
loss costs a bulk transfer repaired by fast retransmit (about one round trip) and fits a lost last segment
of a burst (a tail loss, repaired by a probe or the timeout), which is what MPC rounds mostly send.

The profile can be changed while running: one JSON object per line on stdin, {"delay_ms": .., "jitter_ms":
.., "loss": ..}; it applies to chunks read from then on.  The relay prints `relay ready` on stdout once every
listener is bound and `profile <json>` after each change.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import random
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

CHUNK_BYTES = 65536
"""Largest read per chunk: asyncio's default stream buffer limit (asyncio.streams._DEFAULT_LIMIT)."""
MSS_BYTES = 1448
"""TCP payload per segment on a 1500-byte Ethernet MTU with timestamps: 1500 - 20 (IP) - 20 (TCP) - 12 (options)."""
LOSS_STALL_S = 0.2
"""What one lost segment costs here: Linux's minimum RTO, TCP_RTO_MIN = HZ/5 = 200 ms (include/net/tcp.h)."""
MAX_QUEUED_BYTES = 8 << 20
"""Bytes a direction may hold in flight before the relay stops reading from the sender (TCP back-pressure
then reaches the sender); 8 MiB is above 100 Mbit/s x 0.5 s, more than any profile's delay keeps in flight."""


@dataclass
class Shape:
    """The delay part of a network profile (the rate is the veths' tbf, see scenarios.testbed.netns)."""

    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = 0.0

    def check(self) -> Shape:
        if self.delay_ms < 0 or self.jitter_ms < 0 or not 0 <= self.loss < 1:
            raise ValueError(f"bad relay profile {self}: delay and jitter must be >= 0, loss in [0, 1)")
        return self


class Direction:
    """One direction of one relayed connection: the release-time rule of the module docstring."""

    def __init__(self, shape: list[Shape], rng: random.Random) -> None:
        self._shape = shape  # a one-element list, shared by every direction so that a change applies to all
        self._rng = rng
        self._last = 0.0
        self.stalls = 0

    def release_at(self, now: float, nbytes: int) -> float:
        s = self._shape[0]
        t = max(self._last, now + (s.delay_ms + self._rng.uniform(0.0, s.jitter_ms)) / 1e3)
        if s.loss > 0:
            p_chunk = 1.0 - (1.0 - s.loss) ** math.ceil(nbytes / MSS_BYTES)
            if self._rng.random() < p_chunk:
                t += LOSS_STALL_S
                self.stalls += 1
        self._last = t
        return t


async def _pump(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, direction: Direction) -> None:
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue[tuple[float, bytes] | None] = asyncio.Queue()
    queued = 0
    room = asyncio.Event()
    room.set()

    async def read() -> None:
        nonlocal queued
        try:
            while True:
                await room.wait()
                data = await reader.read(CHUNK_BYTES)
                if not data:
                    break
                queue.put_nowait((direction.release_at(loop.time(), len(data)), data))
                queued += len(data)
                if queued > MAX_QUEUED_BYTES:
                    room.clear()
        except (ConnectionError, OSError):
            pass
        finally:
            queue.put_nowait(None)

    async def write() -> None:
        nonlocal queued
        while True:
            item = await queue.get()
            if item is None:
                with contextlib.suppress(OSError, RuntimeError):
                    if writer.can_write_eof():
                        writer.write_eof()
                return
            release, data = item
            wait = release - loop.time()
            if wait > 0:
                await asyncio.sleep(wait)
            writer.write(data)
            await writer.drain()
            queued -= len(data)
            if queued <= MAX_QUEUED_BYTES:
                room.set()

    reading = asyncio.create_task(read())
    try:
        await write()
    except (ConnectionError, OSError):
        pass
    finally:
        reading.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await reading


class Relay:
    def __init__(self, links: list[dict], shape: Shape, seed: int) -> None:
        self.links = links
        self.shape = [shape.check()]
        self.rng = random.Random(seed)
        self.servers: list[asyncio.Server] = []
        self._live: set[asyncio.Task] = set()

    async def _serve(self, link: dict, down_r: asyncio.StreamReader, down_w: asyncio.StreamWriter) -> None:
        # asyncio keeps only weak references to tasks; once the accepted socket closes nothing else holds
        # this one, and a half-open connection's pumps would be garbage-collected mid-flight.
        task = asyncio.current_task()
        self._live.add(task)
        host, port = link["target"]
        try:
            up_r, up_w = await asyncio.open_connection(host, port)
        except OSError:
            down_w.close()
            self._live.discard(task)
            return
        try:
            await asyncio.gather(_pump(down_r, up_w, Direction(self.shape, self.rng)),
                                 _pump(up_r, down_w, Direction(self.shape, self.rng)))
        finally:
            for w in (up_w, down_w):
                w.close()
                with contextlib.suppress(Exception):
                    await w.wait_closed()
            self._live.discard(task)

    async def start(self) -> None:
        for link in self.links:
            host, port = link["listen"]
            server = await asyncio.start_server(lambda r, w, link=link: self._serve(link, r, w), host, port,
                                                reuse_address=True)
            self.servers.append(server)

    async def control(self) -> None:
        """Profile changes from stdin, one JSON object per line; EOF stops the relay."""
        loop = asyncio.get_running_loop()
        reader = asyncio.StreamReader()
        await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(reader), sys.stdin)
        while line := await reader.readline():
            if not line.strip():
                continue
            try:
                self.shape[0] = Shape(**json.loads(line)).check()
            except (ValueError, TypeError) as exc:
                print(f"error {exc}", flush=True)
                continue
            print(f"profile {json.dumps(asdict(self.shape[0]))}", flush=True)


async def _main(config: dict) -> None:
    relay = Relay(config["links"], Shape(**config.get("shape", {})), int(config.get("seed", 0)))
    await relay.start()
    print("relay ready", flush=True)
    await relay.control()
    # stdin closed: the harness is tearing down.  Exit at once rather than unwind every open connection
    # (the relay holds no state worth closing cleanly, and the parties' links are going anyway).
    sys.stdout.flush()
    os._exit(0)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", type=Path, help="JSON: {links: [{name, listen: [host, port], target: [host, port]}], "
                    "shape: {delay_ms, jitter_ms, loss}, seed}")
    args = ap.parse_args(argv)
    asyncio.run(_main(json.loads(args.config.read_text())))


if __name__ == "__main__":
    main()
