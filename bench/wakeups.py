"""What one wake-up costs on this machine: the CPU of a process that does nothing but wake
for a datagram, with asyncio (as the live service reads) and with a blocking ``recv``.

    .venv/bin/python bench/wakeups.py [--rates 50,100,250,500] [--seconds 10]

A sender process sends 40-byte UDP datagrams over loopback at each rate, evenly spaced. The
receiver either runs an asyncio loop with the socket registered by ``add_reader`` (the
service's way: ``companion.transport.UdpTransport``) and reads every datagram the callback
finds, or sits in a blocking ``recv``. Its CPU (user + system, ``getrusage``) over the window,
divided by the datagrams, is the cost of one wake-up: the floor under every wake-up the
service makes, whatever it then does. The live service makes about one wake-up per pull for its
deferred read, one to pull, and a few in between (docs/performance.md); each one it avoids
saves this much.
"""

from __future__ import annotations

import argparse
import asyncio
import platform
import resource
import socket
import subprocess
import sys
import time


def send(port: int, hz: float, seconds: float) -> None:
    """The sender (run as a child process): datagrams at ``hz`` for ``seconds``."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t = time.monotonic()
    end = t + seconds
    while t < end:
        s.sendto(b"x" * 40, ("127.0.0.1", port))
        t += 1.0 / hz
        wait = t - time.monotonic()
        if wait > 0:
            time.sleep(wait)


def _sender(port: int, hz: float, seconds: float) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, __file__, "--send", str(port), "--rates", f"{hz:g}",
                             "--seconds", f"{seconds:g}"])


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def with_asyncio(hz: float, seconds: float, settle_s: float = 1.0) -> tuple[int, float]:
    """(datagrams read, CPU seconds) in the window, an asyncio loop reading by add_reader."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    count = [0]

    def readable() -> None:
        while True:
            try:
                sock.recvfrom(2048)
            except BlockingIOError:
                return
            count[0] += 1

    async def main() -> tuple[int, float]:
        loop = asyncio.get_running_loop()
        loop.add_reader(sock.fileno(), readable)
        proc = _sender(sock.getsockname()[1], hz, seconds + 2 * settle_s)
        await asyncio.sleep(settle_s)
        n0, c0 = count[0], _cpu()
        await asyncio.sleep(seconds)
        n, c = count[0] - n0, _cpu() - c0
        loop.remove_reader(sock.fileno())
        proc.wait()
        return n, c

    try:
        return asyncio.run(main())
    finally:
        sock.close()


def with_blocking_recv(hz: float, seconds: float, settle_s: float = 1.0) -> tuple[int, float]:
    """(datagrams read, CPU seconds) in the window, a blocking recv loop."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(1.0)
    proc = _sender(sock.getsockname()[1], hz, seconds + 2 * settle_s)
    try:
        start = time.monotonic()
        while time.monotonic() - start < settle_s:
            sock.recv(2048)
        n, c0, t0 = 0, _cpu(), time.monotonic()
        while time.monotonic() - t0 < seconds:
            sock.recv(2048)
            n += 1
        return n, _cpu() - c0
    finally:
        proc.wait()
        sock.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rates", default="50,100,250,500", help="datagrams per second, comma-separated")
    ap.add_argument("--seconds", type=float, default=10.0, help="window per measurement")
    ap.add_argument("--send", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    rates = [float(r) for r in args.rates.split(",")]
    if args.send is not None:
        send(args.send, rates[0], args.seconds)
        return
    print(f"{platform.processor() or platform.machine()}, Python {platform.python_version()}; "
          f"{args.seconds:g} s windows, loopback UDP, 40-byte datagrams")
    print()
    print("| datagrams/s | asyncio add_reader: % of a core | µs a wake-up "
          "| blocking recv: % | µs a wake-up |")
    print("|---:|---:|---:|---:|---:|")
    for hz in rates:
        row = []
        for way in (with_asyncio, with_blocking_recv):
            n, cpu = way(hz, args.seconds)
            row += [f"{100 * cpu / args.seconds:.2f}", f"{1e6 * cpu / max(n, 1):.0f}"]
        print(f"| {hz:g} | " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
