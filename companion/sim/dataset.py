"""Training datasets on disk: simulated raw telemetry plus labels, one file per scenario.

A dataset is a folder::

    DIR/
      manifest.json           what is in it (below)
      sdp-s00003.npz          one scenario run: scenario name with '+' as '_', seed
      sdp_wind-s00003.npz
      ...

``manifest.json``::

    {"format": "companion-sim-dataset", "version": 1,
     "airframe": "qdrone-base", "profile_path": "airframes/qdrone-base.yaml",
     "profile_sha256": "…", "duration_s": 20.0, "rate_hz": 1000.0,
     "entries": [{"file": "sdp-s00003.npz", "scenario": "sdp", "seed": 3,
                  "label_kind": "sdp", "labels_ms": [[56943, 57625]],
                  "boot_offset_us": 53907351, "messages": {"attitude": 5000, …},
                  "events": [{"kind": "sdp", "start_ms": …, "end_ms": …, "params": {…},
                              "pulls_ms": [[…, …]]}, …]}, …]}

Each ``.npz`` (compressed, no pickled objects) holds the raw telemetry exactly as the
messages carry it, one array per message field, so training runs the same feature path the
service runs on live messages:

* ``<stream>/<field>`` for the streams ``heartbeat``, ``attitude``, ``local_position_ned``,
  ``highres_imu``, ``servo_output_raw``, ``position_target_local_ned`` and their MAVLink field
  names (``attitude/time_boot_ms``, ``attitude/roll``, …, ``highres_imu/time_usec``,
  ``servo_output_raw/servo`` with shape (m, 16)); timestamps and integers int64, values
  float32 (what MAVLink carries);
* ``<stream>/arrival_us`` (int64): when each message arrived, on the boot clock;
* ``<stream>/order`` (int64): each message's position in the merged arrival order;
* ``labels/start_ms``, ``labels/end_ms`` (int64): the labelled interactions, time_boot_ms;
* ``meta/json``: the entry's description (as in the manifest) as a JSON string.

:func:`load_messages` turns a file back into the ``(arrival_us, message)`` list the simulator
produced, message for message.
"""

from __future__ import annotations

import hashlib
import json
import numbers
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion.errors import DatasetError, ScenarioError
from companion.messages import Message
from companion.profile import Profile
from companion.sim.scenarios import SimResult, check_options, simulate
from companion.sim.sensors import STREAMS, Stream, messages_from_streams

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "DatasetError",
    "Entry",
    "Manifest",
    "entry_file",
    "load_messages",
    "load_streams",
    "read_manifest",
    "save_result",
    "write_dataset",
]

FORMAT = "companion-sim-dataset"
FORMAT_VERSION = 1
MAX_JOBS = 256


@dataclass(frozen=True, slots=True)
class Entry:
    """One scenario run of a dataset (a line of the manifest)."""

    file: str
    scenario: str
    seed: int
    label_kind: str | None
    labels_ms: tuple[tuple[int, int], ...]
    boot_offset_us: int
    messages: dict[str, int]
    events: tuple[dict[str, Any], ...]


@dataclass(frozen=True, slots=True)
class Manifest:
    """What a dataset folder holds."""

    version: int
    airframe: str
    profile_path: str
    profile_sha256: str
    duration_s: float
    rate_hz: float
    entries: tuple[Entry, ...]


def entry_file(scenario: str, seed: int) -> str:
    """The file name of one scenario run."""
    return f"{scenario.replace('+', '_')}-s{seed:05d}.npz"


def save_result(path: str | Path, result: SimResult) -> None:
    """Write one simulated scenario as a compressed ``.npz`` (format in the module docstring)."""
    arrays: dict[str, np.ndarray[Any, Any]] = {}
    for name, st in result.streams.items():
        for field, values in st.fields.items():
            arrays[f"{name}/{field}"] = values
        arrays[f"{name}/arrival_us"] = st.arrival_us
        arrays[f"{name}/order"] = st.order
    d = result.describe()
    arrays["labels/start_ms"] = np.asarray([a for a, _ in d["labels_ms"]], dtype=np.int64)
    arrays["labels/end_ms"] = np.asarray([b for _, b in d["labels_ms"]], dtype=np.int64)
    arrays["meta/json"] = np.asarray(json.dumps(d))
    try:
        with open(path, "wb") as f:
            np.savez_compressed(f, **arrays)  # type: ignore[arg-type]
    except OSError as exc:
        raise DatasetError(path, f"cannot write: {exc.strerror or exc}") from exc


