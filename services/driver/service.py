"""`artrack driver`: publish `…/driver/scan` from one source — an S300 on a serial port (or the
simulator's pseudo-terminal), a raw byte capture, or a recording (`.npz`, CARMEN `.clf`/`.log`[.gz]).

Telegram sources (serial, capture) keep the central ``scanner.fov_deg`` of the readings, treat ranges
beyond ``scanner.max_range_m`` as no return and apply the mounting (beams.py; the parameter tree's
``scanner`` table). Stamps: ``--clock host`` is the host time
of arrival corrected for transmission time (serial) or of publication (capture); ``--clock scan`` is
``scan_number / scanner.rate_hz``, deterministic, for the simulator and captures. Recordings are published as
stored (their own stamps, beams and ranges; recordings.py), exactly as `artrack eval` sees them; when they
carry odometry, an `Odom` on `…/base/odom` precedes each scan of the same stamp (and Scan.odom is set).

File sources are replayed ``--speed realtime`` or ``fast``; with ``--lockstep`` the driver waits for the
tracker's liveliness token before the first scan and publishes scan k+1 only after a `Tracks` message
with ``scan_seq >= k`` (or ``--lockstep-timeout`` seconds). The driver exits 0 at the end of a file
source. Scan.seq counts published scans from 0. Stats ``extra``: telegrams, crc_errors, skipped_bytes,
reconnects, connected, stale (and lockstep_timeouts).
"""

from __future__ import annotations

import argparse
import logging
import threading
import time

import zenoh

from common import keys, schema
from common.errors import InputError
from common.runtime import Service, add_common_arguments, service_from_args, setup_logging
from services.driver.beams import telegram_to_scan
from services.driver.capture import iter_capture
from services.driver.recordings import Recording, RecordingError, read_recording, record_to_odom, record_to_scan
from services.driver.s300 import S300Telegram, TelegramDecoder
from services.driver.serial_reader import SerialReader

#: Longest pause honoured between two recorded scans in real-time replay (gaps in logs are skipped).
MAX_REPLAY_GAP_S = 2.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    src = p.add_argument_group("source (exactly one)").add_mutually_exclusive_group(required=True)
    src.add_argument("--serial", metavar="PORT", help="serial port of the S300 (or a pty / symlink to one)")
    src.add_argument("--capture", metavar="FILE", help="a raw byte capture of S300 telegrams")
    src.add_argument("--recording", metavar="FILE", help="a recording: .npz, .clf, .clf.gz, .log, .log.gz")
    p.add_argument("--baud", type=int, default=500_000, help="serial baud rate (8N1; default 500000)")
    # the beams published (span, field of view, range limit, mounting) and the scan rate of --clock scan and
    # capture replay are the tree's `scanner` table (--preset, --params, --set scanner.fov_deg=270, ...)
    t = p.add_argument_group("timing")
    t.add_argument("--clock", choices=("host", "scan"), default="host",
                   help="stamps of telegram sources: host arrival time, or scan_number / scanner.rate_hz")
    t.add_argument("--speed", choices=("realtime", "fast"), default="realtime",
                   help="file source replay speed")
    t.add_argument("--lockstep", action="store_true",
                   help="file sources: publish scan k+1 only after the tracker answered scan k")
    t.add_argument("--lockstep-timeout", type=float, default=2.0, help="seconds to wait for Tracks")
    t.add_argument("--wait-subscribers", type=float, default=10.0, metavar="S",
                   help="file sources: wait up to S seconds for a subscriber of the scans before the first "
                        "(default 10)")


