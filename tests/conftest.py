"""Fixtures shared by the test files: the real mosquitto brokers of :mod:`broker`."""

from broker import mosquitto, mosquitto_auth, mosquitto_tls

__all__ = ["mosquitto", "mosquitto_auth", "mosquitto_tls"]
