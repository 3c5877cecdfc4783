"""Bode plots of the TID transforms (matplotlib, only for the CLI and the docs)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.profile import Profile
from companion.tid import VARIANTS, loop_ratio


def bode_plot(air: Profile, base: Profile, out: Path) -> None:
    """Magnitude and phase of every variant of E_base/E_air, one column per loop."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    w = np.logspace(-1, 3, 400)
    fig, axes = plt.subplots(2, 3, figsize=(14, 7), sharex=True)
    for col, loop in enumerate(("altitude", "tilt", "yaw")):
        for v in VARIANTS:
            h = loop_ratio(getattr(air.loops, loop), getattr(base.loops, loop), v)
            resp = h(1j * w)
            axes[0, col].semilogx(w, 20 * np.log10(np.abs(resp)), label=v)
            axes[1, col].semilogx(w, np.degrees(np.unwrap(np.angle(resp))), label=v)
        axes[0, col].set_title(f"{loop} loop: E_{base.name} / E_{air.name}")
        axes[0, col].set_ylabel("magnitude (dB)")
        axes[1, col].set_ylabel("phase (deg)")
        axes[1, col].set_xlabel("ω (rad/s)")
        for ax in axes[:, col]:
            ax.grid(True, which="both", alpha=0.3)
        axes[0, col].legend()
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
