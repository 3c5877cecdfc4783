"""The systemd notification protocol: READY, STATUS, WATCHDOG and STOPPING, standard library only.

Under ``Type=notify`` systemd passes the service a socket in ``$NOTIFY_SOCKET``: a path, or an
abstract name when it starts with ``@``. Each notification is one datagram of ``KEY=VALUE``
lines (``READY=1``, ``STATUS=...``). With ``WatchdogSec=`` it also sets ``$WATCHDOG_USEC``
(and ``$WATCHDOG_PID``): a service that stays silent for that long is killed and, with
``Restart=on-failure``, started again. The service pings at half the interval or more often.

Outside systemd (a shell, Docker, the tests) ``$NOTIFY_SOCKET`` is unset and every call is a
no-op. A notification that cannot be sent (the socket vanished, its queue is full) is counted
in :attr:`Notifier.failures`, never raised: telling systemd must not stop the service.

::

    notify = Notifier()
    ...                                   # load the configuration, open the link
    notify.ready("waiting for the autopilot's heartbeat")
    while running:                        # every second, or at least every interval / 2
        notify.watchdog()
    notify.stopping()
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping

__all__ = ["Notifier"]


class Notifier:
    """Notifications to the service manager; constructed from an environment (default ``os.environ``)."""

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        environ = os.environ if env is None else env
        text = environ.get("NOTIFY_SOCKET", "")
        # vsock: addresses (systemd ≥ 254, for virtual machines) are not supported: disabled
        self._address: str | None = None
        if text.startswith("@"):
            self._address = "\0" + text[1:]
        elif text.startswith("/"):
            self._address = text
        self._watchdog_s = _watchdog_interval(environ, os.getpid()) if self._address else None
        self._sock: socket.socket | None = None
        self.sent = 0
        """Notifications delivered to the socket."""
        self.failures = 0
        """Notifications that could not be sent."""
        self.last_error: str | None = None
        """Why the latest failure happened (``None`` before any)."""

    @property
    def enabled(self) -> bool:
        """True when a notification socket was given: the service runs under ``Type=notify``."""
        return self._address is not None

    @property
    def watchdog_interval_s(self) -> float | None:
        """The watchdog interval in seconds, or ``None`` when there is no watchdog for this process.

        ``None`` too when notifications are disabled, or when ``$WATCHDOG_PID`` names another
        process. Ping with :meth:`watchdog` at least every half of it.
        """
        return self._watchdog_s

    def ready(self, status: str = "") -> bool:
        """Startup is finished (``READY=1``), with an optional status line."""
        return self._send("READY=1" + (f"\nSTATUS={_one_line(status)}" if status else ""))

    def status(self, text: str) -> bool:
        """A one-line status that ``systemctl status`` shows (newlines become spaces)."""
        return self._send(f"STATUS={_one_line(text)}")

    def watchdog(self) -> bool:
        """Keep-alive for the watchdog (``WATCHDOG=1``)."""
        return self._send("WATCHDOG=1")

    def stopping(self, status: str = "") -> bool:
        """Shutdown has begun (``STOPPING=1``)."""
        return self._send("STOPPING=1" + (f"\nSTATUS={_one_line(status)}" if status else ""))

    def close(self) -> None:
        """Close the socket; a later notification opens a new one."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _send(self, message: str) -> bool:
        """True when the datagram was delivered; False when disabled or on failure (counted)."""
        if self._address is None:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                self._sock.setblocking(False)  # a full queue is a failure, never a stall
            self._sock.sendto(message.encode("utf-8", "replace"), self._address)
        except OSError as exc:
            self.failures += 1
            self.last_error = f"{type(exc).__name__}: {exc.strerror or exc}"
            return False
        self.sent += 1
        return True


def _one_line(text: str) -> str:
    return " ".join(text.splitlines())


def _watchdog_interval(env: Mapping[str, str], pid: int) -> float | None:
    """``$WATCHDOG_USEC`` in seconds, if it is meant for ``pid`` (as ``sd_watchdog_enabled``)."""
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    if usec <= 0:
        return None
    owner = env.get("WATCHDOG_PID", "")
    if owner:
        try:
            if int(owner) != pid:
                return None
        except ValueError:
            return None
    return usec / 1e6
