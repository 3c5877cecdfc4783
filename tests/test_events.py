"""The event log on disk (crash safety, rotation, failures) and MQTT against a real mosquitto."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import AsyncIterator, Callable, Coroutine, Iterator
from pathlib import Path
from typing import Any, TypeVar

import aiomqtt
import numpy as np
import pytest
from broker import Broker, broker_running

import companion.events as events_module
from companion.errors import ConfigError
from companion.events import Event, EventLog, read_events
from companion.mqtt import MqttConfig, MqttPublisher

ROOT = Path(__file__).resolve().parents[1]
T = TypeVar("T")


def lines_of(directory: Path) -> Iterator[tuple[Path, bytes]]:
    for path in sorted(directory.glob("events*.jsonl")):
        for line in path.read_bytes().splitlines(keepends=True):
            yield path, line


def assert_every_line_parses(directory: Path) -> None:
    for path, line in lines_of(directory):
        assert line.endswith(b"\n"), f"{path}: unterminated line {line[:60]!r}"
        assert isinstance(json.loads(line), dict), f"{path}: {line[:60]!r}"


# -- the event log ----------------------------------------------------------------------------


def test_each_record_is_one_json_line_on_disk_when_write_returns(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    synced: list[int] = []
    real_fsync = os.fsync

    def fsync(fd: int) -> None:
        synced.append(fd)
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    log = EventLog(tmp_path / "log", vehicle="f550")
    path = tmp_path / "log" / "events.jsonl"
    for i in range(3):
        before = len(synced)
        record = log.write(
            Event(
                "detection",
                {"p": 0.9, "seq": "mine", "kind": "mine"},
                time_boot_ms=1000 + i,
                severity="notice",
            )
        )
        assert len(synced) > before, "write returned before fsync"
        on_disk = path.read_bytes().splitlines()  # another reader, file still open for writing
        assert len(on_disk) == i + 1
        assert json.loads(on_disk[-1]) == record
    assert list(record) == ["seq", "utc", "mono_s", "vehicle", "kind", "severity", "time_boot_ms", "detail"]
    assert record["seq"] == 3 and record["kind"] == "detection" and record["vehicle"] == "f550"
    assert record["detail"] == {
        "p": 0.9,
        "seq": "mine",
        "kind": "mine",
    }  # detail cannot overwrite the fixed keys
    assert record["time_boot_ms"] == 1002 and record["severity"] == "notice"
    assert record["utc"].endswith("Z") and len(record["utc"]) == len("2026-12-14T03:40:01.123456Z")
    log.close()


def test_numbering_continues_after_reopening(tmp_path: Path) -> None:
    with EventLog(tmp_path, vehicle="v") as log:
        seqs = [log.write(Event("state", {"to": "armed"}))["seq"] for _ in range(5)]
    assert seqs == [1, 2, 3, 4, 5]
    with EventLog(tmp_path, vehicle="v") as log:
        assert log.write(Event("started", {}))["seq"] == 6
    assert [r["seq"] for r in read_events(tmp_path)] == [1, 2, 3, 4, 5, 6]


def test_rotation_keeps_n_backups_never_splits_a_line_and_read_events_returns_all_in_order(
    tmp_path: Path,
) -> None:
    with EventLog(tmp_path, vehicle="v", max_bytes=2000, backups=3) as log:
        for i in range(200):
            log.write(Event("tick", {"i": i, "pad": "x" * (i % 37)}))
    names = sorted(p.name for p in tmp_path.glob("events*.jsonl"))
    assert names == ["events.1.jsonl", "events.2.jsonl", "events.3.jsonl", "events.jsonl"]
    for name in names:
        assert (tmp_path / name).stat().st_size <= 2000
    assert_every_line_parses(tmp_path)
    seqs = [r["seq"] for r in read_events(tmp_path)]
    assert seqs == list(range(seqs[0], 201)), "records missing or out of order across the files"
    assert seqs[0] > 1, "the oldest backup was not deleted"
    with EventLog(tmp_path, vehicle="v", max_bytes=2000, backups=3) as log:  # numbering survives rotation
        assert log.write(Event("started", {}))["seq"] == 201


def test_numbering_continues_from_the_newest_backup_when_the_current_file_is_empty(tmp_path: Path) -> None:
    with EventLog(tmp_path, vehicle="v", max_bytes=1024, backups=2) as log:
        for i in range(30):
            log.write(Event("tick", {"i": i}))
    # what a kill -9 after a rotation's renames and before the new file leaves
    os.replace(tmp_path / "events.1.jsonl", tmp_path / "events.2.jsonl")
    os.replace(tmp_path / "events.jsonl", tmp_path / "events.1.jsonl")
    with EventLog(tmp_path, vehicle="v", max_bytes=1024, backups=2) as log:
        assert log.write(Event("started", {}))["seq"] == 31


def test_a_torn_last_line_is_moved_aside_reported_and_numbering_continues(tmp_path: Path) -> None:
    with EventLog(tmp_path, vehicle="v") as log:
        for i in range(4):
            log.write(Event("tick", {"i": i}))
    fragment = b'{"seq": 5, "utc": "2026-12-14T03:4'
    with (tmp_path / "events.jsonl").open("ab") as file:  # what kill -9 in the middle of a write leaves
        file.write(fragment)
    with EventLog(tmp_path, vehicle="v") as log:
        assert log.torn_bytes == len(fragment)
        record = log.write(Event("started", {}))
    assert_every_line_parses(tmp_path)
    records = read_events(tmp_path)
    assert [r["seq"] for r in records] == [1, 2, 3, 4, 5, 6]
    report = records[4]
    assert report["kind"] == "log" and report["severity"] == "warning"
    assert report["detail"]["problem"] == "torn_tail" and report["detail"]["torn_bytes"] == len(fragment)
    assert fragment in (tmp_path / "events.jsonl.torn").read_bytes()
    assert record["seq"] == 6


CHILD_WRITER = textwrap.dedent(
    """
    import sys
    from companion.events import Event, EventLog
    log = EventLog(sys.argv[1], vehicle="v", max_bytes=8000, backups=1000)
    i = 0
    while True:
        record = log.write(Event("tick", {"i": i, "pad": "x" * (i % 211)}))
        if not log.healthy:
            sys.exit(3)
        sys.stdout.write(f"{record['seq']}\\n")
        sys.stdout.flush()
        i += 1
    """
)


def test_kill_9_mid_run_leaves_every_line_valid_and_every_acknowledged_event_logged(tmp_path: Path) -> None:
    acknowledged: list[int] = []
    for _round in range(2):  # the second run starts from the first one's crash
        child = subprocess.Popen(
            [sys.executable, "-c", CHILD_WRITER, str(tmp_path)],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        assert child.stdout is not None
        deadline = time.monotonic() + 20
        count = 0
        while count < 300 and time.monotonic() < deadline:
            line = child.stdout.readline()
            if not line:
                break
            acknowledged.append(int(line))
            count += 1
        os.kill(child.pid, signal.SIGKILL)
        rest, errors = child.communicate(timeout=10)
        assert child.returncode == -signal.SIGKILL, errors.decode()
        acknowledged += [int(line) for line in rest.split()]
        assert count == 300, errors.decode()
    with EventLog(tmp_path, vehicle="v", max_bytes=8000, backups=1000) as log:
        after = log.write(Event("started", {}))["seq"]
    assert_every_line_parses(tmp_path)
    logged = [r["seq"] for r in read_events(tmp_path)]
    assert logged == sorted(set(logged)), "numbering went back or repeated"
    assert set(acknowledged) <= set(logged), f"lost: {sorted(set(acknowledged) - set(logged))[:10]}"
    assert len(list(tmp_path.glob("events.*.jsonl"))) > 3, "the child never rotated"
    assert after > max(acknowledged)


@pytest.mark.parametrize("where", ["under-a-file", "proc"])
def test_an_unusable_folder_at_start_is_a_config_error_naming_it(tmp_path: Path, where: str) -> None:
    if where == "under-a-file":
        (tmp_path / "file.txt").write_text("not a folder")
        folder = tmp_path / "file.txt" / "events"
    else:
        folder = Path("/proc/self/handover-events")
    with pytest.raises(ConfigError) as caught:
        EventLog(folder, vehicle="v")
    message = str(caught.value)
    assert str(folder) in message
    assert any(reason in message for reason in ("Not a directory", "No such file", "Permission", "exists")), (
        message
    )


def test_folder_replaced_while_running_does_not_raise_and_recovers(tmp_path: Path) -> None:
    folder = tmp_path / "log"
    log = EventLog(folder, vehicle="v")
    log.write(Event("started", {}))
    for path in folder.iterdir():
        path.unlink()
    folder.rmdir()
    folder.write_text("someone put a file here")
    lost = [log.write(Event("tick", {"i": i})) for i in range(3)]
    assert not log.healthy and log.failures == 3
    assert log.last_error is not None and str(folder) in log.last_error
    assert [r["seq"] for r in lost] == [2, 3, 4]  # the records still come back, for MQTT
    folder.unlink()
    log.write(Event("tick", {"i": 3}))
    assert log.healthy and log.failures == 3
    records = read_events(folder)
    assert [(r["kind"], r["seq"]) for r in records] == [("log", 5), ("tick", 6)]
    assert records[0]["detail"]["problem"] == "recovered" and records[0]["detail"]["failed_writes"] == 3
    assert records[0]["detail"]["file_replaced"] is True
    log.close()


def test_a_log_file_deleted_while_running_is_started_again_and_the_gap_explained(tmp_path: Path) -> None:
    log = EventLog(tmp_path, vehicle="v")
    log.write(Event("started", {}))
    (tmp_path / "events.jsonl").unlink()  # an over-eager clean-up script
    log.write(Event("tick", {}))
    assert log.healthy and log.failures == 0
    assert [(r["kind"], r["seq"], r["detail"].get("problem")) for r in read_events(tmp_path)] == [
        ("log", 2, "file_replaced"),
        ("tick", 3, None),
    ]
    log.close()


def test_a_file_that_is_not_an_event_log_is_left_alone(tmp_path: Path) -> None:
    garbage = b"x" * 300_000
    (tmp_path / "events.jsonl").write_bytes(garbage)
    with pytest.raises(ConfigError, match="not an event log"):
        EventLog(tmp_path, vehicle="v")
    assert (tmp_path / "events.jsonl").read_bytes() == garbage


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full to play a full disk")
def test_a_full_disk_while_running_does_not_raise_and_recovers(tmp_path: Path) -> None:
    log = EventLog(tmp_path, vehicle="v")
    log.write(Event("started", {}))
    kept = (tmp_path / "events.jsonl").read_bytes()
    (tmp_path / "events.jsonl").unlink()
    (tmp_path / "events.jsonl").symlink_to("/dev/full")  # every write: ENOSPC, from the kernel
    log.write(Event("tick", {"i": 1}))
    assert not log.healthy and log.failures == 1
    assert log.last_error is not None and "No space left" in log.last_error
    (tmp_path / "events.jsonl").unlink()
    (tmp_path / "events.jsonl").write_bytes(kept)
    log.write(Event("tick", {"i": 2}))
    assert log.healthy
    records = read_events(tmp_path)
    # seq 2 (the log's note that the file was replaced) and 3 (the tick) never reached the disk
    assert [(r["kind"], r["seq"]) for r in records] == [("started", 1), ("log", 4), ("tick", 5)]
    assert records[1]["detail"]["failed_writes"] == 1 and records[1]["detail"]["file_replaced"] is True
    log.close()


def test_a_line_cut_short_by_a_full_disk_is_taken_back(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    log = EventLog(tmp_path, vehicle="v")
    log.write(Event("started", {}))
    real_write_all = events_module._write_all

    def half_then_full(fd: int, data: bytes) -> None:
        os.write(fd, data[: len(data) // 2])
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(events_module, "_write_all", half_then_full)
    log.write(Event("tick", {"i": 1}))
    assert not log.healthy
    assert_every_line_parses(tmp_path)
    monkeypatch.setattr(events_module, "_write_all", real_write_all)
    log.write(Event("tick", {"i": 2}))
    assert log.healthy
    assert_every_line_parses(tmp_path)
    assert [r["kind"] for r in read_events(tmp_path)] == ["started", "log", "tick"]
    log.close()


def test_nan_inf_numpy_and_paths_become_valid_json(tmp_path: Path) -> None:
    detail = {
        "nan": math.nan,
        "inf": -math.inf,
        "f32": np.float32(0.5),
        "i64": np.int64(7),
        "flag": np.bool_(True),
        "array": np.array([1.0, np.nan, 3.0]),
        "path": tmp_path / "model",
        "nested": {1: (math.inf, np.float64(2.5))},
        "object": object(),
    }
    with EventLog(tmp_path, vehicle="v") as log:
        record = log.write(Event("detection", detail))
    line = (tmp_path / "events.jsonl").read_text()
    on_disk = json.loads(line, parse_constant=lambda name: pytest.fail(f"{name} is not JSON"))
    assert on_disk == record
    got = on_disk["detail"]
    assert got["nan"] is None and got["inf"] is None
    assert got["f32"] == 0.5 and got["i64"] == 7 and got["flag"] is True
    assert got["array"] == [1.0, None, 3.0]
    assert got["path"] == str(tmp_path / "model")
    assert got["nested"] == {"1": [None, 2.5]}
    assert got["object"].startswith("<object")


def test_an_event_with_an_unknown_severity_is_refused() -> None:
    with pytest.raises(ValueError, match="severity"):
        Event("state", {}, severity="fatal")


# -- MQTT configuration -----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("url", "options", "expected"),
    [
        ("http://broker", {}, "scheme must be mqtt:// or mqtts://"),
        ("mqtt://broker:70000", {}, "port out of range"),
        ("mqtt://broker", {"vehicle": "a/b"}, "not one topic level"),
        ("mqtt://broker", {"vehicle": ""}, "non-empty"),
        ("mqtt://broker", {"vehicle": "drone+1"}, "not one topic level"),
        ("mqtts://broker", {"ca_file": "/nonexistent/ca.pem"}, "ca_file /nonexistent/ca.pem: no such file"),
        ("mqtt://broker", {"ca_file": "/etc/hostname"}, "TLS is off"),
        ("mqtt://broker", {"colour": "red"}, "not understood: colour"),
        ("mqtt://u:p@broker", {"password_env": "HOME"}, "password given more than once"),
        ("mqtt://u@broker", {"password_file": "/nonexistent/pw"}, "password_file /nonexistent/pw"),
        ("mqtt://u@broker", {"password_env": "HANDOVER_NO_SUCH_VARIABLE"}, "HANDOVER_NO_SUCH_VARIABLE"),
        ("mqtt://broker/topic", {}, "no path"),
        ("mqtt://broker", {"keepalive_s": 0}, "keepalive_s"),
    ],
)
def test_a_bad_mqtt_setting_is_a_config_error_saying_what_is_wrong(
    url: str, options: dict[str, Any], expected: str
) -> None:
    options = {"vehicle": "f550", **options}
    vehicle = options.pop("vehicle")
    with pytest.raises(ConfigError) as caught:
        MqttConfig.from_url(url, vehicle=vehicle, **options)
    assert expected in str(caught.value)


def test_mqtt_urls_give_defaults_and_the_password_can_stay_off_the_command_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    plain = MqttConfig.from_url("mqtt://broker.local", vehicle="f550")
    assert (plain.host, plain.port, plain.tls, plain.username) == ("broker.local", 1883, False, None)
    assert plain.events_topic == "handover/f550/events" and plain.command_topic == "handover/f550/command"
    secure = MqttConfig.from_url("mqtts://drone%40ops:p%3Ass@10.0.0.2", vehicle="f550")
    assert (secure.port, secure.tls, secure.username, secure.password) == (8883, True, "drone@ops", "p:ss")
    assert "p:ss" not in repr(secure)
    (tmp_path / "pw").write_text("from-a-file\n")
    assert (
        MqttConfig.from_url("mqtt://ops@b", vehicle="v", password_file=tmp_path / "pw").password
        == "from-a-file"
    )
    monkeypatch.setenv("HANDOVER_MQTT_PASSWORD", "from-env")
    from_env = MqttConfig.from_url("mqtt://ops@b:1884", vehicle="v", password_env="HANDOVER_MQTT_PASSWORD")
    assert (from_env.port, from_env.password) == (1884, "from-env")


# -- MQTT against a real broker ---------------------------------------------------------------


def run_async(coroutine: Coroutine[Any, Any, T], timeout_s: float = 30.0) -> T:
    async def bounded() -> T:
        async with asyncio.timeout(timeout_s):
            return await coroutine

    return asyncio.run(bounded())


async def until(condition: Callable[[], bool], what: str, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.02)


@contextlib.asynccontextmanager
async def running(publisher: MqttPublisher) -> AsyncIterator[asyncio.Task[None]]:
    task = asyncio.create_task(publisher.run())
    try:
        yield task
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


class Inbox:
    """The messages a test subscriber got, by topic."""

    def __init__(self, client: aiomqtt.Client) -> None:
        self.client = client
        self.messages: list[aiomqtt.Message] = []

    async def pump(self) -> None:
        async for message in self.client.messages:
            self.messages.append(message)

    def on(self, name: str) -> list[Any]:
        return [json.loads(m.payload) for m in self.messages if str(m.topic).endswith("/" + name)]

    async def wait(self, name: str, count: int, timeout_s: float = 10.0) -> list[Any]:
        await until(lambda: len(self.on(name)) >= count, f"{count} messages on {name}", timeout_s)
        return self.on(name)


@contextlib.asynccontextmanager
async def subscribed(broker: Broker, vehicle: str, *names: str) -> AsyncIterator[Inbox]:
    async with broker.client() as client:
        for name in names:
            await client.subscribe(f"handover/{vehicle}/{name}", qos=1)
        inbox = Inbox(client)
        pump = asyncio.create_task(inbox.pump())
        try:
            yield inbox
        finally:
            pump.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await pump


def config_for(broker: Broker, vehicle: str = "f550", **options: Any) -> MqttConfig:
    options.setdefault("reconnect_min_s", 0.1)
    options.setdefault("reconnect_max_s", 0.5)
    return MqttConfig.from_url(broker.url, vehicle=vehicle, **options)


def test_events_arrive_in_order_and_a_stop_says_offline(
    mosquitto: Broker, caplog: pytest.LogCaptureFixture
) -> None:
    async def scenario() -> None:
        publisher = MqttPublisher(config_for(mosquitto))
        async with subscribed(mosquitto, "f550", "events", "health") as inbox:
            async with running(publisher) as task:
                for i in range(50):
                    publisher.publish_event({"seq": i + 1, "kind": "tick", "detail": {"x": math.nan}})
                got = await inbox.wait("events", 50)
                assert [m["seq"] for m in got] == list(range(1, 51))
                assert got[0]["detail"] == {"x": None}
                assert publisher.connected and publisher.dropped == 0
            assert task.cancelled()
            health = await inbox.wait("health", 2)
            assert health[0] == {"vehicle": "f550", "online": True}
            assert health[-1] == {"vehicle": "f550", "online": False, "reason": "stopped"}

    with caplog.at_level(logging.WARNING):
        run_async(scenario())
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING], caplog.text


def test_the_retained_state_reaches_a_subscriber_that_comes_later(mosquitto: Broker) -> None:
    async def scenario() -> None:
        publisher = MqttPublisher(config_for(mosquitto))
        async with running(publisher):
            for state in ("waiting", "armed", "holding"):
                publisher.publish_state({"state": state})
            publisher.publish_health({"log_healthy": True})
            await until(lambda: publisher.published >= 2, "the state published")
            await asyncio.sleep(0.2)
            async with subscribed(mosquitto, "f550", "state", "health") as late:
                assert (await late.wait("state", 1))[-1] == {"state": "holding"}
                assert (await late.wait("health", 1))[-1] == {
                    "log_healthy": True,
                    "vehicle": "f550",
                    "online": True,
                }
                assert all(m.retain for m in late.messages)

    run_async(scenario())


def test_enable_and_disable_arrive_and_anything_else_is_ignored_and_counted(mosquitto: Broker) -> None:
    async def scenario() -> None:
        async with mosquitto.client() as operator:
            # a retained command would replay at every reconnection: refused
            await operator.publish("handover/f550/command", "enable", qos=1, retain=True)
            publisher = MqttPublisher(config_for(mosquitto, commands=True))
            async with running(publisher):
                await until(lambda: publisher.rejected == 1, "the retained command refused")
                for payload in ("enable", " DISABLE\n", "release-now", "", "enable"):
                    await operator.publish("handover/f550/command", payload, qos=1)
                await until(lambda: publisher.commands.qsize() == 3, "three commands")
                got = [publisher.commands.get_nowait() for _ in range(3)]
                assert got == ["enable", "disable", "enable"]
                assert publisher.rejected == 3
            await operator.publish("handover/f550/command", b"", qos=1, retain=True)  # clear it

    run_async(scenario())


def test_nothing_is_subscribed_unless_commands_are_configured(mosquitto: Broker) -> None:
    async def scenario() -> None:
        publisher = MqttPublisher(config_for(mosquitto, client_id="no-commands"))
        async with subscribed(mosquitto, "f550", "events") as inbox, running(publisher):
            async with mosquitto.client() as operator:
                await operator.publish("handover/f550/command", "enable", qos=1)
            publisher.publish_event({"seq": 1})
            await inbox.wait("events", 1)
            await asyncio.sleep(0.2)
            assert publisher.commands.empty() and publisher.rejected == 0

    run_async(scenario())
    log = mosquitto.log()
    assert "Received SUBSCRIBE" in log  # the test's own subscriber: the log does show subscriptions
    assert "Received SUBSCRIBE from no-commands" not in log


def test_credentials_are_used_and_a_wrong_password_is_reported_and_retried(mosquitto_auth: Broker) -> None:
    broker = mosquitto_auth

    async def scenario() -> None:
        good = MqttPublisher(config_for(broker, username=broker.username, password=broker.password))
        async with subscribed(broker, "f550", "events") as inbox, running(good):
            good.publish_event({"seq": 1})
            assert (await inbox.wait("events", 1)) == [{"seq": 1}]
        wrong = MqttPublisher(config_for(broker, username=broker.username, password="guess"))
        async with running(wrong) as task:
            await until(lambda: wrong.attempts >= 3, "three attempts")
            assert not task.done() and not wrong.connected and wrong.connects == 0
            assert wrong.last_error is not None and "authori" in wrong.last_error.lower()

    run_async(scenario())


def test_tls_with_the_brokers_ca_works_and_an_unknown_ca_is_refused(mosquitto_tls: Broker) -> None:
    broker = mosquitto_tls

    async def scenario() -> None:
        trusting = MqttPublisher(config_for(broker, ca_file=broker.ca_file))
        async with subscribed(broker, "f550", "events") as inbox, running(trusting):
            trusting.publish_event({"seq": 1, "over": "tls"})
            assert (await inbox.wait("events", 1)) == [{"seq": 1, "over": "tls"}]
        system_cas = MqttPublisher(config_for(broker))  # the system's authorities do not know our CA
        async with running(system_cas) as task:
            await until(lambda: system_cas.last_error is not None, "the TLS failure")
            assert not task.done() and system_cas.connects == 0
            assert "certificate" in (system_cas.last_error or "").lower()

    run_async(scenario())


def test_tls_with_a_client_certificate(tmp_path: Path) -> None:
    with broker_running(tmp_path / "mtls", client_certs=True) as broker:

        async def scenario() -> None:
            options: dict[str, Any] = {
                "ca_file": broker.ca_file,
                "cert_file": broker.client_cert,
                "key_file": broker.client_key,
            }
            publisher = MqttPublisher(config_for(broker, **options))
            async with subscribed(broker, "f550", "events") as inbox, running(publisher):
                publisher.publish_event({"seq": 1})
                assert (await inbox.wait("events", 1)) == [{"seq": 1}]
            # TLS 1.3: the refusal comes after the handshake, so the client waits for a CONNACK
            anonymous = MqttPublisher(config_for(broker, ca_file=broker.ca_file, timeout_s=1.0))
            async with running(anonymous):
                await until(lambda: anonymous.attempts >= 1, "an attempt")
                assert anonymous.connects == 0 and anonymous.last_error

        run_async(scenario())


async def start_while_it_waits(broker: Broker, publisher: MqttPublisher) -> None:
    """Start the broker just after a failed attempt, so that the test's subscriber is in place
    before the publisher's next attempt (it waits ``reconnect_min_s``, 1 s, at the least)."""
    attempts = publisher.attempts
    await until(lambda: publisher.attempts > attempts, "a failed attempt")
    await asyncio.to_thread(broker.start)