def load_streams(path: str | Path) -> dict[str, Stream]:
    """The telemetry streams of one ``.npz`` scenario file."""
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise DatasetError(path, f"cannot read the scenario file: {exc}") from exc
    streams: dict[str, Stream] = {}
    for name in STREAMS:
        prefix = f"{name}/"
        keys = [k for k in data if k.startswith(prefix)]
        if not keys:
            continue
        if f"{prefix}arrival_us" not in data or f"{prefix}order" not in data:
            raise DatasetError(path, f"stream {name!r} has no arrival_us or order array")
        fields = {k[len(prefix):]: data[k] for k in keys if k[len(prefix):] not in ("arrival_us", "order")}
        streams[name] = Stream(name, fields, data[f"{prefix}arrival_us"].astype(np.int64),
                               data[f"{prefix}order"].astype(np.int64))
    return streams


def load_messages(folder: str | Path, entry: Entry | str) -> list[tuple[int, Message]]:
    """The ``(arrival_us, message)`` list of one entry (or file name), in arrival order."""
    name = entry.file if isinstance(entry, Entry) else entry
    path = Path(folder) / name
    try:
        return messages_from_streams(load_streams(path))
    except (KeyError, TypeError, IndexError) as exc:
        raise DatasetError(path, f"malformed stream arrays: {exc}") from exc


