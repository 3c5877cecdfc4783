"""The service's status file, and ``companion health``: is the service alive and well?

The running service rewrites one small JSON file every second (:func:`write_status`):
whatever it reports (``healthy``, ``state``, a ``reason`` or ``<part>_healthy`` flags saying
what is wrong, counters), plus ``updated_mono_s`` (``time.monotonic()``), ``pid`` and
``boot_id``. ``companion health`` (:func:`check_status`) is the probe for Docker's
``HEALTHCHECK``, a monitoring agent or a person: exit status 0 and one line when the file is
fresh and says healthy, else 1 and one line saying why not. ``python -m companion.health`` is
the same probe without the rest of the CLI: 0.05 s instead of 1.5 s of CPU on an x86 desktop
(more on a Raspberry Pi), which matters for a container health check run every 10 s.

Freshness is measured on ``CLOCK_MONOTONIC``, which on Linux is one clock for every process
of a boot (containers included) and never jumps with NTP or GPS time; the boot id guards
against a file left from an earlier boot, when the monotonic clock started again.

Where the file lives (:func:`default_status_path`): ``$HANDOVER_STATUS_FILE``, else
``$RUNTIME_DIRECTORY/status.json`` when systemd sets ``RuntimeDirectory=``, else
``/run/handover-companion/status.json``, which is the unit's folder too. It is runtime state:
on tmpfs, gone at reboot, removed when the unit stops.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["DEFAULT_STATUS_FILE", "check_status", "default_status_path", "main", "register", "write_status"]

DEFAULT_STATUS_FILE = Path("/run/handover-companion/status.json")
_BOOT_ID = Path("/proc/sys/kernel/random/boot_id")


def default_status_path(env: Mapping[str, str] | None = None) -> Path:
    """Where ``companion run`` writes its status: the same rule, so the probe finds it.

    ``$HANDOVER_STATUS_FILE`` if set (the container sets it), else ``status.json`` in the first
    folder of ``$RUNTIME_DIRECTORY`` (systemd), else :data:`DEFAULT_STATUS_FILE`, which is the
    systemd unit's file too, for an operator's shell.
    """
    environ = os.environ if env is None else env
    if environ.get("HANDOVER_STATUS_FILE"):
        return Path(environ["HANDOVER_STATUS_FILE"])
    first = environ.get("RUNTIME_DIRECTORY", "").split(":")[0]  # systemd joins several with ':'
    return Path(first) / "status.json" if first else DEFAULT_STATUS_FILE


def _boot_id() -> str | None:
    try:
        return _BOOT_ID.read_text().strip() or None
    except OSError:  # not Linux, or /proc hidden
        return None


def write_status(path: str | Path, status: Mapping[str, Any]) -> None:
    """Replace the status file at ``path`` atomically with ``status`` plus the freshness fields.

    Readers see the old file or the new one, never a part. The file is readable by everyone
    who can reach its folder (it holds no secret), so an operator needs no sudo to check.
    Raises ``OSError`` when the folder cannot be written, ``TypeError``/``ValueError`` when
    ``status`` is not JSON-serialisable; nothing is left behind in either case.
    """
    target = Path(path)
    record = {**status, "updated_mono_s": time.monotonic(), "pid": os.getpid(), "boot_id": _boot_id()}
    text = json.dumps(record, sort_keys=True) + "\n"
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            os.fchmod(f.fileno(), 0o644)
            f.write(text)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def check_status(path: str | Path, max_age_s: float) -> tuple[bool, str]:
    """``(True, summary)`` when the status file is fresh and healthy, else ``(False, why not)``.

    Fresh means written by this boot less than ``max_age_s`` seconds ago on the monotonic
    clock. Unhealthy: missing, unreadable, not a status object, stale, from an earlier boot,
    or its ``healthy`` field is not ``true``.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        return False, f"{p}: no status file: the service is not running (or has not started yet)"
    except OSError as exc:
        return False, f"{p}: cannot read the status file: {exc.strerror or exc}"
    try:
        record = json.loads(text)
    except ValueError as exc:
        return False, f"{p}: corrupt status file: not JSON ({exc})"
    if not isinstance(record, dict):
        return False, f"{p}: corrupt status file: expected a JSON object, got {type(record).__name__}"
    updated = record.get("updated_mono_s")
    if isinstance(updated, bool) or not isinstance(updated, int | float) or not math.isfinite(updated):
        return False, f"{p}: corrupt status file: updated_mono_s: expected a number, got {updated!r}"
    healthy = record.get("healthy")
    if not isinstance(healthy, bool):
        return False, f"{p}: corrupt status file: healthy: expected true or false, got {healthy!r}"
    boot, ours = record.get("boot_id"), _boot_id()
    if boot and ours and boot != ours:
        return False, f"{p}: stale: written before the last reboot (the service has not run since)"
    age = time.monotonic() - updated
    if age > max_age_s:
        return False, (f"{p}: stale: last updated {age:.1f} s ago (limit {max_age_s:g} s): "
                       "the service is hung or has stopped")
    if age < -1.0:  # no boot id to compare: a monotonic time from the future is an earlier boot's
        return False, f"{p}: stale: written on another boot (updated_mono_s is {-age:.0f} s ahead)"
    state = record.get("state", "?")
    if not healthy:
        failing = [k for k, v in sorted(record.items()) if k.endswith("_healthy") and v is False]
        reason = record.get("reason") or (", ".join(f"{k} false" for k in failing) or "no reason given")
        reason = " ".join(str(reason).split())
        return False, f"unhealthy (state {state}): {reason}"
    return True, f"healthy (state {state}), updated {max(age, 0.0):.1f} s ago"


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text}")
    return v


