"""Fixtures shared by the test files: the real mosquitto brokers of :mod:`broker`; and the
Hypothesis profiles: ``ci`` (what ``make test`` runs: derandomised, so a fresh CI run tries the
same cases that passed here and cannot fail on a case nobody has seen) and ``explore`` (random,
for finding new cases: ``pytest --hypothesis-profile=explore``)."""

from broker import mosquitto, mosquitto_auth, mosquitto_tls
from hypothesis import settings

settings.register_profile("ci", derandomize=True, print_blob=True)
settings.register_profile("explore", derandomize=False, print_blob=True)

__all__ = ["mosquitto", "mosquitto_auth", "mosquitto_tls"]