class Driver:
    """Turns telegrams or recorded scans into published messages; one instance per process."""

    def __init__(self, service: Service, args: argparse.Namespace) -> None:
        self.service, self.args, self.cfg = service, args, service.params.scanner
        self.publish_scan = service.publisher(keys.SCAN)
        self.publish_odom = service.publisher(keys.ODOM)
        self.seq = 0
        self.odom_seq = 0
        self.lockstep_timeouts = 0
        self._answered = threading.Condition()
        self._answered_seq = -1
        self._tracker_alive = threading.Event()
        self.decoder: TelegramDecoder | None = None
        self._t0: float | None = None

    # ---- telegrams

    def on_telegram(self, tel: S300Telegram, host_stamp: float) -> None:
        stamp = tel.scan / self.cfg.rate_hz if self.args.clock == "scan" else host_stamp
        scan = telegram_to_scan(tel, self.cfg, robot=self.service.robot, seq=self.seq, stamp=stamp)
        self.publish_scan(scan)
        self.seq += 1

    # ---- lockstep

    def enable_lockstep(self) -> None:
        self.service.subscribe(self.service.key(keys.TRACKS), schema.Tracks, self._on_tracks,
                               counts_as_frame=False)
        alive = keys.alive_key(self.service.fleet, self.service.robot, keys.TRACKS[0])

        def on_alive(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                self._tracker_alive.set()

        self.service.declare(self.service.session.liveliness().declare_subscriber(alive, on_alive,
                                                                                   history=True))

    def _on_tracks(self, msg: schema.Tracks) -> None:
        with self._answered:
            self._answered_seq = max(self._answered_seq, msg.scan_seq)
            self._answered.notify_all()

    def wait_for_tracker(self) -> bool:
        stop = self.service.stop_event
        warned = time.monotonic()
        while not self._tracker_alive.wait(0.1):
            if stop.is_set():
                return False
            if time.monotonic() - warned > 5.0:
                warned = time.monotonic()
                self.service.log.info("lockstep: waiting for the tracker's liveliness token")
        return True

    def wait_answer(self, seq: int) -> None:
        deadline = time.monotonic() + self.args.lockstep_timeout
        with self._answered:
            while self._answered_seq < seq and not self.service.stop_event.is_set():
                left = deadline - time.monotonic()
                if left <= 0:
                    self.lockstep_timeouts += 1
                    self.service.rlog.warning("lockstep_timeout", "no Tracks for scan in time", seq=seq)
                    return
                self._answered.wait(min(left, 0.1))

    # ---- file sources

    def replay_capture(self) -> None:
        self.decoder = decoder = TelegramDecoder()
        with open(self.args.capture, "rb") as f:
            for k, tel in enumerate(iter_capture(f, decoder)):
                self._pace(k / self.cfg.rate_hz)
                if not self._before_publish():
                    return
                self.on_telegram(tel, time.time())
                self._after_publish()

    def replay_recording(self, rec: Recording) -> None:
        t_prev: float | None = None
        offset = 0.0
        robot = self.service.robot
        for r in rec.scans:
            if t_prev is not None:
                offset += min(max(r.stamp - t_prev, 0.0), MAX_REPLAY_GAP_S)
            t_prev = r.stamp
            self._pace(offset)
            if not self._before_publish():
                return
            odom = record_to_odom(r, robot=robot, seq=self.odom_seq)
            if odom is not None:
                self.publish_odom(odom)
                self.odom_seq += 1
            self.publish_scan(record_to_scan(r, robot=robot, seq=self.seq))
            self.seq += 1
            self._after_publish()

    def _pace(self, offset_s: float) -> None:
        if self.args.speed != "realtime":
            return
        if self._t0 is None:
            self._t0 = time.monotonic()
        delay = self._t0 + offset_s - time.monotonic()
        if delay > 0:
            self.service.stop_event.wait(delay)

    def _before_publish(self) -> bool:
        if self.service.stop_event.is_set():
            return False
        if self.seq == 0:
            if self.args.lockstep and not self.wait_for_tracker():
                return False
            # the first scans of a replay must not go out before anyone listens (they would be lost)
            if not self.service.wait_for_subscribers(keys.SCAN, self.args.wait_subscribers):
                if self.service.stop_event.is_set():
                    return False
                self.service.log.warning("no subscriber of the scans yet; replaying anyway",
                                         extra={"fields": {"waited_s": self.args.wait_subscribers}})
        return True

    def _after_publish(self) -> None:
        if self.args.lockstep:
            self.wait_answer(self.seq - 1)


def _update_stats(service: Service, driver: Driver, reader: SerialReader | None) -> None:
    extra = service.counters.extra
    if reader is not None:
        extra.update(reader.counters())
    else:
        dec = driver.decoder
        extra.update(dec.counters() if dec is not None
                     else {"telegrams": 0, "crc_errors": 0, "skipped_bytes": 0})
        extra.update({"reconnects": 0, "connected": True, "stale": 0})
    extra["lockstep_timeouts"] = driver.lockstep_timeouts


def run(args: argparse.Namespace) -> int:
    if args.baud <= 0:
        raise InputError(f"--baud {args.baud}: must be a positive number of bits per second (the S300: 500000)")
    if args.wait_subscribers < 0:
        raise InputError(f"--wait-subscribers {args.wait_subscribers}: must not be negative")
    # a bad file source is reported before connecting (the bus may not be there to say anything on)
    recording: Recording | None = None
    try:
        if args.recording:
            recording = read_recording(args.recording)
        elif args.capture:
            with open(args.capture, "rb"):
                pass
    except (RecordingError, OSError) as exc:
        setup_logging(args.log_level)
        logging.getLogger("artrack.driver").error("cannot read the source", extra={"fields": {"error": str(exc)}})
        return 2
    service = service_from_args("driver", args)
    with service:
        driver = Driver(service, args)
        if args.serial:
            reader = SerialReader(args.serial, driver.on_telegram, baud=args.baud)
            service.before_stats(lambda: _update_stats(service, driver, reader))
            _update_stats(service, driver, reader)
            reader.start()
            try:
                service.run()
            finally:
                reader.stop()
            return 0
        if args.lockstep:
            driver.enable_lockstep()
        result: list[int] = []

        def worker() -> None:
            try:
                if recording is not None:
                    driver.replay_recording(recording)
                else:
                    driver.replay_capture()
                result.append(0)
            except (RecordingError, OSError) as exc:
                service.log.error("cannot replay source", extra={"fields": {"error": str(exc)}})
                result.append(2)
            except Exception as exc:
                service.log.exception("replay failed", extra={"fields": {"error": repr(exc)}})
                result.append(1)

        service.before_stats(lambda: _update_stats(service, driver, None))
        _update_stats(service, driver, None)
        thread = threading.Thread(target=worker, name="driver-replay", daemon=True)
        thread.start()
        service.run(until=lambda: bool(result))
        service.stop()
        thread.join(timeout=5.0)
        _update_stats(service, driver, None)
        time.sleep(0.2)  # let the last samples leave before the session closes
        return result[0] if result else 0
