"""handover-companion: hand a payload to a person who pulls or twists a hovering multirotor.

The mathematical core (frames, features, TID transforms, resampling) is pure and torch-free;
the simulator in :mod:`companion.sim` produces training data, telemetry logs and the live fake
autopilot; :mod:`companion.service` is the service that runs on the companion computer.
"""

__version__ = "0.1.0"
