"""Link faults for the fake autopilot: loss, loss bursts, duplication, reordering, corruption,
garbage between packets, delay and delay spikes.

:class:`Faults` says which faults and how often (frozen, validated, every fault off by default).
:class:`FaultInjector` applies them to a stream of packets (one MAVLink frame each): a pure
object, no clock and no I/O, deterministic for :attr:`Faults.seed`. For each outgoing packet,
:meth:`FaultInjector.outgoing` returns what goes on the wire, each piece with the delay it must
wait before it is sent; :meth:`FaultInjector.incoming` does the same, without delay or
reordering, for received bytes when :attr:`Faults.incoming` is set. Everything done is counted
in :class:`FaultStats`.

Loss bursts follow the two-state Gilbert model: a "bad" state in which every packet is lost,
entered so that the long-run loss fraction is :attr:`Faults.loss` and left after
:attr:`Faults.burst` packets on average.
"""

from __future__ import annotations

import math
import random
from dataclasses import asdict, dataclass, fields

from companion.errors import ScenarioError

__all__ = ["MAX_DELAY_MS", "FaultInjector", "FaultStats", "Faults"]

MAX_DELAY_MS = 10_000.0
"""The longest fixed delay or delay spike accepted, ms."""
MAX_GARBAGE_BYTES = 255
MAX_BURST = 1000.0


@dataclass(frozen=True, slots=True)
class Faults:
    """Which link faults to inject, and how often; all probabilities are per packet.

    ``loss``: fraction of packets lost; ``burst``: mean length of a loss burst in packets (0 or
    1: independent losses). ``duplicate``: a packet is sent twice. ``reorder``: a packet is held
    back and sent after the next one. ``corrupt``: one random byte of a packet is changed.
    ``garbage``: up to ``garbage_max`` random bytes go on the wire before a packet. ``delay_ms``:
    every packet waits this long; ``spike``: the probability that a packet waits ``spike_ms``
    more (order is kept: a late packet delays the ones behind it). ``incoming``: also lose,
    duplicate and corrupt what the fake autopilot receives. ``seed``: the random stream.
    """

    loss: float = 0.0
    burst: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    corrupt: float = 0.0
    garbage: float = 0.0
    garbage_max: int = 16
    delay_ms: float = 0.0
    spike: float = 0.0
    spike_ms: float = 0.0
    incoming: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate", "reorder", "corrupt", "garbage", "spike"):
            value = getattr(self, name)
            if not (_is_real(value) and 0.0 <= value <= 1.0):
                raise ScenarioError(f"faults.{name}={value!r}: expected a probability from 0 to 1")
        if not (_is_real(self.burst) and (self.burst == 0.0 or 1.0 <= self.burst <= MAX_BURST)):
            raise ScenarioError(f"faults.burst={self.burst!r}: expected 0 (independent losses) or a "
                                f"mean burst length from 1 to {MAX_BURST:g} packets")
        for name in ("delay_ms", "spike_ms"):
            value = getattr(self, name)
            if not (_is_real(value) and 0.0 <= value <= MAX_DELAY_MS):
                raise ScenarioError(f"faults.{name}={value!r}: expected 0 to {MAX_DELAY_MS:g} ms")
        if not (_is_int(self.garbage_max) and 1 <= self.garbage_max <= MAX_GARBAGE_BYTES):
            raise ScenarioError(f"faults.garbage_max={self.garbage_max!r}: expected an integer "
                                f"from 1 to {MAX_GARBAGE_BYTES}")
        if not isinstance(self.incoming, bool):
            raise ScenarioError(f"faults.incoming={self.incoming!r}: expected true or false")
        if not (_is_int(self.seed) and self.seed >= 0):
            raise ScenarioError(f"faults.seed={self.seed!r}: expected a non-negative integer")

    def describe(self) -> str:
        """The faults switched on, in words (``none`` when none is)."""
        words = [f"{f.name} {getattr(self, f.name):g}" for f in fields(self)
                 if f.name not in ("garbage_max", "incoming", "seed") and getattr(self, f.name)]
        if words and self.garbage:
            words.append(f"garbage_max {self.garbage_max}")
        if words and self.incoming:
            words.append("incoming too")
        return ", ".join(words) + (f" (seed {self.seed})" if words else "none")

    @property
    def active(self) -> bool:
        """Whether any fault is switched on."""
        return any((self.loss, self.duplicate, self.reorder, self.corrupt, self.garbage,
                    self.delay_ms, self.spike and self.spike_ms))


