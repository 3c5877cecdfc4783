"""The soak, short: ``bench/soak.py --minutes 2`` (the service and one fake autopilot process per
flight, real rates, real UDP, a real mosquitto broker for the ``enable`` after each release).

What a user would notice: no payload released without a pull, the pulls released, no memory
growth, no event lost or dropped, one clean stop at the end. The 60-minute run and its figures:
docs/reliability.md, "Soak".
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from broker import SKIP_REASON, find_mosquitto

ROOT = Path(__file__).resolve().parent.parent
RSS_GROWTH_KB = 20 * 1024
# Detection is 100% on the base suite, but a flight here may put its pull on a link losing 5%
# of its packets, or in wind; in 2 minutes there are 3 pulls, and one of them may be missed (never
# seen in the runs made so far, but not excluded by anything).
MISSED_PULLS_ALLOWED = 1


@pytest.mark.skipif(find_mosquitto() is None, reason=SKIP_REASON)
def test_two_minutes_of_flights_release_every_pull_and_nothing_else_with_flat_memory(tmp_path: Path) -> None:
    figures = tmp_path / "soak.json"
    done = subprocess.run([sys.executable, str(ROOT / "bench" / "soak.py"), "--minutes", "2", "--seed", "1",
                           "--workdir", str(tmp_path / "soak"), "--json", str(figures)],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    r = json.loads(figures.read_text())
    table = done.stdout

    assert r["false_releases"] == 0, r["false_release_details"]
    assert r["flights"] >= 3 and r["flights_failed"] == [], table
    assert r["pulls"] >= 2, table
    accounted = (r["pulls_released"] + r["pulls_refused"] + r["pulls_not_ready"]
                 + r["pulls_detected_not_released"] + r["pulls_not_detected"])
    assert accounted == r["pulls"], table
    assert r["pulls_detected_not_released"] == 0, table  # acted on: the release must follow
    assert r["pulls_not_detected"] <= MISSED_PULLS_ALLOWED, r["pulls_not_released"]
    assert r["pulls_released"] >= r["pulls"] - MISSED_PULLS_ALLOWED - r["pulls_not_ready"], table
    # what the service logged is what the autopilot received, and each release was re-enabled
    assert r["releases"] == r["release_commands_at_fake"] == r["pulls_released"] == r["enables_sent"], table
    # no memory growth once warm, nothing dropped, every event numbered, one clean stop
    assert r["rss_samples"] >= 10, table
    assert r["rss_kb_end"] <= r["rss_kb_after_first_flight"] + RSS_GROWTH_KB, table
    assert r["rss_kb_end"] <= r["rss_kb_start"] + RSS_GROWTH_KB, table
    assert r["events_dropped"] == 0 and r["link_dropped"] == 0, table
    assert r["seq_gaps"] == 0 and r["seq_increasing"], table
    assert r["started_events"] == 1 and r["last_event"] == "stopped" and r["service_rc"] == 0, table
    assert r["event_log_healthy"] is True, table
