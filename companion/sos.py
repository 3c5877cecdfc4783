"""The three ``scipy.signal`` functions the TID filters are designed with, in numpy:
:func:`bilinear_zpk`, :func:`zpk2sos` (``pairing="nearest"``, digital) and :func:`sosfilt_zi`.

Why not scipy itself: importing ``scipy.signal`` is most of ``companion run``'s start-up (2.3 s
of 3.6 s on a slow 2-CPU Xeon; about 9 s projected on a Raspberry Pi 3B+) and about 70 MB of
its memory, for these functions and ``sosfilt``. They are ported from scipy 1.17
(``scipy/signal/_filter_design.py`` and ``_signaltools.py``, BSD-3-Clause, Copyright (c)
2001-2002 Enthought, Inc. and 2003- SciPy Developers) with the same arithmetic in the same
order, so the filters are the ones scipy designs, to the bit (``tests/test_tid.py`` holds
them equal over every airframe and random poles and zeros). The filtering itself is
:class:`companion.tid._BlockMap`'s, in blocks of 64 samples. The simulator still uses scipy.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

__all__ = ["bilinear_zpk", "sosfilt_zi", "zpk2sos"]


Roots = NDArray[Any]  # complex, or real where every root is


def bilinear_zpk(z: ArrayLike, p: ArrayLike, k: float, fs: float) -> tuple[Roots, Roots, float]:
    """An analogue filter's zeros, poles and gain → the digital filter's, by the bilinear
    transform at sample rate ``fs`` (the zeros at infinity go to z = −1)."""
    z, p = np.atleast_1d(z), np.atleast_1d(p)
    degree = len(p) - len(z)
    if degree < 0:
        raise ValueError("improper transfer function: more zeros than poles")
    fs2 = 2.0 * fs
    z_z = (fs2 + z) / (fs2 - z)
    p_z = (fs2 + p) / (fs2 - p)
    z_z = np.append(z_z, -np.ones(degree))
    k_z = k * np.real(np.prod(fs2 - z) / np.prod(fs2 - p))
    return z_z, p_z, float(k_z)


def _cplxreal(z: NDArray[np.complex128]) -> tuple[NDArray[np.complex128], Array]:
    """(one of each complex-conjugate pair, sorted by real part; the real values, sorted)."""
    z = np.atleast_1d(z)
    if z.size == 0:
        return z, z.real
    tol = 100 * np.finfo(np.float64).eps  # (scipy: of z's dtype; complex128's is float64's)
    z = z[np.lexsort((abs(z.imag), z.real))]
    real_indices = abs(z.imag) <= tol * abs(z)
    zr = z[real_indices].real
    if len(zr) == len(z):
        return np.array([], dtype=complex), zr
    z = z[~real_indices]
    zp = z[z.imag > 0]
    zn = z[z.imag < 0]
    if len(zp) != len(zn):
        raise ValueError("a complex value with no matching conjugate")
    same_real = np.diff(zp.real) <= tol * abs(zp[:-1])
    diffs = np.diff(np.concatenate(([0], same_real, [0])))
    run_starts = np.nonzero(diffs > 0)[0]
    run_stops = np.nonzero(diffs < 0)[0]
    for start, stop in zip(run_starts, run_stops + 1, strict=True):
        for chunk in (zp[start:stop], zn[start:stop]):
            chunk[...] = chunk[np.lexsort([abs(chunk.imag)])]
    if any(abs(zp - zn.conj()) > tol * abs(zn)):
        raise ValueError("a complex value with no matching conjugate")
    return (zp + zn.conj()) / 2, zr


def _nearest(fro: NDArray[np.complex128], to: complex, which: str) -> int:
    """Index of the element of ``fro`` nearest ``to``: any, real only or complex only."""
    order = np.argsort(np.abs(fro - to))
    if which == "any":
        return int(order[0])
    mask = np.isreal(fro[order])
    if which == "complex":
        mask = ~mask
    return int(order[np.nonzero(mask)[0][0]])


def _poly(roots: list[complex]) -> Array:
    """np.poly, real when the roots come in conjugate pairs (as scipy's zpk2tf makes it)."""
    c = np.atleast_1d(np.poly(roots)) if len(roots) else np.ones(1)
    if np.iscomplexobj(c):
        r = np.asarray(roots, complex)
        pos = np.compress(r.imag > 0, r)
        neg = np.conjugate(np.compress(r.imag < 0, r))
        if len(pos) == len(neg) and np.all(np.sort_complex(neg) == np.sort_complex(pos)):
            c = c.real.copy()
    return np.asarray(c, dtype=np.float64)


def _section(z: list[complex], p: list[complex]) -> Array:
    sos = np.zeros(6)
    b, a = _poly(z), _poly(p)
    sos[3 - len(b):3] = b
    sos[6 - len(a):6] = a
    return sos


def zpk2sos(z: ArrayLike, p: ArrayLike, k: float) -> Array:
    """Digital zeros, poles and gain → second-order sections (n, 6), poles paired with their
    nearest zeros, the sections closest to the unit circle last, the gain in the first."""
    z, p = np.asarray(z, dtype=complex), np.asarray(p, dtype=complex)
    if len(z) == len(p) == 0:
        return np.array([[k, 0.0, 0.0, 1.0, 0.0, 0.0]])
    p = np.concatenate((p, np.zeros(max(len(z) - len(p), 0))))
    z = np.concatenate((z, np.zeros(max(len(p) - len(z), 0))))
    n_sections = (max(len(p), len(z)) + 1) // 2
    if len(p) % 2 == 1:
        p = np.concatenate((p, [0.0]))
        z = np.concatenate((z, [0.0]))
    z = np.concatenate(_cplxreal(z))
    p = np.concatenate(_cplxreal(p))

    def idx_worst(q: NDArray[np.complex128]) -> int:  # digital: the closest to the unit circle
        return int(np.argmin(np.abs(1 - np.abs(q))))

    sos = np.zeros((n_sections, 6))
    for si in range(n_sections - 1, -1, -1):
        p1_idx = idx_worst(p)
        p1 = p[p1_idx]
        p = np.delete(p, p1_idx)
        if np.isreal(p1) and np.isreal(p).sum() == 0:  # the last real pole
            z1_idx = _nearest(z, p1, "real")
            z1 = z[z1_idx]
            z = np.delete(z, z1_idx)
            sos[si] = _section([z1, 0], [p1, 0])
        elif len(p) + 1 == len(z) and not np.isreal(p1) and np.isreal(p).sum() == 1 \
                and np.isreal(z).sum() == 1:  # one real pole and zero left: a complex zero here
            z1_idx = _nearest(z, p1, "complex")
            z1 = z[z1_idx]
            z = np.delete(z, z1_idx)
            sos[si] = _section([z1, z1.conj()], [p1, p1.conj()])
        else:
            if np.isreal(p1):
                real = np.flatnonzero(np.isreal(p))
                p2_idx = real[idx_worst(p[real])]
                p2 = p[p2_idx]
                p = np.delete(p, p2_idx)
            else:
                p2 = p1.conj()
            if len(z) > 0:
                z1_idx = _nearest(z, p1, "any")
                z1 = z[z1_idx]
                z = np.delete(z, z1_idx)
                if not np.isreal(z1):
                    sos[si] = _section([z1, z1.conj()], [p1, p2])
                elif len(z) > 0:
                    z2_idx = _nearest(z, p1, "real")
                    z2 = z[z2_idx]
                    z = np.delete(z, z2_idx)
                    sos[si] = _section([z1, z2], [p1, p2])
                else:
                    sos[si] = _section([z1], [p1, p2])
            else:
                sos[si] = _section([], [p1, p2])
    assert len(p) == len(z) == 0
    sos[0][:3] *= k
    return sos


def sosfilt_zi(sos: ArrayLike) -> Array:
    """The sections' states for a unit step's steady state (scale by the input held)."""
    sos = np.asarray(sos, dtype=np.float64)
    zi = np.empty((sos.shape[0], 2))
    scale = 1.0
    for i, section in enumerate(sos):
        b, a = section[:3], section[3:]
        zi[i] = scale * _lfilter_zi(b, a)
        scale *= b.sum() / a.sum()  # H(1): the section's gain at DC
    return zi


def _lfilter_zi(b: Array, a: Array) -> Array:
    b, a = np.atleast_1d(b), np.atleast_1d(a)
    while len(a) > 1 and a[0] == 0.0:
        a = a[1:]
    if a[0] != 1.0:
        b, a = b / a[0], a / a[0]
    n = max(len(a), len(b))
    a = np.r_[a, np.zeros(n - len(a))]
    b = np.r_[b, np.zeros(n - len(b))]
    companion = np.zeros((n - 1, n - 1))
    companion[0, :] = -a[1:] / (1.0 * a[0])
    companion[list(range(1, n - 1)), list(range(0, n - 2))] = 1
    i_minus_a = np.eye(n - 1, dtype=np.result_type(a, b)) - companion.T
    return np.asarray(np.linalg.solve(i_minus_a, b[1:] - a[1:] * b[0]), dtype=np.float64)