def test_after_a_broker_restart_the_queue_is_delivered_and_the_state_published_again(
    mosquitto: Broker,
) -> None:
    async def scenario() -> None:
        publisher = MqttPublisher(config_for(mosquitto, reconnect_min_s=1.0, reconnect_max_s=1.0))
        async with running(publisher):
            publisher.publish_state({"state": "armed"})
            await until(lambda: publisher.published >= 2, "health and state published")
            mosquitto.stop()  # retained messages die with it (no persistence)
            await until(lambda: not publisher.connected, "the loss noticed")
            for i in range(5):
                publisher.publish_event({"seq": i + 1})
            await start_while_it_waits(mosquitto, publisher)
            async with subscribed(mosquitto, "f550", "events", "state") as inbox:
                await until(lambda: publisher.connects >= 2, "the reconnection")
                assert [m["seq"] for m in await inbox.wait("events", 5)] == [1, 2, 3, 4, 5]
                assert (await inbox.wait("state", 1))[-1] == {"state": "armed"}
            assert publisher.last_error is not None

    run_async(scenario())


def test_a_broker_absent_at_start_is_not_fatal_and_the_queue_is_bounded(tmp_path: Path) -> None:
    with broker_running(tmp_path / "later") as broker:
        broker.stop()

        async def scenario() -> None:
            publisher = MqttPublisher(
                config_for(broker, queue_size=3, reconnect_min_s=1.0, reconnect_max_s=1.0)
            )
            async with running(publisher) as task:
                for i in range(5):
                    publisher.publish_event({"seq": i + 1})
                assert publisher.dropped == 2
                await until(lambda: publisher.attempts >= 2, "two attempts")
                assert not task.done() and "refused" in (publisher.last_error or "").lower()
                await start_while_it_waits(broker, publisher)
                async with subscribed(broker, "f550", "events") as inbox:
                    assert [m["seq"] for m in await inbox.wait("events", 3)] == [3, 4, 5]

        run_async(scenario())


CHILD_PUBLISHER = textwrap.dedent(
    """
    import asyncio, sys
    from companion.mqtt import MqttConfig, MqttPublisher

    async def main() -> None:
        publisher = MqttPublisher(MqttConfig.from_url(sys.argv[1], vehicle="f550"))
        task = asyncio.create_task(publisher.run())
        while publisher.published < 1:
            await asyncio.sleep(0.02)
        print("online", flush=True)
        await task

    asyncio.run(main())
    """
)


def test_the_last_will_says_offline_when_the_process_dies(mosquitto: Broker) -> None:
    async def scenario() -> None:
        async with subscribed(mosquitto, "f550", "health") as inbox:
            child = await asyncio.create_subprocess_exec(
                sys.executable, "-c", CHILD_PUBLISHER, mosquitto.url, cwd=ROOT, stdout=subprocess.PIPE
            )
            try:
                assert child.stdout is not None
                assert (await child.stdout.readline()).strip() == b"online"
                assert (await inbox.wait("health", 1))[-1]["online"] is True
            finally:
                child.send_signal(signal.SIGKILL)
                await child.wait()
            will = (await inbox.wait("health", 2))[-1]
            assert will == {"vehicle": "f550", "online": False, "reason": "connection lost"}

    run_async(scenario())