def read_manifest(folder: str | Path) -> Manifest:
    """Read and check ``manifest.json`` of a dataset folder."""
    path = Path(folder) / "manifest.json"
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise DatasetError(path, f"cannot read: {exc.strerror or exc}") from exc
    except json.JSONDecodeError as exc:
        raise DatasetError(path, f"not valid JSON: {exc}") from exc
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise DatasetError(path, f"expected a {FORMAT!r} manifest")
    if raw.get("version") != FORMAT_VERSION:
        raise DatasetError(path, f"version {raw.get('version')!r}; this code reads version {FORMAT_VERSION}")
    try:
        entries = tuple(_entry(e) for e in raw["entries"])
        return Manifest(
            version=int(raw["version"]), airframe=str(raw["airframe"]),
            profile_path=str(raw["profile_path"]), profile_sha256=str(raw["profile_sha256"]),
            duration_s=float(raw["duration_s"]), rate_hz=float(raw["rate_hz"]), entries=entries,
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise DatasetError(path, f"malformed manifest: {exc!r}") from exc


def write_dataset(
    out: str | Path,
    profile: Profile,
    scenarios: Sequence[str],
    seeds: Sequence[int],
    *,
    duration_s: float = 20.0,
    rate_hz: float = 1000.0,
    jobs: int = 1,
    overwrite: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> Manifest:
    """Simulate every (scenario, seed) on ``profile`` into the folder ``out``.

    The folder is created; an existing non-empty one is refused unless ``overwrite``, and so
    is a path that exists but is not a folder (:class:`DatasetError`). Every scenario and
    option is checked before the folder is touched (:class:`ScenarioError`: an unknown
    scenario, a bad duration or rate, a negative seed, a (scenario, seed) given twice, no
    scenario or no seed at all, ``jobs`` not 1 to :data:`MAX_JOBS`).
    ``jobs`` > 1 runs scenarios in that many processes (the result does not depend on it).
    ``progress(done, total)`` is called after each scenario.
    """
    work = _plan(scenarios, seeds, duration_s, rate_hz, jobs)
    folder = Path(out)
    try:
        if folder.exists():
            if not folder.is_dir():
                raise DatasetError(folder, "exists and is not a folder; expected a new or empty folder")
            if not overwrite and any(folder.iterdir()):
                raise DatasetError(folder, "exists and is not empty; expected a new folder (or overwrite)")
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DatasetError(folder, f"cannot create: {exc.strerror or exc}") from exc
    args = [(profile, s, seed, duration_s, rate_hz, str(folder)) for s, seed in work]
    described: list[dict[str, Any]] = []
    if jobs > 1 and len(args) > 1:
        pool = ProcessPoolExecutor(max_workers=min(jobs, len(args)))
        try:
            for i, d in enumerate(pool.map(_one_in_pool, args)):
                described.append(d)
                if progress is not None:
                    progress(i + 1, len(args))
        except _PoolError as exc:
            pool.shutdown(wait=True, cancel_futures=True)
            raise exc.error() from None
        except BrokenProcessPool as exc:
            pool.shutdown(wait=True, cancel_futures=True)
            raise DatasetError(folder, f"a worker process ended abruptly (out of memory?): {exc}") from exc
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        pool.shutdown(wait=True)
    else:
        for i, a in enumerate(args):
            described.append(_one(a))
            if progress is not None:
                progress(i + 1, len(args))
    manifest = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "airframe": profile.name,
        "profile_path": profile.path,
        "profile_sha256": _profile_hash(profile),
        "duration_s": duration_s,
        "rate_hz": rate_hz,
        "entries": described,
    }
    path = folder / "manifest.json"
    tmp = folder / "manifest.json.tmp"
    try:
        tmp.write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
        os.replace(tmp, path)
    except OSError as exc:
        raise DatasetError(path, f"cannot write: {exc.strerror or exc}") from exc
    return read_manifest(folder)


def _plan(scenarios: Sequence[str], seeds: Sequence[int], duration_s: float, rate_hz: float,
          jobs: int) -> list[tuple[str, int]]:
    """The (scenario, seed) runs of a dataset, every option checked (:class:`ScenarioError`)."""
    if isinstance(scenarios, str):
        raise ScenarioError(f"scenarios={scenarios!r}: expected a list of scenario names, not one string")
    if len(scenarios) == 0:
        raise ScenarioError("no scenarios: expected at least one scenario name")
    if len(seeds) == 0:
        raise ScenarioError("no seeds: expected at least one seed")
    if isinstance(jobs, bool) or not isinstance(jobs, numbers.Integral) or not 1 <= jobs <= MAX_JOBS:
        raise ScenarioError(f"jobs={jobs!r}: expected 1 to {MAX_JOBS} processes")
    for s in dict.fromkeys(scenarios):
        check_options(s, 0, duration_s=duration_s, rate_hz=rate_hz)
    for seed in dict.fromkeys(seeds):
        check_options(scenarios[0], seed, duration_s=duration_s, rate_hz=rate_hz)
    work = [(s, int(seed)) for s in scenarios for seed in seeds]
    files: dict[str, tuple[str, int]] = {}
    for s, seed in work:
        name = entry_file(s, seed)
        if name in files:
            raise ScenarioError(f"scenario {s!r} with seed {seed} is given twice (file {name}); "
                                "expected each scenario and each seed once")
        files[name] = (s, seed)
    return work


class _PoolError(Exception):
    """A :class:`DatasetError` or :class:`ScenarioError` of a worker process, in a form that
    pickles (``DatasetError(path, reason)`` does not survive the trip back by itself)."""

    def __init__(self, kind: str, path: str, reason: str) -> None:
        super().__init__(kind, path, reason)
        self.kind, self.path, self.reason = kind, path, reason

    def error(self) -> DatasetError | ScenarioError:
        if self.kind == "dataset":
            return DatasetError(self.path, self.reason)
        return ScenarioError(self.reason)


def _one_in_pool(a: tuple[Profile, str, int, float, float, str]) -> dict[str, Any]:
    try:
        return _one(a)
    except DatasetError as exc:
        raise _PoolError("dataset", exc.path, exc.reason) from None
    except ScenarioError as exc:
        raise _PoolError("scenario", "", str(exc)) from None


def _one(a: tuple[Profile, str, int, float, float, str]) -> dict[str, Any]:
    profile, scenario, seed, duration_s, rate_hz, folder = a
    result = simulate(profile, scenario, seed, duration_s=duration_s, rate_hz=rate_hz)
    name = entry_file(scenario, seed)
    save_result(Path(folder) / name, result)
    d = result.describe()
    return {"file": name, "scenario": scenario, "seed": seed, "label_kind": d["label_kind"],
            "labels_ms": d["labels_ms"], "boot_offset_us": d["boot_offset_us"],
            "messages": d["messages"], "events": d["events"]}


def _entry(e: dict[str, Any]) -> Entry:
    kind = e["label_kind"]
    return Entry(
        file=str(e["file"]), scenario=str(e["scenario"]), seed=int(e["seed"]),
        label_kind=None if kind is None else str(kind),
        labels_ms=tuple((int(a), int(b)) for a, b in e["labels_ms"]),
        boot_offset_us=int(e["boot_offset_us"]),
        messages={str(k): int(v) for k, v in e["messages"].items()},
        events=tuple(dict(x) for x in e["events"]),
    )


def _profile_hash(profile: Profile) -> str:
    try:
        data = Path(profile.path).read_bytes()
    except OSError:
        data = repr(profile).encode()
    return hashlib.sha256(data).hexdigest()
