"""``companion run`` (the service) and ``companion record`` (a live link into a tlog).

::

    companion run --connection udpin:0.0.0.0:14540 --airframe airframes/f550-hexa.yaml \\
        --model models/sdp [--model models/syt] [--mqtt mqtt://broker:1883] [--dry-run]
    companion record --connection udpin:0.0.0.0:14540 --out flight.tlog [--duration 60]

Every option may also come from the environment (``HANDOVER_CONNECTION``, ``HANDOVER_AIRFRAME``,
``HANDOVER_MODEL`` (comma-separated), ``HANDOVER_MQTT``, ``HANDOVER_EVENTS_DIR``...): the
systemd unit's environment file sets them. The command line wins.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

from companion.errors import ConfigError
from companion.lstm import RUNTIMES

__all__ = ["register"]

_ENV_CHOICES: dict[str, tuple[str, tuple[str, ...], str]] = {
    "log_format": ("LOG_FORMAT", ("text", "json"), "text"), "network": ("NETWORK", RUNTIMES, "auto")}
"""Options with choices whose default may come from the environment: dest → (variable after
``HANDOVER_``, choices, default)."""


def _env(name: str, default: str | None = None) -> str | None:
    v = os.environ.get(f"HANDOVER_{name}")
    return v if v not in (None, "") else default


def _choice(dest: str) -> dict[str, Any]:
    """``choices`` and ``default`` (the environment's, else the built-in one) of ``dest``."""
    var, choices, default = _ENV_CHOICES[dest]
    return {"choices": choices, "default": _env(var, default)}


def _default_events_dir() -> str:
    state = os.environ.get("STATE_DIRECTORY")
    return str(Path(state.split(":")[0]) / "events") if state else "events"


def register(sub: argparse._SubParsersAction[Any]) -> None:
    p = sub.add_parser("run", help="the handover service: detect, hold, release (Ctrl-C stops it)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--connection", default=_env("CONNECTION"),
                   help="udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or serial:DEVICE:BAUD")
    p.add_argument("--airframe", default=_env("AIRFRAME"), help="airframe profile (YAML)")
    p.add_argument("--model", action="append", default=None,
                   help="detector model folder (repeat for several ISPs)")
    p.add_argument("--base", default=_env("BASE"), help="the TID base profile (default: the shipped one)")
    p.add_argument("--events-dir", default=_env("EVENTS_DIR", _default_events_dir()),
                   help="folder of the JSONL event log (default: $STATE_DIRECTORY/events or ./events)")
    p.add_argument("--status-file", default=_env("STATUS_FILE"),
                   help="JSON status file rewritten every second (for `companion health`)")
    p.add_argument("--vehicle", default=_env("VEHICLE"), help="vehicle name in events and MQTT topics "
                                                              "(default: the airframe's name)")
    p.add_argument("--mqtt", default=_env("MQTT"), help="mqtt://[user@]host[:port] or mqtts://...")
    p.add_argument("--mqtt-password-file", default=_env("MQTT_PASSWORD_FILE"))
    p.add_argument("--mqtt-ca", default=_env("MQTT_CA"), help="CA certificate for mqtts://")
    p.add_argument("--mqtt-cert", default=_env("MQTT_CERT"), help="client certificate (mqtts://)")
    p.add_argument("--mqtt-key", default=_env("MQTT_KEY"), help="client key (mqtts://)")
    p.add_argument("--mqtt-commands", action="store_true", default=_env("MQTT_COMMANDS") == "1",
                   help="accept enable/disable on handover/<vehicle>/command")
    p.add_argument("--require-enable", action="store_true", default=_env("REQUIRE_ENABLE") == "1",
                   help="wait for an enable command before detecting (needs --mqtt-commands)")
    p.add_argument("--dry-run", action="store_true", default=_env("DRY_RUN") == "1",
                   help="detect and log, but send no hold or release command")
    p.add_argument("--system-id", type=int, default=int(_env("SYSTEM_ID", "1") or 1),
                   help="our MAVLink system id (default 1; component 191)")
    p.add_argument("--target-system", type=int, default=None,
                   help="the autopilot's system id (default: the first autopilot heard)")
    p.add_argument("--signing-key-file", default=_env("SIGNING_KEY_FILE"),
                   help="MAVLink 2 signing key (64 hex digits or a passphrase): sign what we send, "
                        "drop every unsigned packet")
    p.add_argument("--log-format", **_choice("log_format"),
                   help="how events are printed on stdout (default text)")
    p.add_argument("--no-read-pacing", action="store_true", default=_env("NO_READ_PACING") == "1",
                   help="read every UDP datagram as it comes (default: between pulls, leave the socket "
                        "unread until the datagram that can complete the next one; less CPU)")
    p.add_argument("--network", **_choice("network"),
                   help="what runs the detector networks: auto (onnxruntime for a pull's chunk where "
                        "it is installed, numpy otherwise; default) or numpy (30-40 MB less memory, "
                        "a little more CPU)")
    p.set_defaults(func=_cmd_run, run_parser=p)

    r = sub.add_parser("record", help="record a live MAVLink link into a .tlog")
    r.add_argument("--connection", required=True)
    r.add_argument("--out", required=True, help="the .tlog to write")
    r.add_argument("--duration", type=float, default=None, help="seconds to record (default: until Ctrl-C)")
    r.add_argument("--airframe", help="ask for this profile's stream rates (default: record what comes)")
    r.set_defaults(func=_cmd_record)


def _cmd_run(args: argparse.Namespace) -> int:
    from companion.cli import _default_base
    from companion.model import load_model
    from companion.mqtt import MqttConfig
    from companion.profile import load_profile
    from companion.service import Service, ServiceConfig, run_until_signal

    models = args.model or [m for m in (_env("MODEL") or "").split(",") if m]
    missing = [f"--{n}" for n, v in (("connection", args.connection), ("airframe", args.airframe),
                                     ("model", models)) if not v]
    if missing:
        args.run_parser.error(f"the following arguments are required: {', '.join(missing)}")
    # argparse checks the choices of what is typed, not of a default from the environment
    for option, (var, choices, _) in _ENV_CHOICES.items():
        if getattr(args, option) not in choices:
            args.run_parser.error(f"HANDOVER_{var}={getattr(args, option)!r}: expected one of "
                                  f"{', '.join(choices)}")
    airframe = load_profile(args.airframe)
    base = load_profile(args.base or _default_base())
    loaded = tuple(load_model(m) for m in models)
    vehicle = args.vehicle or airframe.name
    mqtt = None
    if args.mqtt:
        mqtt = MqttConfig.from_url(args.mqtt, vehicle=vehicle, password_file=args.mqtt_password_file,
                                   ca_file=args.mqtt_ca, cert_file=args.mqtt_cert, key_file=args.mqtt_key,
                                   commands=args.mqtt_commands)
    if args.status_file is None and os.environ.get("RUNTIME_DIRECTORY"):
        args.status_file = str(Path(os.environ["RUNTIME_DIRECTORY"].split(":")[0]) / "status.json")
    signing_key = None
    if args.signing_key_file:
        from companion.link import load_signing_key

        signing_key = load_signing_key(args.signing_key_file)
    cfg = ServiceConfig(connection=args.connection, airframe=airframe, base=base, models=loaded,
                        events_dir=Path(args.events_dir), vehicle=vehicle, mqtt=mqtt,
                        dry_run=args.dry_run, require_enable=args.require_enable,
                        system_id=args.system_id, target_system=args.target_system,
                        status_file=Path(args.status_file) if args.status_file else None,
                        signing_key=signing_key, echo=args.log_format,
                        pace_reads=not args.no_read_pacing, network=args.network)
    service = Service(cfg)
    print(f"handover-companion: {vehicle} on {args.connection}, models "
          f"{', '.join(m.card.isp for m in loaded)}, events in {args.events_dir}"
          + (" (dry run: no command is sent)" if args.dry_run else ""), flush=True)
    try:
        return asyncio.run(run_until_signal(service))
    except KeyboardInterrupt:
        return 0


def _cmd_record(args: argparse.Namespace) -> int:
    return asyncio.run(_record(args))


def _stop_signals() -> tuple[signal.Signals, ...]:
    """What stops ``companion record`` cleanly: SIGTERM (``kill``, systemd), and SIGINT (Ctrl-C)
    unless it was started ignoring SIGINT, as a shell starts a background job (``cmd &``)."""
    keep_int = signal.getsignal(signal.SIGINT) is not signal.SIG_IGN
    return (signal.SIGTERM, signal.SIGINT) if keep_int else (signal.SIGTERM,)


async def _record(args: argparse.Namespace) -> int:
    from companion.link import Link, LinkConfig
    from companion.tlog import TlogWriter

    streams: tuple[Any, ...] = ()
    if args.airframe:
        from companion.profile import load_profile
        from companion.service import ServiceConfig

        prof = load_profile(args.airframe)
        streams = ServiceConfig(args.connection, prof, prof, (), Path()).link_config().streams
    out = Path(args.out)
    if out.is_dir() or not out.parent.is_dir():
        raise ConfigError(f"--out {out}: expected a file path in an existing folder")
    frames: list[bytes] = []
    written = 0
    t_end = None if args.duration is None else time.monotonic() + args.duration
    loop = asyncio.get_running_loop()
    task = asyncio.current_task()
    assert task is not None
    stops = _stop_signals()
    for sig in stops:
        loop.add_signal_handler(sig, task.cancel)
    with TlogWriter(out) as writer:
        try:
            async with Link(LinkConfig(args.connection, streams=streams)) as link:
                link.tap = frames
                print(f"recording {args.connection} into {out}" +
                      ("" if args.duration is None else f" for {args.duration:g} s"), file=sys.stderr)
                while t_end is None or time.monotonic() < t_end:
                    await asyncio.sleep(0.1)
                    now_us = time.time_ns() // 1000  # a tlog stamps frames with the wall clock
                    for f in frames:
                        writer.write_raw(now_us, f)
                    written += len(frames)
                    frames.clear()
                    link.pending_messages()  # the link keeps its queue bounded anyway
        except (KeyboardInterrupt, asyncio.CancelledError):
            pass
        finally:
            for sig in stops:
                loop.remove_signal_handler(sig)
        for f in frames:
            writer.write_raw(time.time_ns() // 1000, f)
        written += len(frames)
    print(json.dumps({"event": "recorded", "frames": written, "out": str(out)}))
    return 0
