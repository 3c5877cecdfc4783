"""Training and evaluating the detectors (needs the ``train`` extra for torch; the service does not).

``data`` (recordings, targets, splits), ``recipes`` (what each ISP is trained on), ``net`` (the
torch network), ``fit`` (the loop), ``scoring`` (the paper's event-level protocol), ``evaluate``
(held-out suites), ``cli`` (``companion train``, ``companion evaluate``).
"""
