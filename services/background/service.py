"""`artrack background`: stationary background attenuation on the bus (paper section I.B–C).

Subscribes ``…/driver/scan``, ``…/base/odom`` and ``…/tracker/verified``; publishes
``…/background/moving`` for every scan.

Determinism with ``artrack eval`` (docs/architecture.md): scan k is processed only after the Verified of
scan k−1 has arrived, waiting at most ``--feedback-wait-ms``, and only while the tracker is alive and has
sent a Verified before (``common.runtime.FeedbackGate``). Likewise, while odometry is flowing (an Odom
arrived in the last second) and the scan carries none, it waits at most ``--odom-wait-ms`` for an Odom
stamped at or after the scan. Scans are processed in arrival order; a wait never reorders them.
"""

from __future__ import annotations

import argparse
import math
import threading
import time
from collections import deque

from common import keys, schema
from common.runtime import FeedbackGate, Service, add_common_arguments, service_from_args
from services.background.pipeline import ODOM_SOURCES, BackgroundStage

ODOM_FLOWING_S = 1.0  # odometry counts as flowing if an Odom arrived this recently
# The first scan also waits (this long at most) for odometry that has not been heard yet: odometry and scans
# come from different processes, and a first scan processed without its odometry starts the map on ICP alone,
# which makes the distributed run differ from the in-process one. A robot without odometry pays this once.
FIRST_SCAN_ODOM_WAIT_S = 0.5
MAX_PENDING = 100  # scans waiting beyond this are processed without waiting


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument("--feedback-wait-ms", type=float, default=50.0,
                   help="longest wait for the tracker's Verified of the previous scan (default 50)")
    p.add_argument("--odom-wait-ms", type=float, default=50.0,
                   help="longest wait for odometry at or after the scan stamp while it flows (default 50)")


