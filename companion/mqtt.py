"""MQTT: the event stream, a retained state, health with a last will, and the command topic.

Topics, for a vehicle named ``<v>`` (one MQTT topic level: not empty, no ``+ # /``)::

    handover/<v>/events    every event-log record, as written (JSON, QoS 1, not retained)
    handover/<v>/state     the service's latest state (JSON, QoS 1, retained; latest wins)
    handover/<v>/health    {"vehicle": <v>, "online": true, ...the service's health}  (JSON, QoS 1,
                           retained; latest wins). The broker publishes the last will
                           {"vehicle": <v>, "online": false, "reason": "connection lost"} when the
                           connection dies without a goodbye; a clean stop publishes
                           {"vehicle": <v>, "online": false, "reason": "stopped"}.
    handover/<v>/command   "enable" or "disable" (plain text, any case, surrounding blanks
                           ignored), only subscribed when ``MqttConfig.commands`` is set.
                           Other payloads, and retained messages (a command is an act at one
                           moment, not a setting to replay at every reconnection), are ignored
                           and counted in ``MqttPublisher.rejected``.

Health is retained because the last will is: a subscriber that arrives late must find
``"online": true`` while the service runs, not a stale will.

:class:`MqttPublisher` never blocks its callers and never raises out of :meth:`~MqttPublisher.run`
for a broker problem: the broker may be absent, refuse the credentials or go away; the service
keeps protecting the payload and the publisher keeps trying (backoff 1, 2, 4 ... 30 s).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import os
import ssl
from collections import deque
from collections.abc import AsyncIterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlsplit

import aiomqtt

from companion.errors import ConfigError
from companion.events import to_json

__all__ = ["COMMANDS", "MqttConfig", "MqttPublisher", "check_vehicle", "topic"]

log = logging.getLogger(__name__)

COMMANDS = ("enable", "disable")
"""The payloads the command topic accepts."""

COMMAND_QUEUE = 16


def check_vehicle(vehicle: str) -> str:
    """Return ``vehicle`` if it is usable as one MQTT topic level, else raise ConfigError."""
    if not isinstance(vehicle, str) or not vehicle:
        raise ConfigError(f"MQTT vehicle name must be a non-empty string, got {vehicle!r}")
    bad = sorted({ch for ch in vehicle if ch in "+#/" or ord(ch) < 0x20 or ord(ch) == 0x7F})
    if bad:
        raise ConfigError(
            f"MQTT vehicle name {vehicle!r} is not one topic level: it contains {''.join(bad)!r} "
            "(not allowed: + # / and control characters)"
        )
    if len(vehicle.encode()) > 256:
        raise ConfigError(f"MQTT vehicle name {vehicle[:20]!r}...: longer than 256 bytes")
    return vehicle


def topic(vehicle: str, name: str) -> str:
    """The topic ``handover/<vehicle>/<name>``."""
    return f"handover/{check_vehicle(vehicle)}/{name}"


@dataclass(frozen=True, slots=True, kw_only=True)
class MqttConfig:
    """Where and how to connect; validated at construction (ConfigError says what is wrong).

    ``tls`` turns TLS on: the broker's certificate is checked against ``ca_file`` (or the
    system's authorities) and its name against ``host`` unless ``tls_insecure`` (which skips
    only the name check). ``cert_file``/``key_file`` are a client certificate. ``commands``
    subscribes to the command topic. ``reconnect_min_s``/``reconnect_max_s`` bound the backoff;
    ``timeout_s`` bounds each broker round trip; ``queue_size`` bounds the waiting events.
    """

    host: str
    vehicle: str
    port: int = 1883
    username: str | None = None
    password: str | None = dataclasses.field(default=None, repr=False)
    tls: bool = False
    ca_file: Path | None = None
    cert_file: Path | None = None
    key_file: Path | None = None
    tls_insecure: bool = False
    commands: bool = False
    client_id: str | None = None
    keepalive_s: int = 30
    timeout_s: float = 10.0
    queue_size: int = 1000
    reconnect_min_s: float = 1.0
    reconnect_max_s: float = 30.0

    def __post_init__(self) -> None:
        check_vehicle(self.vehicle)
        if not isinstance(self.host, str) or not self.host or any(ch.isspace() for ch in self.host):
            raise ConfigError(f"MQTT host {self.host!r}: expected a host name or address")
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 1 <= self.port <= 65535:
            raise ConfigError(f"MQTT port {self.port!r}: expected an integer from 1 to 65535")
        if self.password is not None and self.username is None:
            raise ConfigError("MQTT password given without a username")
        if self.username is not None and not self.username:
            raise ConfigError("MQTT username is empty")
        for name in ("ca_file", "cert_file", "key_file"):
            value = getattr(self, name)
            if value is None:
                continue
            path = Path(value)
            object.__setattr__(self, name, path)
            if not self.tls:
                raise ConfigError(f"MQTT {name} {path} given but TLS is off (use mqtts:// or tls=True)")
            if not path.is_file():
                raise ConfigError(f"MQTT {name} {path}: no such file")
            if not os.access(path, os.R_OK):
                raise ConfigError(f"MQTT {name} {path}: not readable")
        if self.key_file is not None and self.cert_file is None:
            raise ConfigError("MQTT key_file given without cert_file")
        if self.tls_insecure and not self.tls:
            raise ConfigError("MQTT tls_insecure given but TLS is off")
        if self.client_id is not None and not self.client_id:
            raise ConfigError("MQTT client_id is empty")
        if (
            isinstance(self.keepalive_s, bool)
            or not isinstance(self.keepalive_s, int)
            or not (5 <= self.keepalive_s <= 65535)
        ):
            raise ConfigError(f"MQTT keepalive_s {self.keepalive_s!r}: expected an integer from 5 to 65535")
        if not _positive(self.timeout_s):
            raise ConfigError(f"MQTT timeout_s {self.timeout_s!r}: expected a positive number of seconds")
        if isinstance(self.queue_size, bool) or not isinstance(self.queue_size, int) or self.queue_size < 1:
            raise ConfigError(f"MQTT queue_size {self.queue_size!r}: expected a positive integer")
        if not _positive(self.reconnect_min_s) or not _positive(self.reconnect_max_s):
            raise ConfigError("MQTT reconnect_min_s and reconnect_max_s must be positive numbers of seconds")
        if self.reconnect_max_s < self.reconnect_min_s:
            raise ConfigError(
                f"MQTT reconnect_max_s {self.reconnect_max_s} is less than "
                f"reconnect_min_s {self.reconnect_min_s}"
            )

    @classmethod
    def from_url(cls, url: str, *, vehicle: str, **options: Any) -> MqttConfig:
        """Build a config from ``mqtt://[user[:password]@]host[:1883]`` or ``mqtts://...[:8883]``.

        ``options`` are the other fields (``commands=True``, ``ca_file=...``), plus two other
        sources for the password, which a URL on a command line would show in ``ps``:
        ``password_file`` (a file whose first line is the password) and ``password_env`` (the
        name of an environment variable). At most one password source may be given.
        """
        parts = urlsplit(url)
        scheme = parts.scheme.lower()
        if scheme not in ("mqtt", "mqtts"):
            raise ConfigError(f"MQTT URL {_redact(url)!r}: scheme must be mqtt:// or mqtts://")
        if parts.path not in ("", "/") or parts.query or parts.fragment:
            raise ConfigError(f"MQTT URL {_redact(url)!r}: expected no path, query or fragment")
        try:
            port = parts.port
        except ValueError as exc:
            raise ConfigError(f"MQTT URL {_redact(url)!r}: port out of range 1-65535 ({exc})") from None
        if not parts.hostname:
            raise ConfigError(f"MQTT URL {_redact(url)!r}: no host")
        for fixed in ("host", "port", "tls", "vehicle"):
            if fixed in options:
                raise ConfigError(f"MQTT option {fixed!r} comes from the URL (or the vehicle argument)")
        known = {field.name for field in dataclasses.fields(cls)} | {"password_file", "password_env"}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ConfigError(f"MQTT options not understood: {', '.join(unknown)}")
        if parts.username is not None and "username" in options:
            raise ConfigError("MQTT username given twice (in the URL and as an option)")
        username = unquote(parts.username) if parts.username is not None else options.pop("username", None)
        sources = {
            "URL": unquote(parts.password) if parts.password is not None else None,
            "password": options.pop("password", None),
            "password_file": options.pop("password_file", None),
            "password_env": options.pop("password_env", None),
        }
        given = [name for name, value in sources.items() if value is not None]
        if len(given) > 1:
            raise ConfigError(f"MQTT password given more than once: {', '.join(given)}")
        password = sources["URL"] or sources["password"]
        if sources["password_file"] is not None:
            password = _read_password_file(Path(sources["password_file"]))
        if sources["password_env"] is not None:
            name = str(sources["password_env"])
            if name not in os.environ:
                raise ConfigError(f"MQTT password_env: environment variable {name} is not set")
            password = os.environ[name]
        tls = scheme == "mqtts"
        return cls(
            host=parts.hostname,
            port=port if port is not None else (8883 if tls else 1883),
            vehicle=vehicle,
            username=username,
            password=password,
            tls=tls,
            **options,
        )

    @property
    def events_topic(self) -> str:
        """``handover/<vehicle>/events``."""
        return topic(self.vehicle, "events")

    @property
    def state_topic(self) -> str:
        """``handover/<vehicle>/state``."""
        return topic(self.vehicle, "state")

    @property
    def health_topic(self) -> str:
        """``handover/<vehicle>/health``."""
        return topic(self.vehicle, "health")

    @property
    def command_topic(self) -> str:
        """``handover/<vehicle>/command``."""
        return topic(self.vehicle, "command")


def _positive(value: object) -> bool:
    return (
        isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value) and value > 0
    )


def _redact(url: str) -> str:
    parts = urlsplit(url)
    if parts.password is None:
        return url
    netloc = parts.netloc.replace(f":{parts.password}@", ":***@", 1)
    return parts._replace(netloc=netloc).geturl()


def _read_password_file(path: Path) -> str:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"MQTT password_file {path}: {getattr(exc, 'strerror', None) or exc}") from None
    lines = text.splitlines()
    if not lines or not lines[0]:
        raise ConfigError(f"MQTT password_file {path}: empty first line")
    return lines[0]


def _leaf(exc: BaseException) -> BaseException:
    while isinstance(exc, BaseExceptionGroup) and exc.exceptions:
        exc = exc.exceptions[0]
    return exc


def _describe(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    cause = exc.__cause__ or exc.__context__
    if isinstance(exc, aiomqtt.MqttError) and cause is not None and str(cause) and str(cause) not in text:
        text = f"{text}: {cause}"
    return text


class MqttPublisher:
    """Publishes events, the retained state and health to one broker; receives commands.

    ``publish_event``, ``publish_state`` and ``publish_health`` only queue (call them from the
    event loop's thread; they never block); :meth:`run` does the network. Counters:
    ``published`` (messages the broker acknowledged), ``dropped`` (events pushed out of the full
    queue, oldest first), ``rejected`` (command-topic messages ignored), ``commands_dropped``
    (commands pushed out of the full ``commands`` queue, oldest first), ``attempts`` (connection
    attempts finished, made or failed), ``connects`` (connections made);
    ``connected`` and ``last_error`` (the last connection problem; it stays after reconnecting).
    """

    def __init__(self, config: MqttConfig) -> None:
        self.config = config
        self.commands: asyncio.Queue[str] = asyncio.Queue(maxsize=COMMAND_QUEUE)
        """``"enable"`` / ``"disable"`` as received on the command topic, oldest first."""
        self.connected = False
        self.dropped = 0
        self.published = 0
        self.rejected = 0
        self.commands_dropped = 0
        self.connects = 0
        self.attempts = 0
        self.last_error: str | None = None
        self._events: deque[bytes] = deque()
        self._inflight: bytes | None = None
        self._state: bytes | None = None
        self._state_version = 0
        self._state_sent = 0
        self._health = self._health_payload({})
        self._health_version = 1
        self._health_sent = 0
        self._wake = asyncio.Event()

    # -- the callers' side -------------------------------------------------------------------

    def publish_event(self, record: Mapping[str, Any]) -> None:
        """Queue one event record for ``handover/<vehicle>/events``."""
        if len(self._events) >= self.config.queue_size:
            self._events.popleft()
            self.dropped += 1
        self._events.append(to_json(record).encode())
        self._wake.set()

    def publish_state(self, state: Mapping[str, Any]) -> None:
        """Set the retained ``handover/<vehicle>/state``; only the latest is sent, and it is sent
        again after every reconnection."""
        self._state = to_json(state).encode()
        self._state_version += 1
        self._wake.set()

    def publish_health(self, health: Mapping[str, Any]) -> None:
        """Set the retained ``handover/<vehicle>/health`` (``"vehicle"`` and ``"online": true``
        are added); only the latest is sent, and again after every reconnection."""
        self._health = self._health_payload(health)
        self._health_version += 1
        self._wake.set()

    def counters(self) -> dict[str, Any]:
        """The publisher's figures, for the service's health report."""
        return {
            "connected": self.connected,
            "published": self.published,
            "queued": len(self._events) + (self._inflight is not None),
            "dropped": self.dropped,
            "rejected": self.rejected,
            "commands_dropped": self.commands_dropped,
            "connects": self.connects,
            "attempts": self.attempts,
            "last_error": self.last_error,
        }

    # -- the network side --------------------------------------------------------------------

    async def run(self) -> None:
        """Connect, publish and receive until cancelled; reconnect with backoff on any loss.

        Broker problems (absent, refused credentials, TLS failures, lost connections) never
        raise out of here: they are kept in ``last_error`` and tried again.
        """
        delay = self.config.reconnect_min_s
        while True:
            connects = self.connects
            try:
                await self._session()
            except Exception as exc:  # the publisher must never take the service down with it
                cause = _leaf(exc)
                error = _describe(cause)
                if not isinstance(cause, aiomqtt.MqttError | OSError):
                    log.error("MQTT publisher: unexpected %s", error, exc_info=exc)
                elif error != self.last_error:
                    log.warning("MQTT %s:%d: %s", self.config.host, self.config.port, error)
                self.last_error = error
            finally:
                self.connected = False
            if self.connects != connects:
                delay = self.config.reconnect_min_s
            await asyncio.sleep(delay)
            delay = min(delay * 2, self.config.reconnect_max_s)

    def _client(self) -> aiomqtt.Client:
        config = self.config
        tls_params = None
        if config.tls:
            tls_params = aiomqtt.TLSParameters(
                ca_certs=str(config.ca_file) if config.ca_file else None,
                certfile=str(config.cert_file) if config.cert_file else None,
                keyfile=str(config.key_file) if config.key_file else None,
                cert_reqs=ssl.CERT_REQUIRED,
            )
        return aiomqtt.Client(
            config.host,
            config.port,
            username=config.username,
            password=config.password,
            identifier=config.client_id or f"handover-companion-{config.vehicle}",
            will=aiomqtt.Will(config.health_topic, self._offline("connection lost"), qos=1, retain=True),
            keepalive=config.keepalive_s,
            timeout=config.timeout_s,
            tls_params=tls_params,
            tls_insecure=config.tls_insecure if config.tls else None,
            max_queued_incoming_messages=COMMAND_QUEUE * 4,
        )

    async def _session(self) -> None:
        """One connection, from connect to loss (raises) or cancellation."""
        async with self._connection() as client:
            self.connected = True
            self.connects += 1
            self._state_sent = 0  # the broker may have lost its retained messages: send again
            self._health_sent = 0
            log.info("MQTT connected to %s:%d", self.config.host, self.config.port)
            try:
                if self.config.commands:
                    await client.subscribe(self.config.command_topic, qos=1)
                async with asyncio.TaskGroup() as group:
                    group.create_task(self._send(client), name="mqtt-send")
                    group.create_task(self._receive(client), name="mqtt-receive")
            except asyncio.CancelledError:
                with contextlib.suppress(aiomqtt.MqttError, OSError, TimeoutError):
                    async with asyncio.timeout(min(1.0, self.config.timeout_s)):
                        await client.publish(
                            self.config.health_topic, self._offline("stopped"), qos=1, retain=True
                        )
                raise

    @contextlib.asynccontextmanager
    async def _connection(self) -> AsyncIterator[aiomqtt.Client]:
        """``async with aiomqtt.Client(...)``, except that a cancellation while connecting lets
        the attempt (which runs in aiomqtt's executor thread) finish and then closes it: left
        alone, its socket would outlive the event loop."""
        client = self._client()
        entering = asyncio.ensure_future(client.__aenter__())
        try:
            await asyncio.shield(entering)
        except asyncio.CancelledError:
            self.attempts += 1
            with contextlib.suppress(Exception):  # the attempt's outcome no longer matters
                async with asyncio.timeout(self.config.timeout_s + 5.0):
                    await entering
                    await client.__aexit__(None, None, None)
            raise
        except BaseException:
            self.attempts += 1
            raise
        self.attempts += 1
        try:
            yield client
        except BaseException:
            with contextlib.suppress(Exception):  # keep the first error (or the cancellation)
                await client.__aexit__(None, None, None)
            raise
        await client.__aexit__(None, None, None)

    async def _send(self, client: aiomqtt.Client) -> None:
        """Publish, in this order: health, state, then the events oldest first. An item leaves
        its slot only when the broker has acknowledged it."""
        config = self.config
        while True:
            if self._health_sent != self._health_version:
                version = self._health_version
                await client.publish(config.health_topic, self._health, qos=1, retain=True)
                self._health_sent = version
            elif self._state is not None and self._state_sent != self._state_version:
                version = self._state_version
                await client.publish(config.state_topic, self._state, qos=1, retain=True)
                self._state_sent = version
            elif self._inflight is not None or self._events:
                if self._inflight is None:
                    self._inflight = self._events.popleft()
                await client.publish(config.events_topic, self._inflight, qos=1)
                self._inflight = None
            else:
                self._wake.clear()
                await self._wake.wait()
                continue
            self.published += 1

    async def _receive(self, client: aiomqtt.Client) -> None:
        """Take commands; also the way a lost connection is noticed (the iterator raises)."""
        async for message in client.messages:
            self._command(message)

    def _command(self, message: aiomqtt.Message) -> None:
        if not self.config.commands or not message.topic.matches(self.config.command_topic):
            return
        payload = message.payload
        text = payload.decode("utf-8", "replace") if isinstance(payload, bytes | bytearray) else str(payload)
        command = text.strip().lower()
        if message.retain or command not in COMMANDS:
            self.rejected += 1
            why = "retained" if message.retain else "not enable/disable"
            log.warning("MQTT %s: ignored %r (%s)", self.config.command_topic, text[:40], why)
            return
        if self.commands.full():
            self.commands.get_nowait()
            self.commands_dropped += 1
        self.commands.put_nowait(command)

    def _health_payload(self, health: Mapping[str, Any]) -> bytes:
        return to_json({**health, "vehicle": self.config.vehicle, "online": True}).encode()

    def _offline(self, reason: str) -> bytes:
        return to_json({"vehicle": self.config.vehicle, "online": False, "reason": reason}).encode()
