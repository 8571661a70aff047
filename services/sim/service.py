"""`artrack sim SCENARIO`: the simulated robot on the bus. For an S300 scenario it opens a pseudo-terminal
(raw mode, so bytes pass unchanged), points ``--pty-link`` (default ``/tmp/artrack-s300-<robot>``) at its
slave side for the driver to open like a serial port, then for each frame k in real time at
``rate_hz × --speed``: publishes the `Odom` messages delivered before scan k on `…/base/odom` (by default one,
stamp k / rate_hz; with ``odom_rate_hz`` / ``odom_latency_s`` 0, 1 or several, the same as ``artrack eval``
feeds its in-process chain) and `Truth` on `…/sim/truth` (seq = scan_seq = k, stamp = k / rate_hz), and
writes the S300 telegram of frame k to the pty. Nothing reading the pty is fine: as on a serial line, a
backlog that fills the kernel's pty buffer (about 18 kB) is discarded (stats ``pty_flushes``), so a driver
that starts late or falls behind reads fresh telegrams.

Scanner models without a telegram (``[scanner] model = "lms1xx"``, ``"urg-04lx"``): no pty and no driver;
the sim publishes the scan itself on `…/driver/scan` after the odometry and truth of the frame, stamped by
the scan clock (k / rate_hz) as the driver would.

``--lockstep``: wait until the `…/driver/alive` (S300; else `…/background/alive`) and `…/tracker/alive`
tokens exist before frame 0, and after sending frame k wait (at most ``--lockstep-timeout`` s) for a new
`Tracks` on `…/tracker/tracks` before frame k+1, so a slow pipeline sees every frame. Exits 0 at the end of
the scenario (2 on a bad scenario or link path). Stats ``extra``: frame, frames_total, lockstep_timeouts,
pty_flushes.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import fcntl
import os
import select
import struct
import termios
import threading
import time
import tty
from pathlib import Path

from common import keys, schema
from common.runtime import Service, add_common_arguments, service_from_args
from services.driver.serial_reader import pty_link_owner, remove_pty_owner, write_pty_owner
from services.sim.scenario import ScenarioError, load_scenario
from services.sim.simulator import Simulator, odom_messages, truth_message


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument("scenario", help="scenario file (.toml) or a bundled name (paper, static, crowded_lab, "
                                    "new_shape)")
    p.add_argument("--pty-link", default=None, metavar="PATH",
                   help="symlink to the pty slave for the driver (default /tmp/artrack-s300-<robot>)")
    p.add_argument("--speed", type=float, default=1.0, metavar="FACTOR",
                   help="real-time factor (2 = twice as fast as the scanner rate)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="override duration_s")
    p.add_argument("--lockstep", action="store_true",
                   help="wait for driver and tracker, then for each frame's Tracks before the next frame")
    p.add_argument("--lockstep-timeout", type=float, default=2.0, metavar="S",
                   help="longest wait for Tracks per frame in --lockstep")


class PtyLink:
    """A raw pseudo-terminal whose slave is reachable through a symlink; writes never block."""

    def __init__(self, link: Path) -> None:
        if link.exists() and not link.is_symlink():
            raise FileExistsError(f"{link} exists and is not a symlink; refusing to replace it")
        owner = pty_link_owner(link) if link.is_symlink() else None
        if owner is not None and owner != os.getpid():
            raise FileExistsError(f"{link} is the pty link of a running simulator (pid {owner}); refusing to "
                                  f"replace it")
        # a link left by a simulator that is gone (kill -9) is stale: it is replaced below
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # no echo, no line editing, no CR/LF translation: bytes pass unchanged
        self.slave_name = os.ttyname(self.slave)
        os.set_blocking(self.master, False)
        self.link = link
        tmp = link.with_name(f".{link.name}.{os.getpid()}")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        os.symlink(self.slave_name, tmp)
        write_pty_owner(link, self.slave_name)  # before the link: a driver never sees the link ownerless
        os.replace(tmp, link)  # atomic: a driver polling the link never sees it missing
        self.pending = bytearray()
        self.flushes = 0

    def send(self, data: bytes) -> None:
        """Queue one telegram. Like a serial line whose reader fell behind: when the kernel's pty buffer
        (about 16 telegrams) is still full as the next telegram comes, the backlog is discarded, so a late
        or slow reader gets fresh telegrams rather than old ones."""
        if self.pending:
            termios.tcflush(self.slave, termios.TCIFLUSH)
            self.pending.clear()
            self.flushes += 1
        self.pending += data
        self.flush()

    def flush(self) -> None:
        while self.pending:
            try:
                n = os.write(self.master, self.pending)
            except BlockingIOError:
                return
            del self.pending[:n]

    def wait(self, timeout: float) -> None:
        """Sleep up to ``timeout`` s, writing queued bytes as the pty drains and discarding input."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            r, w, _ = select.select([self.master], [self.master] if self.pending else [], [], left)
            if r:
                with contextlib.suppress(OSError):
                    os.read(self.master, 4096)
            if w:
                self.flush()

    def unread(self) -> int:
        """Bytes written but not yet read by the other side."""
        buf = fcntl.ioctl(self.slave, termios.FIONREAD, struct.pack("i", 0))
        return len(self.pending) + int(struct.unpack("i", buf)[0])

    def close(self, drain_s: float = 2.0) -> None:
        deadline = time.monotonic() + drain_s
        while self.unread() and time.monotonic() < deadline:
            self.wait(0.02)
        with contextlib.suppress(OSError):
            if os.readlink(self.link) == self.slave_name:
                self.link.unlink()
                remove_pty_owner(self.link)
        os.close(self.master)
        os.close(self.slave)


