"""What each shipped detector is trained on: its features and its scenario mix.

Positives are the ISP alone and under every disturbance the product must live with; negatives
are everything that must never release: still hover, wind with gusts, slow motion, pushes,
collisions, knocks on the payload, someone brushing past, and the other interactions (a
single pull is a negative of the double-pull model, a pull is a negative of the twist model).
Every scenario runs on both shipped airframes, each mapped into the TID.
"""

from __future__ import annotations

__all__ = ["EVAL_SEED_START", "FEATURES", "FEATURE_LADDER", "NEGATIVES", "scenarios"]

#: seeds from here on are never used in training (the evaluation suites use them)
EVAL_SEED_START = 100_000

#: paper Table 3 (SDP, CDDP) and §3.1 (SYT)
FEATURES: dict[str, tuple[str, ...]] = {
    "sdp": ("e_z", "acc_norm", "tilt"),
    "cddp": ("e_z", "acc_norm", "tilt"),
    "syt": ("roll", "pitch", "yaw", "xacc", "yacc", "zacc", "yaw_out"),
}

#: the feature counts of the paper's search space (Table 5: 2, 3, 4, 6), per ISP
FEATURE_LADDER: dict[str, dict[int, tuple[str, ...]]] = {
    "sdp": {2: ("e_z", "acc_norm"), 3: ("e_z", "acc_norm", "tilt"), 4: ("e_z", "acc_norm", "tilt", "zacc"),
            6: ("e_z", "acc_norm", "tilt", "zacc", "roll", "pitch")},
    "cddp": {2: ("e_z", "acc_norm"), 3: ("e_z", "acc_norm", "tilt"), 4: ("e_z", "acc_norm", "tilt", "zacc"),
             6: ("e_z", "acc_norm", "tilt", "zacc", "roll", "pitch")},
    "syt": {2: ("yaw", "yaw_out"), 3: ("yaw", "yaw_out", "zacc"), 4: ("yaw", "yaw_out", "roll", "pitch"),
            6: ("yaw", "yaw_out", "roll", "pitch", "xacc", "yacc")},
}

NEGATIVES: tuple[str, ...] = (
    "hover", "wind", "move", "push", "knock", "collision", "brush", "push+knock", "wind+push",
    "wind+knock", "move+push", "push+collision+brush", "wind+move", "wind+brush",
)
_WITH = ("", "+wind", "+move", "+push", "+knock", "+brush", "+collision", "+wind+move")


def scenarios(isp: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(positives, negatives) scenario names for training the ``isp`` detector."""
    pos = tuple(f"{isp}{w}" for w in _WITH)
    if isp == "sdp":
        return pos, NEGATIVES
    if isp == "cddp":
        return pos, (*NEGATIVES, *(f"sdp{w}" for w in _WITH))
    if isp == "syt":
        return pos, (*NEGATIVES, "sdp", "sdp+wind", "cddp")
    raise ValueError(f"unknown ISP {isp!r}; expected sdp, cddp or syt")
