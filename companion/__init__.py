"""handover-companion: hand a payload to a person who pulls or twists a hovering multirotor.

The mathematical core (frames, features, TID transforms, resampling) is pure and torch-free;
the simulator in :mod:`companion.sim` produces training data, telemetry logs and, later, a live
fake autopilot.
"""

__version__ = "0.1.0"