#: Lockstep: the longest wait (all topics together) for the sim's publishers to see their subscribers.
READER_MATCH_TIMEOUT_S = 2.0


class SimRunner:
    """The frame loop (in its own thread; the main thread dispatches bus messages)."""

    def __init__(self, svc: Service, sim: Simulator, pty: PtyLink | None, args: argparse.Namespace) -> None:
        self.svc, self.sim, self.pty, self.args = svc, sim, pty, args
        self.publish_odom = svc.publisher(keys.ODOM)
        self.publish_truth = svc.publisher(keys.TRUTH)
        self.publish_scan = None if sim.has_telegram else svc.publisher(keys.SCAN)
        self.done = threading.Event()
        self.error: BaseException | None = None
        self.tracks_seen = 0
        self.tracks_cond = threading.Condition()
        self.lockstep_timeouts = 0
        svc.counters.extra.update(frame=-1, frames_total=sim.n_frames, lockstep_timeouts=0, pty_flushes=0)
        if args.lockstep:
            svc.subscribe(svc.key(keys.TRACKS), schema.Tracks, self.on_tracks, counts_as_frame=True)

    def on_tracks(self, _msg: schema.Tracks) -> None:
        with self.tracks_cond:
            self.tracks_seen += 1
            self.tracks_cond.notify_all()

    def wait_ready(self) -> bool:
        """Lockstep: wait for the liveliness tokens of what reads the sim's scans, and of the tracker."""
        reader = "driver" if self.sim.has_telegram else "background"
        need = [keys.alive_key(self.svc.fleet, self.svc.robot, node) for node in (reader, "tracker")]
        self.svc.log.info("waiting", extra={"fields": {"for": need}})
        while not self.svc.stop_event.is_set():
            if all(list(self.svc.session.liveliness().get(k, timeout=1.0)) for k in need):
                break
            self.wait(0.2)
        else:
            return False
        # A liveliness token says the reader is up, not that this session's publishers know its subscriber
        # yet, and a put before that may not be sent (the driver waits the same way for its first scan,
        # Service.wait_for_subscribers); in lockstep a lost first Odom or Scan would change the run.
        topics = [keys.ODOM, keys.TRUTH] + ([keys.SCAN] if self.publish_scan is not None else [])
        deadline = time.monotonic() + READER_MATCH_TIMEOUT_S
        for topic in topics:
            if not self.svc.wait_for_subscribers(topic, max(0.0, deadline - time.monotonic())):
                if self.svc.stop_event.is_set():
                    return False
                self.svc.log.warning("no subscriber yet; sending anyway", extra={"fields": {"topic": "/".join(topic)}})
        return True

    def wait(self, timeout: float) -> None:
        if self.pty is not None:
            self.pty.wait(timeout)
        elif timeout > 0:
            self.svc.stop_event.wait(timeout)

    def run(self) -> None:
        try:
            self._run()
        except BaseException as exc:  # reported by run(); the thread must not die silently
            self.error = exc
        finally:
            self.done.set()

    def _run(self) -> None:
        robot, stop = self.svc.robot, self.svc.stop_event
        if self.args.lockstep and not self.wait_ready():
            return
        period = 1.0 / (self.sim.rate_hz * self.args.speed)
        t0 = time.monotonic()
        for frame in self.sim.frames():
            if stop.is_set():
                return
            self.wait(t0 + frame.index * period - time.monotonic())
            seen = self.tracks_seen
            for odom in odom_messages(frame, robot):
                self.publish_odom(odom)
            self.publish_truth(truth_message(frame, robot, frame.index))
            if self.pty is not None:
                self.pty.send(frame.telegram)
            elif self.publish_scan is not None:
                self.publish_scan(self.sim.scan_message(frame, robot, frame.index))
            extra = self.svc.counters.extra
            extra["frame"] = frame.index
            extra["pty_flushes"] = self.pty.flushes if self.pty is not None else 0
            if self.args.lockstep and not self._wait_tracks(seen):
                self.lockstep_timeouts += 1
                extra["lockstep_timeouts"] = self.lockstep_timeouts
                if not stop.is_set():
                    self.svc.rlog.warning("lockstep_timeout", "no Tracks for frame in time", frame=frame.index)

    def _wait_tracks(self, seen: int) -> bool:
        deadline = time.monotonic() + self.args.lockstep_timeout
        while self.tracks_seen <= seen and not self.svc.stop_event.is_set():
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            if self.pty is not None:
                self.pty.flush()
            with self.tracks_cond:
                self.tracks_cond.wait(min(left, 0.02))
        return True


