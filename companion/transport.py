"""Byte transports for MAVLink: UDP, TCP and serial, opened from mavutil-style strings.

::

    udpin:0.0.0.0:14540      listen; answer whoever sent the last datagram
    udpout:10.0.0.1:14550    send to that address; hear its answers
    tcp:127.0.0.1:5760       connect to a TCP server (ArduPilot SITL, a MAVLink router)
    tcpin:0.0.0.0:5760       listen for one TCP client at a time (the fake autopilot's side)
    serial:/dev/ttyAMA0:921600
    /dev/ttyACM0:57600       (a bare device path is serial, as in mavutil)

Every transport has the same three coroutines: :meth:`~Transport.recv` (the next chunk of bytes,
datagram or stream read), :meth:`~Transport.send` and :meth:`~Transport.close`. The link
(:mod:`companion.link`) frames the bytes; nothing here knows MAVLink. :func:`pipe` gives two
connected in-memory ends, for tests that need no socket.

A transport that can no longer carry bytes (a TCP peer closed, a serial device unplugged)
raises :class:`~companion.errors.TransportClosed` from ``recv`` and ``send``; reopening is the
caller's choice. Incoming datagrams wait in a bounded queue; what overflows is counted in
``dropped``. UDP can instead hand each wake-up's datagrams to a callback
(:attr:`UdpTransport.sink`), which the link uses to skip the queue and its task switch.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, Literal, Protocol, TypeVar

from companion.errors import LinkError, TransportClosed

__all__ = ["UDP_RECEIVE_BUFFER", "Datagram", "Endpoint", "Transport", "UdpTransport", "open_transport",
           "parse_connection", "pipe"]

T = TypeVar("T")
Kind = Literal["udpin", "udpout", "tcp", "tcpin", "serial"]
_QUEUE = 4096  # datagrams: about 4 s of every stream at 1 kHz in all
_READ = 65536


@dataclass(frozen=True, slots=True)
class Endpoint:
    """A parsed connection string."""

    kind: Kind
    host: str
    port: int  # the baud rate for serial
    text: str

    def __str__(self) -> str:
        return self.text


def parse_connection(text: str) -> Endpoint:
    """The :class:`Endpoint` for a connection string; :class:`LinkError` naming what is wrong."""
    s = text.strip()
    if s.startswith("/dev/") or s.startswith("serial:") or s.startswith("COM"):
        rest = s.removeprefix("serial:")
        dev, sep, baud = rest.rpartition(":")
        if not sep or not dev:
            raise LinkError(f"connection {text!r}: expected serial:DEVICE:BAUD, e.g. "
                            "serial:/dev/ttyAMA0:921600")
        try:
            rate = int(baud)
        except ValueError:
            raise LinkError(f"connection {text!r}: baud {baud!r} is not an integer") from None
        if not 1200 <= rate <= 12_000_000:
            raise LinkError(f"connection {text!r}: baud {rate} outside 1200..12000000")
        return Endpoint("serial", dev, rate, s)
    kind, sep, rest = s.partition(":")
    if not sep or kind not in ("udpin", "udpout", "udp", "tcp", "tcpin"):
        raise LinkError(f"connection {text!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, "
                        "tcp:HOST:PORT, tcpin:HOST:PORT or serial:DEVICE:BAUD")
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host:
        raise LinkError(f"connection {text!r}: expected {kind}:HOST:PORT")
    try:
        port = int(port_text)
    except ValueError:
        raise LinkError(f"connection {text!r}: port {port_text!r} is not an integer") from None
    if not 0 <= port <= 65535 or (port == 0 and kind in ("udpout", "tcp")):
        raise LinkError(f"connection {text!r}: port {port} outside 1..65535")
    if kind == "udp":  # mavutil's "udp:" listens, as udpin does
        kind = "udpin"
    return Endpoint(kind, host.strip("[]"), port, s)  # type: ignore[arg-type]


class Transport(Protocol):
    """What the link needs of a byte carrier."""

    description: str

    @property
    def dropped(self) -> int:
        """Received chunks dropped because the reader fell behind."""
        ...

    async def recv(self) -> bytes:
        """The next bytes that arrived (waits). TransportClosed when it cannot carry any more."""
        ...

    async def send(self, data: bytes) -> None:
        """Send ``data`` (one MAVLink frame, or several). TransportClosed when closed."""
        ...

    async def close(self) -> None:
        """Release the socket or device; ``recv`` then raises TransportClosed."""
        ...


class _Queue(Generic[T]):
    """A bounded queue of received chunks that counts what it drops; closing wakes the reader."""

    def __init__(self, what: str) -> None:
        self._q: asyncio.Queue[T | None] = asyncio.Queue(_QUEUE)
        self._what = what
        self.dropped = 0
        self.closed = False

    def put(self, data: T) -> None:
        if self.closed:
            return
        try:
            self._q.put_nowait(data)
        except asyncio.QueueFull:
            self.dropped += 1

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            with contextlib.suppress(asyncio.QueueFull):
                self._q.put_nowait(None)

    def take_all(self) -> list[T]:
        """Everything waiting, without waiting (the close marker stays)."""
        out: list[T] = []
        while not self._q.empty():
            item = self._q.get_nowait()
            if item is None:
                self._q.put_nowait(None)
                break
            out.append(item)
        return out

    async def get(self) -> T:
        if self.closed and self._q.empty():
            raise TransportClosed(f"{self._what}: closed")
        item = await self._q.get()
        if item is None:
            self._q.put_nowait(None)  # wake any other reader too
            raise TransportClosed(f"{self._what}: closed")
        return item


_DRAIN = 256  # datagrams read per wake-up at most (the loop then serves the others)
UDP_RECEIVE_BUFFER = 1 << 21
"""SO_RCVBUF asked for a UDP socket, bytes: room for a few seconds of telemetry while the
process is held up (start-up, a slow core, a garbage collection), where Linux's default
(net.core.rmem_default, 208 KiB, about a fifth of a second of small datagrams at these rates)
drops them. Linux doubles the value for its bookkeeping and caps it at net.core.rmem_max (also
208 KiB on a stock Raspberry Pi OS: docs/deployment.md raises it); what was granted is
:attr:`UdpTransport.receive_buffer`."""

Datagram = tuple[bytes, Any]
"""(payload, the sender's address)."""


class UdpTransport:
    """``udpin`` (listen, answer the last sender) or ``udpout`` (a fixed peer).

    The socket is read by the event loop directly (``add_reader``): each wake-up reads every
    datagram already waiting, up to :data:`_DRAIN`, so a burst (an autopilot sends its
    streams' messages in the same tick) costs one wake-up, not one each. With a :attr:`sink`
    set, a wake-up's datagrams go to it at once, in the loop's callback, instead of through
    the queue behind :meth:`recv` (the link uses this: no task switch per datagram).
    """

    def __init__(self, endpoint: Endpoint) -> None:
        self.endpoint = endpoint
        self.description = str(endpoint)
        self._queue: _Queue[Datagram] = _Queue(self.description)
        self._sock: socket.socket | None = None
        self.peer: tuple[Any, ...] | None = None
        self.last_from: tuple[Any, ...] | None = None  # where the datagram last received came from
        self.pinned = False
        self.send_errors = 0  # failed sends, and ICMP errors (a peer not listening yet)
        self.unsent = 0  # udpin sends before any peer was heard
        #: called with each wake-up's datagrams, in the event loop, instead of queueing them
        self.sink: Callable[[list[Datagram]], None] | None = None
        self._closed = asyncio.Event()
        self._buf = bytearray(_READ)  # a UDP datagram is at most 65,507 bytes over IPv4
        self._inode: bytes | None = None  # the socket's, for kernel_drops
        self.receive_buffer = 0  # the socket's SO_RCVBUF once open, bytes (see UDP_RECEIVE_BUFFER)
        self._view = memoryview(self._buf)
        self._resume: asyncio.TimerHandle | None = None  # while reads are deferred
        self.wakeups = 0  # read callbacks that found datagrams

    @property
    def dropped(self) -> int:
        return self._queue.dropped

    def kernel_drops(self) -> int | None:
        """Datagrams the kernel has dropped at this socket since it was opened, for want of
        room in its receive buffer (the process read too slowly); None where not known.

        Linux: the ``drops`` column of ``/proc/net/udp`` (``udp6``), matched by the socket's
        inode. A drop is a frame lost *here*, not on the link; the link's sequence numbers count
        it as lost all the same."""
        if self._sock is None or self._inode is None:
            return None
        table = "/proc/net/udp6" if self._sock.family == socket.AF_INET6 else "/proc/net/udp"
        try:
            with open(table, "rb") as f:
                rows = f.read().split(b"\n")[1:]
        except OSError:
            return None
        for row in rows:
            cols = row.split()
            if len(cols) > 10 and cols[9] == self._inode:
                return int(cols[-1])
        return None

    @property
    def local_address(self) -> tuple[str, int]:
        assert self._sock is not None
        addr = self._sock.getsockname()
        return str(addr[0]), int(addr[1])

    async def open(self) -> UdpTransport:
        loop = asyncio.get_running_loop()
        ep = self.endpoint
        try:
            if ep.kind == "udpin":
                infos = await loop.getaddrinfo(ep.host, ep.port, type=socket.SOCK_DGRAM,
                                               flags=socket.AI_PASSIVE)
                family, local = infos[0][0], infos[0][4]
            else:
                infos = await loop.getaddrinfo(ep.host, ep.port, type=socket.SOCK_DGRAM)
                self.peer = infos[0][4]
                family = infos[0][0]
                local = ("::" if family == socket.AF_INET6 else "0.0.0.0", 0)
            sock = socket.socket(family, socket.SOCK_DGRAM)
            try:
                sock.setblocking(False)
                with contextlib.suppress(OSError):  # a platform without it keeps its default
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RECEIVE_BUFFER)
                self.receive_buffer = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
                sock.bind(local)
            except OSError:
                sock.close()
                raise
        except OSError as exc:
            raise LinkError(f"connection {ep}: {exc.strerror or exc}") from exc
        self._sock = sock
        self._inode = str(os.fstat(sock.fileno()).st_ino).encode()
        loop.add_reader(sock.fileno(), self._readable)
        return self

    def _readable(self) -> None:
        sock = self._sock
        if sock is None:
            return
        got: list[Datagram] = []
        buf, view = self._buf, self._view
        for _ in range(_DRAIN):
            try:
                n, addr = sock.recvfrom_into(buf)  # into one buffer: no 64 KiB allocation each
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                # ICMP port unreachable after a send to a peer that is not (yet) listening
                self.send_errors += 1
                continue
            if self.endpoint.kind == "udpin" and not self.pinned:
                self.peer = addr
            got.append((bytes(view[:n]), addr))
        if not got:
            return
        self.wakeups += 1
        if self.sink is not None:
            self.last_from = got[-1][1]
            self.sink(got)
        else:
            for d in got:
                self._queue.put(d)

    def defer_reads(self, until: float) -> None:
        """Leave the socket unread until the loop time ``until`` (the datagrams wait in the
        kernel's buffer), then read it as before. For a caller that knows nothing it needs can
        arrive before then: one wake-up at ``until`` instead of one per datagram."""
        if self._sock is None:
            return
        loop = asyncio.get_running_loop()
        if self._resume is None:
            loop.remove_reader(self._sock.fileno())
        else:
            self._resume.cancel()
        self._resume = loop.call_at(until, self.resume_reads)

    def resume_reads(self) -> None:
        """Read the socket as datagrams come again (at once: what waits is read next)."""
        if self._resume is None:
            return
        self._resume.cancel()
        self._resume = None
        if self._sock is not None:
            asyncio.get_running_loop().add_reader(self._sock.fileno(), self._readable)

    @property
    def deferred(self) -> bool:
        """Whether reads are deferred now (:meth:`defer_reads`)."""
        return self._resume is not None

    def pin(self, addr: tuple[Any, ...]) -> None:
        """``udpin``: send only to ``addr`` from now on (the bound autopilot's address, which
        the link calls this with), not to whoever sent the last datagram."""
        if self.endpoint.kind == "udpin":
            self.peer, self.pinned = addr, True

    async def recv(self) -> bytes:
        data, self.last_from = await self._queue.get()
        return data

    def take_queued(self) -> list[Datagram]:
        """The datagrams waiting behind :meth:`recv` (read before a :attr:`sink` was set)."""
        return self._queue.take_all()

    async def send(self, data: bytes) -> None:
        if self._sock is None or self._queue.closed:
            raise TransportClosed(f"{self.description}: closed")
        if self.peer is None:
            self.unsent += 1
            return
        try:
            self._sock.sendto(data, self.peer)
        except OSError:  # a full send buffer (BlockingIOError) or an ICMP error from before
            self.send_errors += 1

    async def wait_closed(self) -> None:
        """Return once :meth:`close` has been called."""
        await self._closed.wait()

    async def close(self) -> None:
        self._queue.close()
        self._closed.set()
        if self._resume is not None:
            self._resume.cancel()
            self._resume = None
        if self._sock is not None:
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(self._sock.fileno())
            self._sock.close()
            self._sock = None