class BackgroundService:
    """Wires a :class:`BackgroundStage` to the bus (all methods run in the dispatch thread)."""

    def __init__(self, service: Service, stage: BackgroundStage, feedback_wait_s: float,
                 odom_wait_s: float) -> None:
        self.service, self.stage = service, stage
        self.feedback_wait_s, self.odom_wait_s = feedback_wait_s, odom_wait_s
        self.publish_moving = service.publisher(keys.MOVING)
        self.pending: deque[tuple[schema.Scan, float]] = deque()
        self.last_processed: int | None = None
        self.last_done = -math.inf  # monotonic time the last scan was published
        self.feedback = FeedbackGate(service, self.drain, stage.order)  # follows the stage's restarts
        self.last_odom_wall = -math.inf
        self.latest_odom_stamp = -math.inf
        self._timer_due = math.inf
        self._held_for = ""  # why the scan next in line was last held: "feedback", "odom", "both"
        self.frames = 0
        self.moving_points = 0
        self.counters = service.counters.extra
        self.counters.update(icp_fallbacks=0, odometry_jumps=0, resets=0, odom_source={s: 0 for s in ODOM_SOURCES},
                             feedback_timeouts=0, odom_timeouts=0, moving_points_per_frame=0.0,
                             moving_points_last=0)

    # ---- handlers

    def on_scan(self, msg: schema.Scan) -> None:
        self.pending.append((msg, time.monotonic()))
        self.drain()

    def on_odom(self, msg: schema.Odom) -> None:
        self.stage.on_odom(msg)
        self.last_odom_wall = time.monotonic()
        self.latest_odom_stamp = self.stage.odometry.latest_stamp  # follows a restart (stamps going back)
        self.drain()

    def on_verified(self, msg: schema.Verified) -> None:
        self.stage.on_verified(msg)
        self.feedback.verified(msg.scan_seq)
        self.drain()

    # ---- waiting and processing

    def _waits(self, scan: schema.Scan, now: float) -> tuple[bool, bool]:
        """(waiting for the Verified of the previous scan, waiting for odometry)."""
        feedback = self.feedback.waiting_for(self.last_processed)
        never_heard = self.last_processed is None and self.last_odom_wall == -math.inf
        odom = scan.odom is None and self.latest_odom_stamp < scan.stamp and (
            now - self.last_odom_wall < ODOM_FLOWING_S or never_heard)
        return feedback, odom

    def drain(self) -> None:
        while self.pending:
            scan, arrived = self.pending[0]
            now = time.monotonic()
            start = max(arrived, self.last_done)  # the wait starts when this scan is next in line
            feedback, odom = self._waits(scan, now)
            overflow = len(self.pending) > MAX_PENDING
            due = math.inf
            if feedback and not overflow:
                due = min(due, start + self.feedback_wait_s) if now < start + self.feedback_wait_s else due
            if odom and not overflow:
                wait = FIRST_SCAN_ODOM_WAIT_S if self.last_processed is None else self.odom_wait_s
                due = min(due, start + wait) if now < start + wait else due
            if math.isfinite(due):
                self._held_for = "feedback" if feedback and not odom else "odom" if not feedback else "both"
                self._wake_at(due)
                return
            if feedback:
                self.counters["feedback_timeouts"] += 1
            if odom:
                self.counters["odom_timeouts"] += 1
            self.pending.popleft()
            # how long the scan was held once next in line, by the reason it was held for (stats)
            held, reason, self._held_for = (now - start) * 1e3, self._held_for, ""
            self.service.record_ms("feedback_wait", held if reason in ("feedback", "both") else 0.0)
            self.service.record_ms("odom_wait", held if reason in ("odom", "both") else 0.0)
            self._process(scan)

    def _wake_at(self, due: float) -> None:
        if due >= self._timer_due:
            return
        self._timer_due = due
        delay = max(0.0, due - time.monotonic()) + 1e-3

        def fire() -> None:
            self._timer_due = math.inf
            self.drain()

        timer = threading.Timer(delay, lambda: self.service.call_soon(fire))
        timer.daemon = True
        timer.start()

    def _process(self, scan: schema.Scan) -> None:
        moving = self.stage.on_scan(scan)
        self.counters.update(self.stage.order.stats)
        if moving is None:  # a duplicated or late scan, dropped (common/scan_order.py)
            return
        self.publish_moving(moving)
        self.last_processed = scan.seq
        self.last_done = time.monotonic()
        d = moving.diagnostics
        reason = d.get("reset", "")
        if reason and reason != "first_scan":
            self.service.log.warning("background map reset", extra={"fields": {
                "reason": reason, "scan_seq": scan.seq, "stamp": scan.stamp, "beams": int(scan.ranges.shape[0])}})
        self.frames += 1
        self.moving_points += int(moving.beams.shape[0])
        self.counters["icp_fallbacks"] = self.stage.icp_fallbacks
        self.counters["odometry_jumps"] = self.stage.odometry_jumps
        self.counters["resets"] = self.stage.resets
        self.counters["odom_source"] = {s: int(self.stage.odom_sources.get(s, 0)) for s in ODOM_SOURCES}
        self.counters["moving_points_last"] = int(moving.beams.shape[0])
        self.counters["odometry_dropped"] = self.stage.odometry.dropped
        self.counters["moving_points_per_frame"] = round(self.moving_points / self.frames, 3)


def run(args: argparse.Namespace) -> int:
    with service_from_args("background", args) as service:
        node = BackgroundService(service, BackgroundStage(service.params), args.feedback_wait_ms / 1e3,
                                 args.odom_wait_ms / 1e3)
        service.subscribe(service.key(keys.SCAN), schema.Scan, node.on_scan)
        service.subscribe(service.key(keys.ODOM), schema.Odom, node.on_odom, counts_as_frame=False)
        service.subscribe(service.key(keys.VERIFIED), schema.Verified, node.on_verified, counts_as_frame=False)
        node.feedback.subscribe()
        service.run()
    return 0