def run(args: argparse.Namespace) -> int:
    try:
        scenario = load_scenario(args.scenario)
        if args.duration is not None:
            if not args.duration > 0:
                raise ScenarioError(f"--duration must be > 0, got {args.duration}")
            scenario = dataclasses.replace(scenario, duration_s=float(args.duration))
        if not args.speed > 0:
            raise ScenarioError(f"--speed must be > 0, got {args.speed}")
        sim = Simulator(scenario)
    except ScenarioError as exc:
        print(f"artrack sim: {exc}", flush=True)
        return 2
    link = Path(args.pty_link or f"/tmp/artrack-s300-{args.robot}")
    pty: PtyLink | None = None
    if sim.has_telegram:
        try:
            pty = PtyLink(link)
        except OSError as exc:
            print(f"artrack sim: cannot create the pty link: {exc}", flush=True)
            return 2
    stopped = False
    try:
        with service_from_args("sim", args) as svc:
            if pty is not None:
                svc.log.info("pty", extra={"fields": {"link": str(link), "slave": pty.slave_name,
                                                      "scenario": scenario.name, "frames": sim.n_frames}})
            else:
                svc.log.info("scans on the bus", extra={"fields": {"model": scenario.scanner.model,
                                                                   "scenario": scenario.name,
                                                                   "frames": sim.n_frames}})
            runner = SimRunner(svc, sim, pty, args)
            worker = threading.Thread(target=runner.run, name="sim-frames", daemon=True)
            worker.start()
            svc.run(until=runner.done.is_set)
            stopped = svc.stop_event.is_set()  # SIGTERM / SIGINT: stop at once, no drain
            svc.stop()
            worker.join()
            if runner.error is not None:
                svc.log.error("sim failed", extra={"fields": {"error": repr(runner.error)}})
                return 1
    finally:
        if pty is not None:
            pty.close(drain_s=0.0 if stopped else 2.0)
    return 0
