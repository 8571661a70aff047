"""The scan rate a stage follows for its time base (``background.timebase_hz``, ``tracker.management.timebase_hz``).

Scan counts (eq. 6's weights, the freeze hold, the tracker's M-of-N and deletions) last as long as the scan
interval; a stage with a time base rescales them to the rate it measures. :class:`ScanRate` takes each scan
interval and says when to rescale: the median of the last :data:`RATE_INTERVALS` intervals, once it moved by
more than :data:`RATE_TOLERANCE` from the rate last rescaled to (a steady scanner's jitter does not).
"""

from __future__ import annotations

import math

import numpy as np

#: scan intervals the measured rate is the median of
RATE_INTERVALS = 25
#: relative change of that rate that rescales the counts
RATE_TOLERANCE = 0.02


class ScanRate:
    def __init__(self) -> None:
        self._intervals: list[float] = []  # the last scan intervals (s)
        self.hz = 0.0  # the rate last returned by update (0: not yet)

    def update(self, dt: float | None) -> float | None:
        """Take one scan interval ``dt`` (s; None, non-finite or ≤ 0 is ignored): the rate (Hz) to rescale to
        when it moved by more than RATE_TOLERANCE, else None."""
        if dt is None or not (math.isfinite(dt) and dt > 0.0):
            return None
        self._intervals.append(dt)
        del self._intervals[:-RATE_INTERVALS]
        rate = 1.0 / float(np.median(self._intervals))
        if self.hz > 0.0 and abs(rate - self.hz) <= RATE_TOLERANCE * self.hz:
            return None
        self.hz = rate
        return rate


def scaled_count(frames: int, scale: float) -> int:
    """A count of ``frames`` at ``scale`` times the rate: rounded half up, at least 1."""
    return max(1, math.floor(frames * scale + 0.5))
