"""The scan-order rule (common/scan_order.py): duplicates and late frames dropped, restarts and wraps
followed."""

from __future__ import annotations

import math

from common.runtime import FeedbackGate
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


def _stage_frame(gate: FeedbackGate, order: ScanOrder, seq: int, stamp: float) -> bool:
    """A stage's service asks the gate about the Verified of the last scan taken, then the stage takes the
    frame: whether the gate said to wait."""
    wait = gate.waiting_for(order.last_seq)
    order.admit(seq, stamp)
    return wait


def test_the_feedback_gate_follows_a_driver_restart() -> None:
    """The driver restarts after scan 504 (seqs 0, 1, 2 … again, stamps go on): the gate goes on waiting for
    the Verified of each new scan (before: the highest seq verified, 504, stayed, and it never waited again
    until the new seqs passed 504); a Verified of the old numbering late across the restart does not switch
    it off; the same after one bit-flipped seq of 2^62."""
    order = ScanOrder(late_window=100)
    gate = FeedbackGate(None, lambda: None, order)  # type: ignore[arg-type]
    gate.set_tracker_alive(True)
    for k in range(500, 505):
        _stage_frame(gate, order, k, 0.08 * k)
        gate.verified(k)
    waits = []
    for k in range(3):  # scans 0, 1, 2 of the new numbering, each waiting for the Verified of the one before
        waits.append(_stage_frame(gate, order, k, 0.08 * (505 + k)))
        assert gate.waiting_for(order.last_seq)  # its own Verified is still to come
        if k == 0:
            gate.verified(505)  # a straggler of the old numbering (a scan the stage has not taken): not counted
            assert gate.waiting_for(0)
        gate.verified(k)
        assert not gate.waiting_for(order.last_seq)
    assert waits == [False, False, False] and order.sequence_restarts == 1
    # one bit flip in a seq: 2^62, then the numbering comes back
    _stage_frame(gate, order, 2**62, 0.08 * 508)
    assert gate.waiting_for(2**62)
    gate.verified(2**62)
    _stage_frame(gate, order, 3, 0.08 * 509)  # RESTART back
    assert gate.waiting_for(order.last_seq)
    gate.verified(3)
    assert not gate.waiting_for(3) and gate.waiting_for(4)


def test_the_feedback_gate_without_the_stages_order_takes_a_seq_far_behind_as_a_restart() -> None:
    """Without the stage's order (the review's check): after Verified 500 … 504, scan 0's Verified is waited
    for (before: never, until the new seqs passed 504); a straggler Verified 504 is undone by the next
    question; a scan a few seqs behind (within the late window) is not a restart."""
    gate = FeedbackGate(None, lambda: None)  # type: ignore[arg-type]
    gate.set_tracker_alive(True)
    for k in range(500, 505):
        gate.verified(k)
    assert not gate.waiting_for(450)  # 54 behind: a late question, already verified
    for k in range(3):
        assert gate.waiting_for(k)
        gate.verified(k)
        assert not gate.waiting_for(k)
    gate.verified(504)  # late, from the old numbering
    assert gate.waiting_for(3)
