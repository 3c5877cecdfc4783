"""Training one detector: crops, augmentation, the loop, early stopping on event-level validation.

Per epoch every training recording gives one crop of ``window_s`` (real flights
``real_repeat`` crops: they are few and they are the truth); a crop of a recording with an
interaction holds the whole interaction nine times in ten. Each crop starts from zero LSTM
state, as the service does after hover is declared, at a random point of the hover. Targets
are per step (:func:`companion.train.data.targets`), the loss a binary cross-entropy with
``pos_weight`` on the positive steps.

Augmentation (paper §4: a bias of 0.05 and Gaussian noise σ 0.0025, in normalised units), and
a gain of 1 ± ``scale`` per crop (people differ by ±10 % in force, paper §3), and optionally a
wider log-uniform ``gain``.

After each epoch the validation recordings run whole, from zero state, through the decision
rule at each of :data:`THRESHOLDS`, and are scored as the evaluation scores
(:mod:`companion.train.scoring`) at the best of them; the epoch with
the best ``detected − FALSE_COST × false detections`` (then the lowest validation loss) is kept, and
training stops after ``patience`` epochs without a better one.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.decision import Decision
from companion.lstm import NetworkWeights
from companion.model import Architecture
from companion.train.data import Recording, targets
from companion.train.scoring import DEFAULT_GRACE_S, Score, score_recording

__all__ = ["FALSE_COST", "TrainConfig", "TrainResult", "fit", "fit_baseline", "threshold_fired"]

#: a false release drops a payload on someone; a missed pull is pulled again: model selection
#: and threshold tuning count one false detection as this many missed interactions
FALSE_COST = 10.0

Array = NDArray[np.float64]


@dataclass(frozen=True)
class TrainConfig:
    isp: str
    features: tuple[str, ...]
    architecture: Architecture = field(default_factory=Architecture)
    optimizer: str = "adam"  # "adam" | "rmsprop" (paper Table 5)
    lr: float = 2e-3
    lr_decay: float = 0.93  # per epoch
    batch: int = 32
    window_s: float = 8.0
    max_epochs: int = 40
    patience: int = 8
    min_epochs: int = 12
    max_minutes: float = 20.0
    seed: int = 0
    onset_s: float = 0.3  # a knock lasts at most 0.2 s, a pull at least 0.5 s
    pos_weight: float = 2.0
    bias: float = 0.05
    noise: float = 0.0025
    scale: float = 0.1
    #: a wider gain, log-uniform in [1/gain, gain] per crop on top of ``scale`` (1: none): people
    #: and airframes (through the TID) beyond the simulator's range, deeper or gentler, the
    #: disturbances scaled with them
    gain: float = 1.0
    real_repeat: int = 10
    from_start: float = 0.25  # share of crops that begin where the recording does (hover just declared)
    rate_hz: float = 100.0
    threshold: float = 0.5
    persistence_s: float = 0.05
    grace_s: float = DEFAULT_GRACE_S
    threads: int = 0  # 0: every core

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["features"] = list(self.features)
        d["architecture"]["lstm"] = list(self.architecture.lstm)
        return d


@dataclass
class TrainResult:
    weights: NetworkWeights
    mean: Array
    std: Array
    epochs: int
    best_epoch: int
    seconds: float
    history: list[dict[str, float]]
    validation: Score


def _progress(text: str) -> None:
    if sys.stderr.isatty():
        sys.stderr.write("\r" + text[:150].ljust(150))
    else:
        sys.stderr.write(text + "\n")
    sys.stderr.flush()


def fit(cfg: TrainConfig, train: Sequence[Recording], val: Sequence[Recording], *,
        quiet: bool = False) -> TrainResult:
    import torch

    from companion.train.net import Net

    t_start = time.monotonic()
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads or (os.cpu_count() or 1))
    rng = np.random.default_rng(cfg.seed)
    if not train:
        raise ValueError("no training recordings")
    xs = [r.features(cfg.features).astype(np.float64) for r in train]
    ys = [targets(r, cfg.isp, cfg.onset_s) for r in train]
    allx = np.vstack(xs)
    mean = allx.mean(axis=0)
    std = np.maximum(allx.std(axis=0), 1e-6)
    xn = [((x - mean) / std).astype(np.float32) for x in xs]
    vx = [((r.features(cfg.features) - mean) / std).astype(np.float32) for r in val]
    vy = [targets(r, cfg.isp, cfg.onset_s) for r in val]

    net = Net(len(cfg.features), cfg.architecture)
    opt: torch.optim.Optimizer
    if cfg.optimizer == "adam":
        opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    elif cfg.optimizer == "rmsprop":
        opt = torch.optim.RMSprop(net.parameters(), lr=cfg.lr)
    else:
        raise ValueError(f"optimizer {cfg.optimizer!r}: expected adam or rmsprop")
    pos_weight = torch.tensor(cfg.pos_weight)
    window = max(10, round(cfg.window_s * cfg.rate_hz))
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=cfg.lr_decay)
    persistence = max(1, round(cfg.persistence_s * cfg.rate_hz))

    best: tuple[float, float] | None = None
    best_state: dict[str, Any] | None = None
    best_epoch, best_score = 0, Score()
    history: list[dict[str, float]] = []
    epoch = 0
    for epoch in range(1, cfg.max_epochs + 1):
        net.train()
        crops = _crops(train, xn, ys, window, cfg, rng)
        order = rng.permutation(len(crops))
        losses = []
        n_batches = math.ceil(len(order) / cfg.batch)
        for b in range(n_batches):
            idx = order[b * cfg.batch:(b + 1) * cfg.batch]
            xb, yb, mb = _batch([crops[i] for i in idx], len(cfg.features), cfg, rng)
            logits = net(torch.from_numpy(xb))
            loss_all = torch.nn.functional.binary_cross_entropy_with_logits(
                logits, torch.from_numpy(yb), pos_weight=pos_weight, reduction="none")
            m = torch.from_numpy(mb)
            loss = (loss_all * m).sum() / m.sum()
            opt.zero_grad()
            loss.backward()  # type: ignore[no-untyped-call]
            torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            opt.step()
            losses.append(float(loss.detach()))
            if not quiet and sys.stderr.isatty():
                done = (b + 1) / n_batches
                bar = "#" * round(20 * done) + "." * (20 - round(20 * done))
                _progress(f"epoch {epoch}/{cfg.max_epochs} [{bar}] loss {np.mean(losses):.4f}")
        sched.step()
        net.eval()
        v_loss, v_thr, v_score = _validate(net, vx, vy, val, cfg, persistence)
        key = (v_score.detected - FALSE_COST * v_score.false_detections, -v_loss)
        improved = best is None or key > best
        if improved:
            best, best_epoch, best_score = key, epoch, v_score
            best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
        row = {"epoch": epoch, "train_loss": float(np.mean(losses)), "val_loss": v_loss,
               "val_detected": v_score.detected, "val_interactions": v_score.interactions,
               "val_false": v_score.false_detections, "val_threshold": v_thr,
               "seconds": time.monotonic() - t_start}
        history.append(row)
        if not quiet:
            _progress(f"epoch {epoch}/{cfg.max_epochs} loss {row['train_loss']:.4f} val loss {v_loss:.4f} "
                      f"val found {v_score.detected}/{v_score.interactions} false {v_score.false_detections} "
                      f"at P > {v_thr:g}"
                      f"{' *' if improved else ''} ({row['seconds']:.0f} s)")
            if sys.stderr.isatty():
                sys.stderr.write("\n")
        if epoch - best_epoch >= cfg.patience and epoch >= cfg.min_epochs:
            break
        if (time.monotonic() - t_start) / 60.0 > cfg.max_minutes:
            if not quiet:
                _progress(f"stopping: the {cfg.max_minutes:g} minute budget is spent")
                if sys.stderr.isatty():
                    sys.stderr.write("\n")
            break
    assert best_state is not None
    net.load_state_dict(best_state)
    return TrainResult(net.export(), mean, std, epoch, best_epoch, time.monotonic() - t_start, history,
                       best_score)


def _crops(recs: Sequence[Recording], xs: list[NDArray[np.float32]], ys: list[NDArray[np.float32]],
           window: int, cfg: TrainConfig, rng: np.random.Generator
           ) -> list[tuple[NDArray[np.float32], NDArray[np.float32]]]:
    out = []
    for r, x, y in zip(recs, xs, ys, strict=True):
        n = len(x)
        for _ in range(cfg.real_repeat if r.source == "real" else 1):
            if n <= window:
                out.append((x, y))
                continue
            lo, hi = 0, n - window
            mine = [i for i in r.interactions if i.kind == cfg.isp]
            if rng.random() < cfg.from_start:
                out.append((x[:window], y[:window]))
                continue
            if mine and rng.random() < 0.9:
                it = mine[rng.integers(len(mine))]
                a = int(np.searchsorted(r.time_us, it.start_us))
                b = int(np.searchsorted(r.time_us, it.end_us)) + round(0.5 * cfg.rate_hz)
                lo, hi = max(0, min(b - window, n - window)), max(0, min(a - 1, n - window))
                if hi < lo:
                    lo, hi = 0, n - window
            k = int(rng.integers(lo, hi + 1))
            out.append((x[k:k + window], y[k:k + window]))
    return out


def _batch(crops: list[tuple[NDArray[np.float32], NDArray[np.float32]]], n_in: int, cfg: TrainConfig,
           rng: np.random.Generator) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    t = max(len(c[0]) for c in crops)
    xb = np.zeros((len(crops), t, n_in), np.float32)
    yb = np.zeros((len(crops), t), np.float32)
    mb = np.zeros((len(crops), t), np.float32)
    for i, (x, y) in enumerate(crops):
        n = len(x)
        gain = 1.0 + rng.uniform(-cfg.scale, cfg.scale)
        if cfg.gain > 1.0:
            gain *= math.exp(rng.uniform(-math.log(cfg.gain), math.log(cfg.gain)))
        aug = x * gain
        if rng.random() < 0.5:
            aug = aug + rng.uniform(-cfg.bias, cfg.bias, n_in) + rng.normal(0.0, cfg.noise, (n, n_in))
        xb[i, :n] = aug
        yb[i, :n] = y
        mb[i, :n] = 1.0
    return xb, yb, mb


#: the decision thresholds tried on validation (the paper's 0.5 first; ties keep the lower)
THRESHOLDS = (0.5, 0.6, 0.7, 0.8, 0.9, 0.95)


def _validate(net: Any, vx: list[NDArray[np.float32]], vy: list[NDArray[np.float32]],
              val: Sequence[Recording], cfg: TrainConfig, persistence: int) -> tuple[float, float, Score]:
    """Validation loss, and the event-level score at the best of :data:`THRESHOLDS`."""
    import torch

    totals = {thr: Score() for thr in THRESHOLDS}
    losses, weights = [], []
    with torch.no_grad():
        for i in range(0, len(vx), 32):
            xs, ys, recs = vx[i:i + 32], vy[i:i + 32], val[i:i + 32]
            t = max(len(x) for x in xs)
            xb = np.zeros((len(xs), t, xs[0].shape[1]), np.float32)
            for j, x in enumerate(xs):
                xb[j, :len(x)] = x
            logits = net(torch.from_numpy(xb)).numpy()
            for j, (r, y) in enumerate(zip(recs, ys, strict=True)):
                lg = logits[j, :len(y)]
                bce = np.maximum(lg, 0) - lg * y + np.log1p(np.exp(-np.abs(lg)))
                bce = bce * np.where(y > 0, cfg.pos_weight, 1.0)
                losses.append(float(bce.sum()))
                weights.append(len(y))
                p = 1.0 / (1.0 + np.exp(-lg))
                for thr, total in totals.items():
                    fired = Decision(thr, persistence).run(p)
                    total.add(score_recording(r.name, r.interactions, r.time_us[fired], cfg.isp, cfg.grace_s))
    best = max(THRESHOLDS, key=lambda t: (totals[t].detected - FALSE_COST * totals[t].false_detections, -t))
    return (sum(losses) / max(1, sum(weights))), best, totals[best]


# --------------------------------------------------------------------------------------------
# The baseline a user would try first: a plain threshold on one feature


def threshold_fired(values: Array, threshold: float, persistence: int) -> NDArray[np.intp]:
    """Indices where ``values`` has been above ``threshold`` for ``persistence`` steps in a row
    (once per run above), the same rule as the detector's decision."""
    above = np.concatenate([[False], np.asarray(values) > threshold, [False]])
    edges = np.flatnonzero(np.diff(above.astype(np.int8)))
    starts, ends = edges[::2], edges[1::2]
    keep = ends - starts >= persistence
    return (starts[keep] + persistence - 1).astype(np.intp)


def baseline_signal(rec: Recording, isp: str) -> tuple[str, Array]:
    """The feature a user would threshold: e_z (a pull down) for SDP/CDDP, |yaw| for SYT."""
    if isp == "syt":
        return "|yaw|", np.abs(rec.features(("yaw",))[:, 0]).astype(np.float64)
    return "e_z", rec.features(("e_z",))[:, 0].astype(np.float64)


def fit_baseline(isp: str, recs: Sequence[Recording], persistence: int,
                 grace_s: float = DEFAULT_GRACE_S) -> tuple[str, float]:
    """The threshold that finds the most interactions with no false detection on ``recs``."""
    signals = [baseline_signal(r, isp) for r in recs]
    name = signals[0][0]
    peak = max(float(np.nanmax(s)) for _, s in signals if len(s))
    best_thr, best_found = peak, -1
    for thr in np.linspace(peak, 0.0, 400, endpoint=False):
        total = Score()
        for r, (_, s) in zip(recs, signals, strict=True):
            total.add(score_recording(r.name, r.interactions, r.time_us[threshold_fired(s, thr, persistence)],
                                      isp, grace_s))
        if total.false_detections:
            break
        if total.detected > best_found:
            best_thr, best_found = float(thr), total.detected
    return name, best_thr