@dataclass(slots=True)
class FaultStats:
    """What the fault injector and the link controls did (counts of packets unless named bytes).

    ``packets``: outgoing packets offered; ``sent``: packets that went on the wire (duplicates
    included); ``lost``, ``duplicated``, ``reordered``, ``corrupted``, ``delayed``, ``spikes``;
    ``garbage_bytes``. ``in_chunks``, ``in_lost``, ``in_duplicated``, ``in_corrupted``: the same
    for received chunks. ``cut_out``, ``cut_in``: packets and chunks dropped while the link was
    cut; ``queue_dropped``: packets dropped because the send queue was full.
    """

    packets: int = 0
    sent: int = 0
    lost: int = 0
    duplicated: int = 0
    reordered: int = 0
    corrupted: int = 0
    delayed: int = 0
    spikes: int = 0
    garbage_bytes: int = 0
    in_chunks: int = 0
    in_lost: int = 0
    in_duplicated: int = 0
    in_corrupted: int = 0
    cut_out: int = 0
    cut_in: int = 0
    queue_dropped: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counts by name."""
        return asdict(self)

    def summary(self) -> str:
        """The non-zero counts, as ``name=value`` words (``none`` when all are zero)."""
        words = [f"{f.name}={getattr(self, f.name)}" for f in fields(self) if getattr(self, f.name)]
        return " ".join(words) or "none"


class FaultInjector:
    """Applies :class:`Faults` to packets, deterministically for the faults' seed."""

    def __init__(self, faults: Faults, stats: FaultStats | None = None) -> None:
        self.faults = faults
        self.stats = stats if stats is not None else FaultStats()
        self._rng = random.Random(faults.seed)
        self._bad = False  # Gilbert model: in a loss burst
        self._held: list[bytes] = []  # pieces of a packet held back for reordering
        if faults.burst > 1.0 and 0.0 < faults.loss < 1.0:
            self._leave = 1.0 / faults.burst
            self._enter = min(1.0, faults.loss * self._leave / (1.0 - faults.loss))
        else:
            self._leave = self._enter = 0.0

    def outgoing(self, packet: bytes) -> list[tuple[float, bytes]]:
        """What to send for one packet: ``(delay_s, data)`` pieces in order (none if lost or held)."""
        f, s, rng = self.faults, self.stats, self._rng
        s.packets += 1
        pieces: list[bytes] = []
        if self._lost():
            s.lost += 1
        else:
            data = self._corrupted(packet)
            if data is not packet:
                s.corrupted += 1
            pieces.append(data)
            if f.duplicate and rng.random() < f.duplicate:
                s.duplicated += 1
                pieces.append(data)
        held, self._held = self._held, []
        if pieces and not held and f.reorder and rng.random() < f.reorder:
            s.reordered += 1
            self._held = pieces
            pieces = []
        pieces += held
        out: list[tuple[float, bytes]] = []
        for data in pieces:
            if f.garbage and rng.random() < f.garbage:
                junk = bytes(rng.randrange(256) for _ in range(rng.randint(1, f.garbage_max)))
                s.garbage_bytes += len(junk)
                data = junk + data
            delay = f.delay_ms / 1000.0
            if f.spike and f.spike_ms and rng.random() < f.spike:
                s.spikes += 1
                delay += f.spike_ms / 1000.0
            if delay > 0.0:
                s.delayed += 1
            s.sent += 1
            out.append((delay, data))
        return out

    def incoming(self, data: bytes) -> list[bytes]:
        """What the receiver sees of one received chunk (only with :attr:`Faults.incoming`)."""
        f, s, rng = self.faults, self.stats, self._rng
        if not f.incoming:
            return [data]
        s.in_chunks += 1
        if f.loss and rng.random() < f.loss:
            s.in_lost += 1
            return []
        out = self._corrupted(data)
        if out is not data:
            s.in_corrupted += 1
        if f.duplicate and rng.random() < f.duplicate:
            s.in_duplicated += 1
            return [out, out]
        return [out]

    def flush(self) -> list[bytes]:
        """The pieces held back for reordering, if any (when the stream ends)."""
        held, self._held = self._held, []
        return held

    def _lost(self) -> bool:
        f, rng = self.faults, self._rng
        if not f.loss:
            return False
        if f.loss >= 1.0:
            return True
        if self._leave == 0.0:
            return rng.random() < f.loss
        if self._bad:
            self._bad = rng.random() >= self._leave
        else:
            self._bad = rng.random() < self._enter
        return self._bad

    def _corrupted(self, data: bytes) -> bytes:
        f, rng = self.faults, self._rng
        if not (f.corrupt and data and rng.random() < f.corrupt):
            return data
        buf = bytearray(data)
        i = rng.randrange(len(buf))
        buf[i] ^= rng.randint(1, 255)
        return bytes(buf)


def _is_real(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _is_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)
