"""Fuzzing: the link's byte parser and the whole detection path, for a given time.

    .venv/bin/python bench/fuzz.py [--seconds 600] [--seed 1] [--only parser,path,bytes]
    .venv/bin/python bench/fuzz.py --only path --repro SEED     # one iteration, with its traceback

Three fuzzers share the time, each iteration drawn from its own seed (``seed * 1_000_003 + i``),
so any iteration can be run again alone with ``--repro``:

``parser``  :class:`companion.link.Parser` fed arbitrary bytes and mutated valid MAVLink 1 and
            2 frames (signed and unsigned, several senders, unknown ids): bit flips, byte
            changes, changed length bytes, message ids and flags, truncated, duplicated,
            swapped and deleted frames, garbage and runs of start bytes between them, a signing
            parser fed unsigned frames; in chunks of every size (empty ones too). After every
            chunk: no exception, at most ``MAX_FRAME_LEN`` bytes held back, and the counts add
            up (every byte fed is an accepted frame's, garbage, or held back). Measured, not
            required: how many untouched frames beside the garbage are lost (clean frames of
            another sender are fed last, so that none is merely still awaited).
``path``    :class:`companion.interaction.DetectionPath` (f550-hexa, base qdrone-base, model
            models/sdp) fed a simulated hover (no interaction) whose messages are mutated:
            fields set to NaN, ±inf, values no sensor gives (10⁶, 10³⁰, 3.4·10³⁸, 10³⁰⁰),
            subnormal or zero values, timestamps set to 0, 2³²−1, 2⁶⁴−1, random values, jumps
            back and forth (one message, or every one from there on), messages dropped,
            duplicated, reordered, from another sender, a stream cut for up to 400 messages,
            servo outputs and position targets with random contents; three times in four from
            once hover is declared, where the detector runs. Pulls come as in the service (when
            a detector step is due) or after every 16 to 512 messages.
``bytes``   the same hover, mutated the same way where the wire can carry it (float32 fields,
            integer fields in their wire range), encoded with :class:`companion.link.Encoder`,
            the bytes corrupted (bit flips, garbage, cuts), parsed in random chunks and pushed
            into a DetectionPath: the live service's path from datagram to decision.

The criteria: no exception anywhere, and no detection: the stream is a hover with no person,
and corruption is not a pull. What is left out on purpose, as pull-like: plausible values held
wrong (a z a metre off for a while is what a pull looks like). The mutated messages are single
ones, at rates from 1 in 2000 to 1 in 20. The path fuzzer's first iteration is the clean hover,
and ``main`` first runs a clean pull (``sdp``) as a control that must be detected, so a
detection would be counted if one fired. The summary table ends the run; the exit status is 1
when an exception, a broken invariant or a detection was seen.

Found so far: a position sample with z = 10⁶ m followed 0.6 s later by an IMU sample with
xacc = −10³⁰⁰ made the detector fire; the aligner now drops values beyond physical limits
(:data:`companion.resample.LIMITS`). See docs/reliability.md, "Fuzzing".

tests/test_fuzz.py runs each fuzzer for a few seconds.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import random
import sys
import time
import traceback
import warnings
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from companion import link  # noqa: E402
from companion.interaction import DetectionPath  # noqa: E402
from companion.messages import (  # noqa: E402
    Attitude,
    CommandAck,
    CommandLong,
    Heartbeat,
    HighresImu,
    LocalPositionNed,
    Message,
    PositionTargetLocalNed,
    Received,
    ServoOutputRaw,
    SetPositionTargetLocalNed,
    StatusText,
)
from companion.model import load_model  # noqa: E402
from companion.profile import load_profile  # noqa: E402
from companion.sim.scenarios import simulate  # noqa: E402

AIRFRAME = ROOT / "airframes" / "f550-hexa.yaml"
BASE = ROOT / "airframes" / "qdrone-base.yaml"
MODEL = ROOT / "models" / "sdp"
HOVER_S = 12.0  # each hover stream: hover is declared after about 2 s, the rest is watched
HOVER_SEEDS = (1, 2, 3)
KEY = bytes(range(32))  # a signing key for the signed frames
# valid frames longer than any frame, fed last: they settle a frame whose end is still awaited
FLUSH = b"".join(link.Encoder(250, 250).encode(Heartbeat(6, 8, 0, 0, 4)) for _ in range(16))

MODELLED = (Heartbeat, Attitude, LocalPositionNed, ServoOutputRaw, PositionTargetLocalNed, HighresImu,
            CommandLong, CommandAck, StatusText, SetPositionTargetLocalNed)
FLOAT_FIELDS: dict[type, tuple[str, ...]] = {
    Attitude: ("roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed"),
    LocalPositionNed: ("x", "y", "z", "vx", "vy", "vz"),
    HighresImu: ("xacc", "yacc", "zacc", "xgyro", "ygyro", "zgyro"),
    PositionTargetLocalNed: ("x", "y", "z", "vx", "vy", "vz"),
}
U32, U64 = 2**32 - 1, 2**64 - 1
FLOAT32_MAX = 3.4028234663852886e38
# values the wire can carry (float32) and values only a broken caller could pass
WIRE_SPECIALS = (math.nan, math.inf, -math.inf, FLOAT32_MAX, -FLOAT32_MAX, 1e-45, -0.0, 0.0, 1e6, -1e6)
SPECIALS = (*WIRE_SPECIALS, 1e300, -1e300, 5e-324, 1e30, -1e30)


@dataclass
class Tally:
    """What one fuzzer did."""

    name: str
    iterations: int = 0
    bytes: int = 0
    messages: int = 0
    exceptions: int = 0
    violations: int = 0  # broken invariants (buffer bound, counts)
    detections: int = 0
    seconds: float = 0.0
    notes: Counter[str] = field(default_factory=Counter)
    failures: list[str] = field(default_factory=list)  # the first few, with their seeds

    @property
    def ok(self) -> bool:
        return self.exceptions == 0 and self.violations == 0 and self.detections == 0

    def fail(self, seed: int, what: str) -> None:
        if len(self.failures) < 10:
            self.failures.append(f"seed {seed}: {what}")


# ------------------------------------------------------------------------------ frames, bytes


def _random_message(rng: random.Random) -> Message:
    """A modelled message with random values that fit the wire."""
    def f() -> float:
        return rng.choice((rng.uniform(-10, 10), rng.gauss(0, 1e3), *WIRE_SPECIALS))

    kind = rng.randrange(8)
    t32 = rng.choice((0, U32, rng.randrange(U32 + 1)))
    if kind == 0:
        return Heartbeat(rng.randrange(256), rng.randrange(256), rng.randrange(256), rng.randrange(U32 + 1),
                         rng.randrange(256))
    if kind == 1:
        return Attitude(t32, *(f() for _ in range(6)))
    if kind == 2:
        return LocalPositionNed(t32, *(f() for _ in range(6)))
    if kind == 3:
        return HighresImu(rng.choice((0, U64, rng.randrange(U64 + 1))), *(f() for _ in range(6)))
    if kind == 4:
        return ServoOutputRaw(t32, rng.randrange(256), tuple(rng.randrange(65536) for _ in range(16)))
    if kind == 5:
        return PositionTargetLocalNed(t32, rng.randrange(256), rng.randrange(65536), *(f() for _ in range(6)))
    if kind == 6:
        return CommandAck(rng.randrange(65536), rng.randrange(256))
    text = "".join(chr(rng.randrange(32, 127)) for _ in range(rng.randrange(60)))
    return StatusText(rng.randrange(256), text)


def _v1(frame: bytes) -> bytes | None:
    """The same message as a MAVLink 1 frame (None for a message id above 255)."""
    mav = mavlink2.MAVLink(None, srcSystem=frame[5], srcComponent=frame[6])
    msg = mav.decode(bytearray(frame))
    if msg.get_msgId() > 255:
        return None
    return bytes(msg.pack(mav, force_mavlink1=True))


def _unknown_id_frame(rng: random.Random) -> bytes:
    """A well-formed MAVLink 2 frame of a message id no dialect here knows."""
    payload = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 60)))
    while True:
        msg_id = rng.randrange(1 << 24)
        if msg_id not in mavlink2.mavlink_map:
            break
    body = bytes([len(payload), 0, 0, rng.randrange(256), 1, 1]) + msg_id.to_bytes(3, "little") + payload
    crc: int = mavlink2.x25crc(body + b"\x00").crc
    return bytes([link.MAGIC_V2]) + body + crc.to_bytes(2, "little")


def _valid_frames(rng: random.Random, n: int) -> list[bytes]:
    encoders = [link.Encoder(1, 1), link.Encoder(rng.randrange(256), rng.randrange(256)),
                link.Encoder(1, 1, signing_key=KEY)]
    out: list[bytes] = []
    for _ in range(n):
        kind = rng.random()
        if kind < 0.05:
            out.append(_unknown_id_frame(rng))
            continue
        frame = rng.choice(encoders).encode(_random_message(rng))
        if kind < 0.25:
            v1 = _v1(frame)
            if v1 is not None:
                frame = v1
        out.append(frame)
    return out


def _mutate_frame(rng: random.Random, frame: bytes) -> bytes:
    b = bytearray(frame)
    what = rng.randrange(9)
    if what == 0:  # bit flips
        for _ in range(rng.randint(1, 4)):
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
    elif what == 1:  # the length byte
        b[1] = rng.choice((0, 255, (b[1] + rng.choice((-1, 1))) % 256, rng.randrange(256)))
    elif what == 2 and b[0] == link.MAGIC_V2:  # the message id
        b[7:10] = rng.randrange(1 << 24).to_bytes(3, "little")
    elif what == 2:
        b[5] = rng.randrange(256)
    elif what == 3 and b[0] == link.MAGIC_V2:  # the incompat flags: signed, or garbage
        b[2] = rng.choice((b[2] ^ 1, rng.randrange(256)))
    elif what == 4:  # truncated
        del b[rng.randrange(len(b)):]
    elif what == 5:  # the other start byte
        b[0] = link.MAGIC_V1 if b[0] == link.MAGIC_V2 else link.MAGIC_V2
    elif what == 6:  # random bytes over a stretch
        i = rng.randrange(len(b))
        for j in range(i, min(len(b), i + rng.randint(1, 8))):
            b[j] = rng.randrange(256)
    elif what == 7:  # the checksum
        b[-1] ^= rng.randrange(1, 256)
    else:  # extended: random bytes after it
        b += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 20)))
    return bytes(b)


def _garbage(rng: random.Random) -> bytes:
    kind = rng.randrange(4)
    n = rng.randrange(1, 400)
    if kind == 0:
        return bytes(rng.randrange(256) for _ in range(n))
    if kind == 1:  # start bytes everywhere
        return bytes(rng.choice((link.MAGIC_V1, link.MAGIC_V2, rng.randrange(256))) for _ in range(n))
    if kind == 2:
        return bytes([rng.choice((link.MAGIC_V1, link.MAGIC_V2))]) * n
    return bytes(n)


def _corrupt_bytes(rng: random.Random, data: bytes, rate: float) -> bytes:
    """Bit flips at ``rate`` per byte, and a few cuts and inserted garbage."""
    b = bytearray(data)
    for _ in range(int(len(b) * rate) + (rng.random() < len(b) * rate % 1)):
        i = rng.randrange(len(b))
        b[i] ^= 1 << rng.randrange(8)
    for _ in range(rng.randrange(3)):
        if not b:
            break
        i = rng.randrange(len(b))
        if rng.random() < 0.5:
            del b[i : i + rng.randrange(1, 300)]
        else:
            b[i:i] = _garbage(rng)
    return bytes(b)


def _chunks(rng: random.Random, data: bytes,
            sizes: Sequence[int] = (1, 7, 64, 300, 4096, 65536)) -> list[bytes]:
    """``data`` cut in chunks of random sizes up to one of ``sizes`` (empty ones too)."""
    out: list[bytes] = []
    i = 0
    big = rng.choice(sizes)
    while i < len(data):
        n = rng.choice((0, 1, rng.randint(1, big)))
        out.append(data[i : i + n])
        i += n
    return out


def fuzz_parser(seconds: float, seed: int = 1, *, repro: int | None = None, at_least: int = 1) -> Tally:
    """Arbitrary and mutated bytes into :class:`companion.link.Parser` (see the module doc)."""
    tally = Tally("parser")
    started = time.perf_counter()
    for i, it_seed in _seeds(seed, seconds, repro, started, at_least):
        rng = random.Random(it_seed)
        frames = _valid_frames(rng, rng.randrange(1, 40))
        pieces: list[bytes] = []
        clean: list[bytes] = []
        mode = rng.randrange(4)
        if mode == 0:  # arbitrary bytes only
            pieces = [_garbage(rng) for _ in range(rng.randint(1, 10))]
        else:
            for fr in frames:
                r = rng.random()
                if r < 0.15 * mode:
                    pieces.append(_mutate_frame(rng, fr))
                elif r < 0.2 * mode:
                    pieces.append(_garbage(rng))
                    pieces.append(fr)
                    clean.append(fr)
                elif r < 0.22 * mode:
                    pieces.extend((fr, fr))  # duplicated
                    clean.extend((fr, fr))
                else:
                    pieces.append(fr)
                    clean.append(fr)
            if rng.random() < 0.3:  # a few frames swapped
                for _ in range(rng.randint(1, 3)):
                    a, b = rng.randrange(len(pieces)), rng.randrange(len(pieces))
                    pieces[a], pieces[b] = pieces[b], pieces[a]
        data = b"".join(pieces)
        if mode == 3 and data:  # and corrupted at the byte level on top
            data = _corrupt_bytes(rng, data, rng.choice((1e-4, 1e-3, 1e-2)))
            clean = []
        signing = rng.random() < 0.2
        parser = link.Parser(signing_key=KEY if signing else None)
        parser.frames = []
        fed = got = 0
        prev = parser.stats
        try:
            # then clean frames of another sender: a frame still waiting for its end is settled
            for chunk in [*_chunks(rng, data), FLUSH]:
                out = parser.feed(chunk)
                fed += len(chunk)
                got += len(out)
                st = parser.stats
                accepted = sum(len(f) for f in parser.frames)
                broken = []
                if parser.buffered > link.MAX_FRAME_LEN:
                    broken.append(f"{parser.buffered} bytes held back (> MAX_FRAME_LEN {link.MAX_FRAME_LEN})")
                if st.frames != st.messages + st.other + st.unknown_id:
                    broken.append(f"frames {st.frames} != messages + other + unknown_id")
                if st.garbage_bytes + parser.buffered + accepted != fed:
                    broken.append(f"garbage {st.garbage_bytes} + held {parser.buffered} + frames {accepted} "
                                  f"!= {fed} bytes fed")
                if st.messages != got:
                    broken.append(f"stats.messages {st.messages} != {got} messages returned")
                if any(getattr(st, k) < getattr(prev, k) for k in ("frames", "corrupt", "garbage_bytes")):
                    broken.append("a count went down")
                for rx in out:
                    if not (isinstance(rx, Received) and isinstance(rx.message, MODELLED)
                            and 0 <= rx.system_id <= 255 and 0 <= rx.component_id <= 255):
                        broken.append(f"not a modelled message: {rx!r}")
                if broken:
                    tally.violations += 1
                    tally.fail(it_seed, "; ".join(broken))
                    if repro is not None:
                        print(f"iteration {i} (seed {it_seed}): {'; '.join(broken)}")
                    break
                prev = st
        except Exception as exc:  # the point: count and report, go on
            _exception(tally, it_seed, exc, repro)
        tally.iterations += 1
        tally.bytes += fed
        tally.messages += got
        tally.notes["corrupt frames"] += parser.stats.corrupt
        tally.notes["unsigned frames"] += parser.stats.unsigned
        tally.notes["unknown ids"] += parser.stats.unknown_id
        if clean and not signing:
            # the frames that were not touched and were not found again (as a multiset): what
            # the garbage around them cost
            left = Counter(parser.frames or [])
            for fr in clean:
                tally.notes["intact frames"] += 1
                if left[fr] > 0:
                    left[fr] -= 1
                else:
                    tally.notes["intact frames lost"] += 1
    tally.seconds = time.perf_counter() - started
    return tally


# ------------------------------------------------------------------------------ the detection path


@cache
def _hover(seed: int, scenario: str = "hover", duration_s: float = HOVER_S) -> tuple[Message, ...]:
    """A simulated flight of the airframe (messages in arrival order)."""
    result = simulate(load_profile(AIRFRAME), scenario, seed, duration_s=duration_s)
    return tuple(m for _, m in result.messages)


@cache
def _setup() -> tuple[Any, Any, Any]:
    return load_profile(AIRFRAME), load_profile(BASE), load_model(MODEL)


def new_path() -> DetectionPath:
    air, base, model = _setup()
    return DetectionPath(air, base, [model])


def _time_field(m: Message) -> str | None:
    if isinstance(m, HighresImu | ServoOutputRaw):
        return "time_usec"
    if isinstance(m, Attitude | LocalPositionNed | PositionTargetLocalNed):
        return "time_boot_ms"
    return None


def _mutate_messages(rng: random.Random, msgs: Sequence[Message], *,
                     wire: bool) -> tuple[list[Message | _Foreign], Counter[str]]:
    """A mutated copy of ``msgs`` and how many of each mutation were made.

    ``wire``: only what MAVLink can carry (float32 values, integers in their field's range).
    Three times in four the mutations begin once hover has been declared (about 2 s in), where
    the detector runs; else from the first message.
    """
    first = 0 if rng.random() < 0.25 else int(len(msgs) * rng.uniform(0.25, 0.6))
    specials = WIRE_SPECIALS if wire else SPECIALS
    kinds = ["value", "time", "drop", "dup", "reorder", "sender", "cut", "servo", "target", "clock"]
    chosen = rng.sample(kinds, rng.randint(1, len(kinds)))
    rate = rng.choice((0.0005, 0.002, 0.01, 0.05))
    done: Counter[str] = Counter()
    out: list[Message] = []
    senders: list[int] = []  # 1 = the autopilot; another id for a foreign sender
    cut: tuple[type, int] | None = None  # (message type, messages left to drop)
    shift = 0  # "clock": every timestamp from here on moved by this many ms (0: the true clock)
    for index, m in enumerate(msgs):
        if cut is not None and isinstance(m, cut[0]):
            cut = (cut[0], cut[1] - 1) if cut[1] > 1 else None
            continue
        if shift:
            tf = _time_field(m)
            if tf is not None:
                t = getattr(m, tf) + (shift * (1000 if tf == "time_usec" else 1))
                m = dataclasses.replace(m, **{tf: t % (2**32 if tf == "time_boot_ms" or
                                                      isinstance(m, ServoOutputRaw) else 2**64)})
        sender = 1
        if index >= first and rng.random() < rate:
            k = rng.choice(chosen)
            done[k] += 1
            if k == "value" and type(m) in FLOAT_FIELDS:
                names = FLOAT_FIELDS[type(m)]
                changes = {n: rng.choice(specials) for n in rng.sample(names, rng.randint(1, len(names)))}
                m = dataclasses.replace(m, **changes)  # type: ignore[arg-type]
            elif k == "time" and (tf := _time_field(m)) is not None:
                t = getattr(m, tf)
                top = U32 if tf == "time_boot_ms" or isinstance(m, ServoOutputRaw) else U64
                unit = 1 if tf == "time_boot_ms" else 1000
                t = rng.choice((0, top, rng.randrange(top + 1), t + rng.randint(-500, 500) * unit,
                                t + rng.randint(1, 10_000_000) * unit, t - rng.randint(1, 10_000_000) * unit))
                m = dataclasses.replace(m, **{tf: min(top, max(0, t))})  # type: ignore[arg-type]
            elif k == "drop":
                continue
            elif k == "dup":
                out.append(m)
                senders.append(1)
            elif k == "reorder" and out:
                j = max(0, len(out) - rng.randint(1, 8))
                out.insert(j, m)
                senders.insert(j, 1)
                continue
            elif k == "sender":
                sender = rng.choice((0, 2, 255))
            elif k == "cut":
                cut = (type(m), rng.randint(1, 400))  # this stream lost for up to 1-3 s
                continue
            elif k == "servo" and isinstance(m, ServoOutputRaw):
                n = 16 if wire else rng.randint(0, 20)
                m = ServoOutputRaw(m.time_usec, rng.choice((0, 0, 1, 255)),
                                   tuple(rng.choice((0, 65535, rng.randrange(65536))) for _ in range(n)))
            elif k == "target" and isinstance(m, PositionTargetLocalNed):
                m = dataclasses.replace(m, type_mask=rng.randrange(65536),
                                        coordinate_frame=rng.randrange(256),
                                        z=rng.choice(specials))
            elif k == "clock":
                shift = rng.choice((0, -40_000, 3_600_000, -(2**31), 2**31, rng.randint(-10**6, 10**6)))
        out.append(m)
        senders.append(sender)
    return [m if s == 1 else _Foreign(s, m) for m, s in zip(out, senders, strict=True)], done


@dataclass(frozen=True)
class _Foreign:
    """A message from another sender (system id ``system_id``)."""

    system_id: int
    message: Message


def _received(m: Message | _Foreign) -> Received:
    if isinstance(m, _Foreign):
        return Received(m.system_id, 1, m.message)
    return Received(1, 1, m)


def _drive(path: DetectionPath, rng: random.Random, rxs: Sequence[Received]) -> int:
    """Push ``rxs``, pulling as the service does (when a step is due) or after every 16 to
    512 of them; the number of detections."""
    found = 0
    every = rng.choice((0, 16, 64, 256, 512))
    for j, rx in enumerate(rxs):
        path.push(rx)
        if (path.pull_due() if every == 0 else j % every == every - 1):
            found += len(path.pull())
    return found + len(path.pull())


def _aligner_notes(tally: Tally, path: DetectionPath) -> None:
    st = path.pipeline.aligner.stats
    tally.notes["hover declared"] += path.declared_at_us is not None
    tally.notes["TID samples"] += path.samples
    for k in ("non_finite", "implausible", "duplicate", "late", "gaps", "reboots"):
        tally.notes[f"aligner {k}"] += getattr(st, k)


def fuzz_path(seconds: float, seed: int = 1, *, repro: int | None = None, scenario: str = "hover",
              at_least: int = 1) -> Tally:
    """A mutated hover through the detection path (see the module doc). ``scenario`` other
    than hover is for the control: a pull must be detected."""
    tally = Tally("path" if scenario == "hover" else f"path ({scenario} control)")
    started = time.perf_counter()
    for i, it_seed in _seeds(seed, seconds, repro, started, at_least):
        rng = random.Random(it_seed)
        msgs = _hover(rng.choice(HOVER_SEEDS), scenario)
        mutated: list[Message | _Foreign] = list(msgs)
        done: Counter[str] = Counter()
        if i or repro is not None:  # the first iteration is the clean hover
            mutated, done = _mutate_messages(rng, msgs, wire=False)
        try:
            path = new_path()
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", RuntimeWarning)
                n = _drive(path, rng, [_received(m) for m in mutated])
            tally.notes["numpy RuntimeWarnings"] += len(caught)
            if n:
                tally.detections += n
                tally.fail(it_seed, f"{n} detection(s) after mutations {dict(done)}")
            _aligner_notes(tally, path)
        except Exception as exc:
            _exception(tally, it_seed, exc, repro)
        tally.iterations += 1
        tally.messages += len(mutated)
        tally.notes.update(done)
    tally.seconds = time.perf_counter() - started
    return tally


def fuzz_bytes(seconds: float, seed: int = 1, *, repro: int | None = None, at_least: int = 1) -> Tally:
    """A mutated hover, encoded, corrupted, parsed and detected on (see the module doc)."""
    tally = Tally("bytes")
    started = time.perf_counter()
    for _i, it_seed in _seeds(seed, seconds, repro, started, at_least):
        rng = random.Random(it_seed)
        msgs, done = _mutate_messages(rng, _hover(rng.choice(HOVER_SEEDS)), wire=True)
        enc = {1: link.Encoder(1, 1)}
        got = 0
        data = b""
        try:
            frames = []
            for m in msgs:
                sys_id = m.system_id if isinstance(m, _Foreign) else 1
                e = enc.setdefault(sys_id, link.Encoder(sys_id, 1))
                frames.append(e.encode(m.message if isinstance(m, _Foreign) else m))
            data = _corrupt_bytes(rng, b"".join(frames), rng.choice((0.0, 1e-5, 1e-4, 1e-3)))
            parser = link.Parser()
            path = new_path()
            every = rng.choice((0, 4, 32))  # chunks between pulls (0: when a step is due)
            n = 0
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", RuntimeWarning)
                for j, chunk in enumerate(_chunks(rng, data, (64, 300, 2048, 65536))):
                    for rx in parser.feed(chunk):
                        path.push(rx)
                        got += 1
                    if (path.pull_due() if every == 0 else j % every == every - 1):
                        n += len(path.pull())
                n += len(path.pull())
            tally.notes["numpy RuntimeWarnings"] += len(caught)
            if n:
                tally.detections += n
                tally.fail(it_seed, f"{n} detection(s) after mutations {dict(done)}")
            _aligner_notes(tally, path)
            tally.notes["corrupt frames"] += parser.stats.corrupt
        except Exception as exc:
            _exception(tally, it_seed, exc, repro)
        tally.iterations += 1
        tally.bytes += len(data)
        tally.messages += got
        tally.notes.update(done)
    tally.seconds = time.perf_counter() - started
    return tally


# ------------------------------------------------------------------------------ running


def _seeds(seed: int, seconds: float, repro: int | None, started: float,
           at_least: int = 1) -> Iterator[tuple[int, int]]:
    """(iteration, seed) until ``seconds`` have passed and ``at_least`` iterations are done, or
    just ``repro``: the tests ask for a number, so that a slow machine runs longer, not less."""
    if repro is not None:
        yield 0, repro
        return
    i = 0
    while i < max(1, at_least) or time.perf_counter() - started < seconds:
        yield i, seed * 1_000_003 + i
        i += 1


def _exception(tally: Tally, seed: int, exc: BaseException, repro: int | None) -> None:
    tally.exceptions += 1
    where = traceback.extract_tb(exc.__traceback__)[-1]
    tally.fail(seed, f"{type(exc).__name__}: {exc} at {Path(where.filename).name}:{where.lineno}")
    if repro is not None:
        traceback.print_exception(exc)


FUZZERS: dict[str, Callable[..., Tally]] = {"parser": fuzz_parser, "path": fuzz_path, "bytes": fuzz_bytes}


def table(tallies: Sequence[Tally]) -> str:
    head = (f"{'fuzzer':<8} {'iterations':>10} {'bytes':>12} {'messages':>11} {'exceptions':>10} "
            f"{'violations':>10} {'detections':>10} {'seconds':>8}")
    lines = [head, "-" * len(head)]
    for t in tallies:
        lines.append(f"{t.name:<8} {t.iterations:>10,} {t.bytes:>12,} {t.messages:>11,} {t.exceptions:>10} "
                     f"{t.violations:>10} {t.detections:>10} {t.seconds:>8.1f}")
    for t in tallies:
        if t.notes:
            lines.append(f"{t.name}: " + ", ".join(f"{k} {v:,}" for k, v in sorted(t.notes.items())))
        lines.extend(f"{t.name}: FAILED {f}" for f in t.failures)
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="total time, shared by the fuzzers")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--only", default="parser,path,bytes", help="comma-separated: parser, path, bytes")
    ap.add_argument("--repro", type=int, help="run one iteration of this seed, with its traceback")
    args = ap.parse_args(argv)
    names = [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = [n for n in names if n not in FUZZERS]
    if unknown or not names:
        ap.error(f"--only: expected names from {', '.join(FUZZERS)}, got {args.only!r}")
    tallies: list[Tally] = []
    if "path" in names and args.repro is None:
        control = fuzz_path(0.0, args.seed, scenario="sdp")
        if control.detections == 0 or control.exceptions:
            print("control failed: a clean pull (sdp) gave no detection", file=sys.stderr)
            return 1
        print(f"control: a clean pull gives {control.detections} detection(s), as it should")
    for n in names:
        tallies.append(FUZZERS[n](args.seconds / len(names), args.seed, repro=args.repro))
        print(f"{n}: done ({tallies[-1].iterations} iterations)", file=sys.stderr, flush=True)
    print(table(tallies))
    ok = all(t.ok for t in tallies)
    print("OK: no exception, no broken invariant, no detection" if ok else "FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
