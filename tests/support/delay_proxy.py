"""A TCP proxy that delays every byte by a fixed time each way: latency on a link, where the kernel has no
netem qdisc (this machine's: "Specified qdisc kind is unknown"). Order and content are kept; a chunk read
at t is written at t + delay, so throughput is unchanged and only latency is added.

    python -m tests.support.delay_proxy --listen 10.77.5.1:7448 --to 10.77.5.1:7447 --delay-ms 200

Started in a host's namespace by the multihost tests (tests/support/netns.py); it prints `listening` once
it accepts connections and one `connection from` line per connection, and runs until SIGTERM.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import signal
import time

CHUNK = 1 << 16


async def _pump(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, delay_s: float) -> None:
    """Copy reader to writer, each chunk `delay_s` after it was read (a queue keeps their order)."""
    queue: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()

    async def _read() -> None:
        while True:
            data = await reader.read(CHUNK)
            await queue.put((time.monotonic() + delay_s, data))
            if not data:
                return

    async def _write() -> None:
        while True:
            due, data = await queue.get()
            wait = due - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
            if not data:
                with contextlib.suppress(OSError):
                    writer.write_eof()
                return
            writer.write(data)
            await writer.drain()

    reading = asyncio.ensure_future(_read())
    try:
        await _write()
    finally:
        reading.cancel()


async def _serve(listen: tuple[str, int], to: tuple[str, int], delay_s: float) -> None:
    async def _on_client(cr: asyncio.StreamReader, cw: asyncio.StreamWriter) -> None:
        print(f"connection from {cw.get_extra_info('peername')}", flush=True)
        try:
            ur, uw = await asyncio.open_connection(*to)
        except OSError:
            cw.close()
            return
        pumps = [asyncio.ensure_future(_pump(cr, uw, delay_s)), asyncio.ensure_future(_pump(ur, cw, delay_s))]
        try:
            await asyncio.wait(pumps, return_when=asyncio.FIRST_EXCEPTION)
        finally:
            for p in pumps:
                p.cancel()
            for w in (cw, uw):
                w.close()

    server = await asyncio.start_server(_on_client, *listen)
    print("listening", flush=True)
    async with server:
        await server.serve_forever()


def _addr(s: str) -> tuple[str, int]:
    host, _, port = s.rpartition(":")
    return host, int(port)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--listen", required=True, type=_addr, help="HOST:PORT to accept connections on")
    ap.add_argument("--to", required=True, type=_addr, help="HOST:PORT to forward each connection to")
    ap.add_argument("--delay-ms", type=float, default=200.0, help="added to each direction (default 200)")
    args = ap.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: os._exit(0))  # a test's terminate() is a clean stop
    asyncio.run(_serve(args.listen, args.to, args.delay_ms / 1000.0))


if __name__ == "__main__":
    main()
