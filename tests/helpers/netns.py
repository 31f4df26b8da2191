"""A worker "on another host": a process in its own network namespace, its loopback its own.

`unshare --net` (root, or CAP_SYS_ADMIN) gives the worker a network with only a loopback
the API's side cannot reach: a viser port there is nothing at the same port here. The only
way out is one bridge to the API's port, over a Unix socket on the shared filesystem
(filesystem sockets cross network namespaces; TCP and abstract sockets do not):

    here:   python -m tests.helpers.netns outside SOCK PORT      (SOCK -> 127.0.0.1:PORT)
    there:  unshare --net python -m tests.helpers.netns inside SOCK PORT -- CMD...
            (its lo brought up; 127.0.0.1:PORT there -> SOCK; then CMD, SIGTERM passed on)

The database is the data dir's SQLite file, on the same shared filesystem.
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import signal
import socket
import struct
import subprocess
import sys
import threading
from collections.abc import Awaitable
from pathlib import Path

SIOCGIFFLAGS, SIOCSIFFLAGS, IFF_UP = 0x8913, 0x8914, 0x1


def unshare_works() -> str | None:
    """Why `unshare --net` cannot run here, or None when it can."""
    try:
        r = subprocess.run(["unshare", "--net", "true"], capture_output=True, timeout=10)
    except FileNotFoundError:
        return "no unshare (util-linux)"
    return None if r.returncode == 0 else f"unshare --net: {r.stderr.decode().strip()}"


def loopback_up() -> None:
    """`ip link set lo up` without iproute2: a new namespace's lo starts down."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        request = struct.pack("16sh22x", b"lo", 0)
        flags = struct.unpack("16sh22x", fcntl.ioctl(s, SIOCGIFFLAGS, request))[1]
        fcntl.ioctl(s, SIOCSIFFLAGS, struct.pack("16sh22x", b"lo", flags | IFF_UP))


async def _pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    try:
        while data := await reader.read(2**16):
            writer.write(data)
            await writer.drain()
    except OSError:
        pass
    finally:
        with contextlib.suppress(OSError):
            writer.close()


Stream = tuple[asyncio.StreamReader, asyncio.StreamWriter]


async def _join(a: Stream, b_open: Awaitable[Stream]) -> None:
    reader, writer = a
    try:
        other_reader, other_writer = await b_open
    except OSError:
        writer.close()
        return
    await asyncio.gather(_pipe(reader, other_writer), _pipe(other_reader, writer))


async def outside(sock: Path, port: int) -> None:
    async def handle(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        await _join((r, w), asyncio.open_connection("127.0.0.1", port))

    server = await asyncio.start_unix_server(handle, path=str(sock))
    async with server:
        await server.serve_forever()


async def inside(sock: Path, port: int, listening: threading.Event) -> None:
    async def handle(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        await _join((r, w), asyncio.open_unix_connection(str(sock)))

    server = await asyncio.start_server(handle, "127.0.0.1", port)
    listening.set()
    async with server:
        await server.serve_forever()


def run_inside(sock: Path, port: int, cmd: list[str]) -> int:
    loopback_up()
    listening = threading.Event()
    bridge = threading.Thread(target=asyncio.run, args=(inside(sock, port, listening),))
    bridge.daemon = True
    bridge.start()
    if not listening.wait(10):
        return 3
    child = subprocess.Popen(cmd)
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda n, _f: child.send_signal(n))
    return child.wait()


def main(argv: list[str]) -> int:
    where, sock, port = argv[0], Path(argv[1]), int(argv[2])
    if where == "outside":
        asyncio.run(outside(sock, port))
        return 0
    assert where == "inside" and argv[3] == "--", argv
    return run_inside(sock, port, argv[4:])


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
