"""Progress reporting: a job whose units take long is never silent, and says its time left."""

from __future__ import annotations

import io
import re
import time

from viscera.progress import progress


def wait_for(predicate, timeout: float = 20.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


def test_a_log_gets_heartbeat_lines_while_no_unit_finishes():
    out = io.StringIO()  # not a terminal: dated lines, no carriage returns
    with progress(3, "creep runs", "node", stream=out, heartbeat_s=0.2) as bar:
        assert wait_for(lambda: out.getvalue().count("\n") >= 2), "silent while the first unit runs"
        first = out.getvalue().splitlines()[0]
        assert first.startswith("creep runs: 0/3 node (0%") and "time left: estimating" in first
        bar.update(1)
        assert wait_for(lambda: "~" in out.getvalue().splitlines()[-1])
    assert "\r" not in out.getvalue()
    lines_at_close = out.getvalue().count("\n")
    time.sleep(0.5)
    assert out.getvalue().count("\n") == lines_at_close  # the heartbeat ends with the bar


def test_an_estimate_gives_the_time_left_before_the_first_unit_and_the_rate_after():
    out = io.StringIO()
    with progress(4, "creep runs", "node", stream=out, heartbeat_s=0.2, expected_s=1000.0) as bar:
        assert wait_for(lambda: "(estimate)" in out.getvalue())
        left = float(re.search(r"~(\d+) s left \(estimate\)", out.getvalue()).group(1))
        assert 990 <= left <= 1000
        seconds, how = bar.time_left()
        assert how == "estimate" and seconds <= 1000.0
        bar.update(2)
        seconds, how = bar.time_left()
        assert how == "measured" and seconds > 0.0  # two units left at the measured rate


def test_disabled_progress_writes_nothing():
    out = io.StringIO()
    with progress(2, "x", stream=out, enabled=False, heartbeat_s=0.05) as bar:
        time.sleep(0.2)
        bar.update(2)
    assert out.getvalue() == ""
