"""A flooding client of wormd's socket, as a process of its own (bench/safety.py starts two).

    python -m bench._safety_flood SOCKET {status,junk} [--window N]

Connects once and sends requests as fast as the daemon answers them: ``status`` requests, or
junk lines (not JSON, which the daemon answers ``bad_json``), ``--window`` of them in flight at a
time (the daemon answers one connection's lines one at a time, in order, so a window keeps its
reader busy without the client waiting a round trip between two). Runs until SIGTERM, then
prints one JSON object on stdout: ``{"kind", "sent", "replies", "seconds", "error"}``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import sys
import time
from pathlib import Path
from typing import Any

from wormcore.wire import MAX_LINE_BYTES

JUNK = b"this is not JSON {{{ and never will be\n"


async def flood(path: Path, kind: str, window: int) -> dict[str, Any]:
    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
    line = JUNK if kind == "junk" else json.dumps({"cmd": "status"}).encode() + b"\n"
    sent = replies = 0
    error = None
    started = time.monotonic()
    try:
        reader, writer = await asyncio.open_unix_connection(path, limit=MAX_LINE_BYTES)
        await reader.readuntil(b"\n")  # the hello
        print("connected", file=sys.stderr, flush=True)
        while not stop.is_set():
            writer.write(line * window)
            sent += window
            await writer.drain()
            for _ in range(window):
                await reader.readuntil(b"\n")
                replies += 1
        writer.close()
    except (OSError, asyncio.IncompleteReadError, asyncio.LimitOverrunError) as exc:
        error = f"{type(exc).__name__}: {exc}"
    return {
        "kind": kind,
        "sent": sent,
        "replies": replies,
        "seconds": round(time.monotonic() - started, 3),
        "error": error,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0] if __doc__ else None)
    parser.add_argument("socket", type=Path)
    parser.add_argument("kind", choices=("status", "junk"))
    parser.add_argument("--window", type=int, default=8)
    args = parser.parse_args(argv)
    print(json.dumps(asyncio.run(flood(args.socket, args.kind, args.window))), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