def _hz(v: object) -> str:
    return f"{v:g} Hz" if isinstance(v, int | float) and not isinstance(v, bool) else "? Hz"


def stream_lines(record: Mapping[str, Any]) -> list[str]:
    """One line per stream of a status record: the rate asked for, the rate delivered (on the
    autopilot's clock) and what the detector needs, e.g. ``ATTITUDE: asked 250 Hz, delivered
    131.2 Hz, needs 50 Hz``."""
    streams = record.get("streams")
    if not isinstance(streams, Mapping):
        return []
    out = []
    for name, s in sorted(streams.items()):
        if not isinstance(s, Mapping):
            continue
        need = s.get("needed_hz")
        line = f"{name}: asked {_hz(s.get('asked_hz'))}, delivered {_hz(s.get('rate_hz'))}, " + (
            "optional" if need is None else f"needs {_hz(need)}")
        if s.get("missing"):
            line += ", missing"
        out.append(line)
    return out


def _cmd_health(args: argparse.Namespace) -> int:
    ok, line = check_status(args.status_file, args.max_age)
    print(line)
    if args.streams:
        try:
            record = json.loads(Path(args.status_file).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            record = {}
        for s in stream_lines(record if isinstance(record, dict) else {}):
            print("  " + s)
    return 0 if ok else 1


_DESCRIPTION = ("Read the running service's status file and say in one line whether it is fresh and "
                "healthy: exit status 0 if so, 1 if not (for Docker HEALTHCHECK, monitoring, or a person).")


def _arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--status-file", type=Path, default=default_status_path(),
                   help="the status file the service writes (default: %(default)s; from "
                        "$HANDOVER_STATUS_FILE or $RUNTIME_DIRECTORY when set)")
    p.add_argument("--max-age", type=_positive, default=5.0, metavar="S",
                   help="older than this many seconds is stale (default %(default)g)")
    p.add_argument("--streams", action="store_true",
                   help="also a line per stream: the rate asked for, delivered, and what the detector needs")
    p.set_defaults(func=_cmd_health)


def register(subparsers: argparse._SubParsersAction[Any]) -> None:
    """Add ``companion health [--status-file PATH] [--max-age S]``: exit 0 healthy, 1 not."""
    _arguments(subparsers.add_parser(
        "health", help="is the running service healthy? exit 0 if so, 1 with the reason if not",
        description=_DESCRIPTION))


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m companion.health``: the same check without loading the rest of the CLI.

    ``companion health`` builds every subcommand's parser, which imports numpy and scipy
    (about 1.5 s of CPU on an x86 desktop); a probe run every few seconds on a Pi should not.
    """
    p = argparse.ArgumentParser(prog="python -m companion.health", description=_DESCRIPTION)
    _arguments(p)
    args = p.parse_args(argv)
    return _cmd_health(args)


if __name__ == "__main__":
    raise SystemExit(main())