class StreamTransport:
    """A TCP connection (either end) or anything else that is a reader/writer pair."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, description: str,
                 on_close: Any = None) -> None:
        self._reader, self._writer = reader, writer
        self.description = description
        self.dropped = 0
        self._closed = False
        self._on_close = on_close

    async def recv(self) -> bytes:
        if self._closed:
            raise TransportClosed(f"{self.description}: closed")
        try:
            data = await self._reader.read(_READ)
        except (ConnectionError, OSError) as exc:
            raise TransportClosed(f"{self.description}: {exc}") from exc
        if not data:
            raise TransportClosed(f"{self.description}: the peer closed the connection")
        return data

    async def send(self, data: bytes) -> None:
        if self._closed or self._writer.is_closing():
            raise TransportClosed(f"{self.description}: closed")
        try:
            self._writer.write(data)
            await self._writer.drain()
        except (ConnectionError, OSError) as exc:
            raise TransportClosed(f"{self.description}: {exc}") from exc

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._writer.close()
        with contextlib.suppress(ConnectionError, OSError):
            await self._writer.wait_closed()
        if self._on_close is not None:
            self._on_close()


class TcpServerTransport:
    """``tcpin``: listens, serves one client at a time; bytes sent with no client are dropped."""

    def __init__(self, endpoint: Endpoint) -> None:
        self.endpoint = endpoint
        self.description = str(endpoint)
        self._queue: _Queue[bytes] = _Queue(self.description)
        self._server: asyncio.Server | None = None
        self._writer: asyncio.StreamWriter | None = None
        self.unsent = 0

    @property
    def dropped(self) -> int:
        return self._queue.dropped

    @property
    def local_address(self) -> tuple[str, int]:
        assert self._server is not None
        addr = self._server.sockets[0].getsockname()
        return str(addr[0]), int(addr[1])

    async def open(self) -> TcpServerTransport:
        try:
            self._server = await asyncio.start_server(self._client, self.endpoint.host, self.endpoint.port)
        except OSError as exc:
            raise LinkError(f"connection {self.endpoint}: {exc.strerror or exc}") from exc
        return self

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self._writer is not None:
            self._writer.close()  # a new client replaces the old one
        self._writer = writer
        try:
            while data := await reader.read(_READ):
                self._queue.put(data)
        except (ConnectionError, OSError):
            pass
        finally:
            if self._writer is writer:
                self._writer = None
            writer.close()

    async def recv(self) -> bytes:
        return await self._queue.get()

    async def send(self, data: bytes) -> None:
        if self._queue.closed:
            raise TransportClosed(f"{self.description}: closed")
        w = self._writer
        if w is None or w.is_closing():
            self.unsent += 1
            return
        try:
            w.write(data)
            await w.drain()
        except (ConnectionError, OSError):
            self.unsent += 1

    async def close(self) -> None:
        self._queue.close()
        if self._writer is not None:
            self._writer.close()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()


class SerialTransport:
    """A serial port (a flight controller's TELEM port, a USB CDC device, a pty in tests).

    pyserial configures the port (baud, raw mode); the event loop reads its file descriptor.
    """

    def __init__(self, endpoint: Endpoint) -> None:
        self.endpoint = endpoint
        self.description = str(endpoint)
        self._queue: _Queue[bytes] = _Queue(self.description)
        self._port: Any = None
        self.dropped = 0

    async def open(self) -> SerialTransport:
        import serial  # pyserial: only the serial transport needs it

        try:
            self._port = serial.Serial(self.endpoint.host, self.endpoint.port, timeout=0,
                                       write_timeout=1.0, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkError(f"connection {self.endpoint}: {exc}") from exc
        asyncio.get_running_loop().add_reader(self._port.fileno(), self._readable)
        return self

    def _readable(self) -> None:
        try:
            data = os.read(self._port.fileno(), _READ)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:  # the device went away
            asyncio.get_running_loop().remove_reader(self._port.fileno())
            self._queue.close()
            return
        self._queue.put(data)

    async def recv(self) -> bytes:
        return await self._queue.get()

    async def send(self, data: bytes) -> None:
        if self._port is None or self._queue.closed:
            raise TransportClosed(f"{self.description}: closed")
        try:
            self._port.write(data)
        except Exception as exc:  # pyserial raises SerialTimeoutException / SerialException
            raise TransportClosed(f"{self.description}: {exc}") from exc

    async def close(self) -> None:
        if self._port is None:
            return
        if not self._queue.closed:
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(self._port.fileno())
        self._queue.close()
        self._port.close()


async def open_transport(connection: str | Endpoint) -> Transport:
    """Open the transport a connection string names (raises :class:`LinkError` on failure)."""
    ep = connection if isinstance(connection, Endpoint) else parse_connection(connection)
    if ep.kind in ("udpin", "udpout"):
        return await UdpTransport(ep).open()
    if ep.kind == "tcpin":
        return await TcpServerTransport(ep).open()
    if ep.kind == "serial":
        return await SerialTransport(ep).open()
    try:
        reader, writer = await asyncio.wait_for(asyncio.open_connection(ep.host, ep.port), 5.0)
    except (OSError, TimeoutError) as exc:
        why = "no answer in 5 s" if isinstance(exc, TimeoutError) else (exc.strerror or str(exc))
        raise LinkError(f"connection {ep}: {why}") from exc
    return StreamTransport(reader, writer, str(ep))


class _PipeEnd:
    def __init__(self, name: str) -> None:
        self.description = name
        self._queue: _Queue[bytes] = _Queue(name)
        self.other: _PipeEnd | None = None

    @property
    def dropped(self) -> int:
        return self._queue.dropped

    async def recv(self) -> bytes:
        return await self._queue.get()

    async def send(self, data: bytes) -> None:
        if self._queue.closed:
            raise TransportClosed(f"{self.description}: closed")
        assert self.other is not None
        self.other._queue.put(bytes(data))

    async def close(self) -> None:
        self._queue.close()
        if self.other is not None:
            self.other._queue.close()


def pipe() -> tuple[Transport, Transport]:
    """Two connected in-memory transports: what one sends, the other receives."""
    a, b = _PipeEnd("pipe:a"), _PipeEnd("pipe:b")
    a.other, b.other = b, a
    return a, b
