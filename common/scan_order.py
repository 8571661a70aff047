"""Which frames a pipeline stage takes, by the scan's sequence number: duplicated and late frames are
dropped before they touch any state (background, classifier and tracker each keep one :class:`ScanOrder`).

The rule, for a frame of scan sequence number ``seq`` and stamp ``stamp`` against the last frame taken
(``last_seq``, ``last_stamp``):

- ``seq > last_seq``: in order (a gap is fine: frames lost on the way), taken;
- ``seq ≤ last_seq`` and ``stamp > last_stamp``: a new sequence (the driver restarted and counts from 0
  again, or its counter wrapped, while time moves on), taken as RESTART;
- ``seq ≤ last_seq``, the stamp not later, and ``seq`` at most ``late_window`` behind ``last_seq``:
  ``seq == last_seq`` is a **duplicate**, ``seq < last_seq`` a **late** frame: dropped and counted;
- further behind than ``late_window``, the stamp not later: a source that started again from the
  beginning (a replay run again), taken as RESTART; the stage then meets its stamp going back as the time
  fault it is.

After a RESTART, :attr:`ScanOrder.shift` (``seq − (last_seq + 1)``) renumbers what a stage keeps by scan
seq (the occluded spans of recent Verifieds, the feature history) as if the new numbering had always been
in use, so the frame after a driver restart is processed exactly as if the numbering had gone on.

So a frame is never processed twice and never out of order while time moves on, and no source that starts
again is dropped for more than ``late_window`` + 1 frames. A non-finite stamp is never later than anything.
A frame whose seq is ahead but whose stamp went back (a clock set back) is taken: that is a time fault,
not a late frame, and each stage handles it as before (docs/reliability.md, "Time").
"""

from __future__ import annotations

import math

TAKEN, RESTART, DUPLICATE, LATE = "taken", "restart", "duplicate", "late"
#: the verdicts of a frame that is not processed
DROPPED = frozenset({DUPLICATE, LATE})


class ScanOrder:
    """The last frame taken and the counts of the dropped ones (``dropped_duplicate``, ``dropped_late``)
    and of the new sequences followed (``sequence_restarts``)."""

    def __init__(self, late_window: int) -> None:
        self.late_window = int(late_window)
        self.last_seq: int | None = None
        self.last_stamp = -math.inf
        self.dropped_duplicate = 0
        self.dropped_late = 0
        self.sequence_restarts = 0
        self.shift = 0  # after a RESTART: add to a seq of the old numbering to renumber it
        self.total_shift = 0  # the sum of every RESTART's shift: renumbers a seq of the first numbering

    def admit(self, seq: int, stamp: float) -> str:
        """TAKEN or RESTART if the frame is to be processed (it becomes the last taken), else DUPLICATE or
        LATE (counted; nothing else changes)."""
        seq = int(seq)
        later = bool(stamp > self.last_stamp)  # False for NaN
        verdict = TAKEN
        if self.last_seq is not None and seq <= self.last_seq:
            if not later and self.last_seq - seq <= self.late_window:
                if seq == self.last_seq:
                    self.dropped_duplicate += 1
                    return DUPLICATE
                self.dropped_late += 1
                return LATE
            self.sequence_restarts += 1
            self.shift = seq - (self.last_seq + 1)
            self.total_shift += self.shift
            verdict = RESTART
        self.last_seq = seq
        if math.isfinite(stamp):
            self.last_stamp = float(stamp)
        return verdict

    @property
    def stats(self) -> dict[str, int]:
        return {"dropped_duplicate": self.dropped_duplicate, "dropped_late": self.dropped_late,
                "sequence_restarts": self.sequence_restarts}
