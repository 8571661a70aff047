"""Fault tests (issue 11): serial, bus, process, time and disk faults, fuzzing and a soak run.

Shared helpers of the fault test modules live here: a raw pseudo-terminal behind a symlink that can
vanish and come back, a bus collector that decodes what it hears, the pipeline services as processes and a
feeder that plays the driver in lockstep. Processes are started and waited for with common/launch.py.
"""

from __future__ import annotations

import json
import os
import threading
import time
import tty
from collections.abc import Callable, Sequence
from pathlib import Path

import zenoh

from common import schema
from common.launch import Launcher, alive_nodes, wait_for  # noqa: F401  (used by the fault tests from here)
from tests.conftest import Router


class Pty:
    """A pseudo-terminal pair in raw mode, reachable through a symlink that survives reopening: closing
    it makes the port vanish (reads on the slave fail with EIO); a new Pty on the same link brings it back."""

    def __init__(self, link: Path) -> None:
        self.link = link
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.name = os.ttyname(self.slave)
        tmp = link.with_name(link.name + ".new")
        os.symlink(self.name, tmp)
        os.replace(tmp, link)
        self.closed = False

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self.master, view)
            view = view[n:]

    def close(self) -> None:
        """The port vanishes. The link goes with it: the kernel reuses the /dev/pts number at once, and a
        link left behind would lead the reader to another program's terminal."""
        if not self.closed:
            self.closed = True
            if os.path.islink(self.link) and os.readlink(self.link) == self.name:
                os.unlink(self.link)
            os.close(self.master)
            os.close(self.slave)


class Collector:
    """Every message heard on a key expression, decoded by the last chunk of its key (the topic)."""

    def __init__(self, session: zenoh.Session, key_expr: str, classes: dict[str, type[schema.Message]],
                 *, node_of_stats: bool = True) -> None:
        self.items: list[tuple[str, schema.Message]] = []
        self.cond = threading.Condition()
        self.classes = classes
        self.undecodable = 0

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            cls = self.classes.get(key.rsplit("/", 1)[-1])
            if cls is None:
                return
            try:
                msg = schema.decode(sample.payload.to_bytes(), cls)
            except schema.SchemaError:  # our own garbage, heard back
                with self.cond:
                    self.undecodable += 1
                return
            with self.cond:
                self.items.append((key, msg))
                self.cond.notify_all()

        self.sub = session.declare_subscriber(key_expr, on_sample)

    def of(self, suffix: str) -> list[schema.Message]:
        """Messages whose key ends with ``suffix`` (e.g. ``"tracker/tracks"``), in arrival order."""
        with self.cond:
            return [m for k, m in self.items if k.endswith("/" + suffix)]

    def last_stats(self, node: str) -> schema.Stats | None:
        got = self.of(f"{node}/stats")
        return got[-1] if got else None  # type: ignore[return-value]

    def clear(self) -> None:
        with self.cond:
            self.items.clear()

    def wait(self, pred: Callable[[], bool], timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        with self.cond:
            while not pred():
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"timed out after {timeout} s waiting for {what}")
                self.cond.wait(min(left, 0.05))

    def close(self) -> None:
        self.sub.undeclare()


def log_records(log: Path) -> list[dict[str, object]]:
    """The JSON records of a service's log file (other lines skipped)."""
    out = []
    for line in log.read_text(errors="replace").splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if isinstance(rec, dict):
            out.append(rec)
    return out


PIPELINE = ("background", "classifier", "tracker")


class Pipeline(Launcher):
    """background, classifier and tracker as processes on ``router`` for ``robot``, each logging to
    ``folder/<node>.log``; the classifier keeps its model under ``folder/state``."""

    def __init__(self, router: Router, robot: str, folder: Path, *, extra: dict[str, Sequence[str]] | None = None,
                 ) -> None:
        super().__init__(folder, env={"ARTRACK_ZENOH_CONNECT": router.endpoint})
        self.robot = robot
        self.state_dir = folder / "state"
        extra = extra or {}
        for node in PIPELINE:
            args = ["--robot", robot, *extra.get(node, ())]
            if node == "classifier":
                args += ["--state-dir", str(self.state_dir), "--fleet-query-s", "0.2"]
            if node == "tracker":
                args += ["--state-dir", str(self.state_dir)]
            self.start(node, node, *args)

    @property
    def model_path(self) -> Path:
        return self.state_dir / self.robot / "model.msgpack"


class LockstepFeeder:
    """Plays the driver (and the robot base): Odom k, Scan k, then waits for the Tracks of scan k."""

    def __init__(self, session: zenoh.Session, bus: Collector, fleet: str, robot: str) -> None:
        from common import keys

        self.scan = session.declare_publisher(keys.key(fleet, robot, *keys.SCAN))
        self.odom = session.declare_publisher(keys.key(fleet, robot, *keys.ODOM))
        self.bus = bus

    def wait_matching(self, timeout: float = 10.0) -> None:
        """Until the publishers know of their subscribers: a put before that is silently not sent (the
        first Odom would be lost and the first scan run on ICP alone)."""
        wait_for(lambda: self.scan.matching_status.matching and self.odom.matching_status.matching, timeout,
                 "subscribers of scan and odom")

    def tracks_of(self, seq: int) -> schema.Message | None:
        for m in reversed(self.bus.of("tracker/tracks")):
            if m.scan_seq == seq:  # type: ignore[attr-defined]
                return m
        return None

    def step(self, scan: schema.Scan, odoms: list[schema.Odom], timeout: float = 10.0) -> schema.Message:
        for odom in odoms:
            self.odom.put(schema.encode(odom))
        self.scan.put(schema.encode(scan))
        self.bus.wait(lambda: self.tracks_of(scan.seq) is not None, timeout, f"the tracks of scan {scan.seq}")
        return self.tracks_of(scan.seq)  # type: ignore[return-value]

    def close(self) -> None:
        self.scan.undeclare()
        self.odom.undeclare()
