"""The scan-order rule (common/scan_order.py): duplicates and late frames dropped, restarts and wraps
followed."""

from __future__ import annotations

import math

from common.scan_order import DUPLICATE, LATE, RESTART, TAKEN, ScanOrder


def test_duplicates_and_late_frames_are_dropped_and_gaps_taken() -> None:
    o = ScanOrder(late_window=100)
    assert [o.admit(s, 0.08 * s) for s in (0, 1, 3)] == [TAKEN] * 3  # a gap (scan 2 lost) is fine
    assert o.admit(3, 0.24) == DUPLICATE
    assert o.admit(2, 0.16) == LATE
    assert o.admit(3, math.nan) == DUPLICATE  # a NaN stamp is never later
    assert o.admit(4, 0.32) == TAKEN
    assert o.stats == {"dropped_duplicate": 2, "dropped_late": 1, "sequence_restarts": 0}


def test_a_restarted_or_wrapped_counter_is_followed_with_the_shift() -> None:
    o = ScanOrder(late_window=100)
    for s in range(50):
        o.admit(s, 0.08 * s)
    assert o.admit(0, 4.0) == RESTART and o.shift == -50  # restart: seq 0 again, time moves on
    assert o.admit(1, 4.08) == TAKEN
    o2 = ScanOrder(late_window=100)
    o2.admit(2**32 - 1, 10.0)
    assert o2.admit(0, 10.08) == RESTART and o2.shift == -(2**32)  # a 32-bit counter wrapped
    # a source started again from the beginning, stamps back too: taken once more than late_window behind
    o3 = ScanOrder(late_window=5)
    for s in range(20):
        o3.admit(s, float(s))
    assert o3.admit(14, 14.0) == LATE and o3.admit(13, 0.0) == RESTART
    # a clock set back with the seq going on is no late frame (the stage meets it as a time fault)
    assert o3.admit(14, -100.0) == TAKEN
