"""`artrack classifier` as a real process on a real router: persistence across kill -9, fleet join,
a corrupt model file, and waiting for the tracker's feedback."""

from __future__ import annotations

import queue
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from common import schema
from services.classifier.model import ModelStore
from tests.conftest import Router
from tests.test_classifier_model import arc_scan, verified


def start_classifier(router: Router, robot: str, model_file: Path, *extra: str) -> subprocess.Popen[bytes]:
    """``artrack classifier`` for ``robot``, logging (as text) to the router's ``classifier-<robot>.log``."""
    return router.start(f"classifier-{robot}", "classifier", "--robot", robot, "--model-file", str(model_file),
                        "--fleet-query-s", "1.0", *extra, env={"ARTRACK_LOG_FORMAT": "text"})


class Bus:
    """The test's side of the bus for one robot: publish moving/verified, collect clusters/models."""

    def __init__(self, session: zenoh.Session, robot: str) -> None:
        self.s, self.robot = session, robot
        self.moving = session.declare_publisher(f"artrack/{robot}/background/moving")
        self.verified = session.declare_publisher(f"artrack/{robot}/tracker/verified")
        self.clusters: queue.Queue[schema.Clusters] = queue.Queue()
        self.models: queue.Queue[schema.Model] = queue.Queue()
        self._subs = [
            session.declare_subscriber(f"artrack/{robot}/classifier/clusters", lambda s: self.clusters.put(
                schema.decode(s.payload.to_bytes(), schema.Clusters))),
            session.declare_subscriber(f"artrack/{robot}/classifier/model", lambda s: self.models.put(
                schema.decode(s.payload.to_bytes(), schema.Model))),
        ]

    def scan(self, msg: schema.Moving, timeout: float = 10.0) -> schema.Clusters:
        """Publish a scan and wait for its clusters (re-publishing until the service is up)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.moving.put(schema.encode(msg))
            try:
                while True:
                    c = self.clusters.get(timeout=0.3)
                    if c.scan_seq == msg.scan_seq:
                        return c
            except queue.Empty:
                continue
        raise TimeoutError(f"no clusters for scan {msg.scan_seq}")

    def query_model(self, timeout: float = 10.0) -> schema.Model:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for reply in self.s.get(f"artrack/{self.robot}/classifier/model", timeout=1.0):
                if reply.ok is not None:
                    return schema.decode(reply.ok.payload.to_bytes(), schema.Model)
            time.sleep(0.1)
        raise TimeoutError("no model reply")

    def wait_model(self, version: int, timeout: float = 10.0) -> schema.Model:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                m = self.models.get(timeout=0.2)
            except queue.Empty:
                continue
            if m.version >= version:
                return m
        raise TimeoutError(f"no model of version {version}")


def learn_legs(bus: Bus, n: int) -> None:
    for k in range(n):
        c = bus.scan(arc_scan(k, (2.0, 0.3 + 0.01 * k)))
        assert len(c.category) == 1
        bus.verified.put(schema.encode(verified(k, [0], [1])))


def wait_file_version(path: Path, version: int, timeout: float = 10.0) -> schema.Model:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists():
            m = ModelStore(path).load()
            if m is not None and m.version >= version:
                return m
        time.sleep(0.05)
    raise TimeoutError(f"model file never reached version {version}")


def test_model_survives_kill_9(router: Router, zenoh_client: zenoh.Session, tmp_path: Path) -> None:
    path = tmp_path / "r1" / "model.msgpack"
    start_classifier(router, "r1", path)
    bus = Bus(zenoh_client, "r1")
    try:
        learn_legs(bus, 12)
        last = bus.scan(arc_scan(12, (2.0, 0.42)))  # processed after the last verified: all learned
        assert last.category.tolist() == [0]
        published = bus.wait_model(12)
        on_disk = wait_file_version(path, published.version)
        assert on_disk.weights.shape == (1, 28) and on_disk.votes[0] >= 10.0  # 12 votes, ≥ 1 forgotten
        router.kill("classifier-r1")
        start_classifier(router, "r1", path)
        restored = bus.query_model()
        assert restored.version == on_disk.version
        np.testing.assert_array_equal(restored.weights, on_disk.weights)
        np.testing.assert_array_equal(restored.votes, on_disk.votes)
        c = bus.scan(arc_scan(100, (2.0, 0.35)))
        assert c.category.tolist() == [0] and c.dominant.tolist() == [True]
    finally:
        router.stop("classifier-r1")


def test_new_robot_recognises_fleet_shapes_from_first_frame(router: Router, zenoh_client: zenoh.Session,
                                                            tmp_path: Path) -> None:
    start_classifier(router, "r1", tmp_path / "r1.msgpack")
    try:
        bus1 = Bus(zenoh_client, "r1")
        learn_legs(bus1, 6)
        bus1.wait_model(6)
        start_classifier(router, "r2", tmp_path / "r2.msgpack")
        bus2 = Bus(zenoh_client, "r2")
        first = bus2.scan(arc_scan(0, (2.5, -0.4)))
        assert first.category.tolist() == [0] and first.dominant.tolist() == [True]
        assert first.votes.tolist() == bus1.query_model().votes.tolist() and first.votes[0] >= 5.0
        assert bus2.query_model().weights.shape == (0, 28)  # r2's own model is still empty
    finally:
        router.stop_all()


def test_corrupt_model_file_is_kept_aside_and_service_runs(router: Router, zenoh_client: zenoh.Session,
                                                           tmp_path: Path) -> None:
    path = tmp_path / "model.msgpack"
    path.write_bytes(b"garbage")
    start_classifier(router, "r3", path)
    try:
        bus = Bus(zenoh_client, "r3")
        c = bus.scan(arc_scan(0, (2.0, 0.3)))
        assert c.category.tolist() == [-1]
        aside = list(tmp_path.glob("model.msgpack.rejected-*"))
        assert len(aside) == 1 and aside[0].read_bytes() == b"garbage"
    finally:
        router.stop("classifier-r3")
    assert "refused" in router.log("classifier-r3").read_text()


def test_waits_for_feedback_of_the_previous_scan(router: Router, zenoh_client: zenoh.Session,
                                                 tmp_path: Path) -> None:
    """With a live tracker that has sent Verified before, scan k is classified only after Verified k−1
    (here it arrives 0.3 s late, inside a 5 s wait), so scan k already sees what k−1 taught."""
    start_classifier(router, "r4", tmp_path / "m.msgpack", "--feedback-wait-ms", "5000")
    token: Any = zenoh_client.liveliness().declare_token("artrack/r4/tracker/alive")
    try:
        bus = Bus(zenoh_client, "r4")
        bus.scan(arc_scan(0, (2.0, 0.3)))
        bus.verified.put(schema.encode(verified(0, [], [])))  # the tracker has spoken: gating on
        time.sleep(0.3)
        bus.moving.put(schema.encode(arc_scan(1, (2.0, 0.3))))
        bus.moving.put(schema.encode(arc_scan(2, (2.0, 0.31))))  # must wait for Verified 1
        time.sleep(0.3)
        assert bus.clusters.get(timeout=5).scan_seq == 1
        assert bus.clusters.empty()
        bus.verified.put(schema.encode(verified(1, [0], [5])))
        c2 = bus.clusters.get(timeout=5)
        assert c2.scan_seq == 2 and c2.category.tolist() == [0]
    finally:
        token.undeclare()
        router.stop("classifier-r4")


def test_goes_on_waiting_for_feedback_after_a_driver_restart(router: Router, zenoh_client: zenoh.Session,
                                                            tmp_path: Path) -> None:
    """The driver restarts after scan 501 (seqs from 0 again, stamps go on): scan 1 of the new numbering is
    still classified only after Verified 0, so it sees what scan 0 taught, as in the in-process chain
    (before: the gate kept 501 as the highest scan verified and never waited again until the new seqs
    passed it; scan 1 was classified at once, category −1)."""
    start_classifier(router, "r6", tmp_path / "m.msgpack", "--feedback-wait-ms", "5000")
    token: Any = zenoh_client.liveliness().declare_token("artrack/r6/tracker/alive")
    try:
        bus = Bus(zenoh_client, "r6")
        bus.scan(arc_scan(500, (2.0, 0.3)))
        bus.verified.put(schema.encode(verified(500, [], [])))  # the tracker has spoken: gating on
        time.sleep(0.3)
        bus.moving.put(schema.encode(arc_scan(501, (2.0, 0.3))))
        assert bus.clusters.get(timeout=5).scan_seq == 501
        bus.verified.put(schema.encode(verified(501, [], [])))
        restart = arc_scan(0, (2.0, 0.3))
        restart.stamp = 502 * 0.08  # time goes on
        bus.moving.put(schema.encode(restart))
        assert bus.clusters.get(timeout=5).scan_seq == 0
        after = arc_scan(1, (2.0, 0.31))
        after.stamp = 503 * 0.08
        bus.moving.put(schema.encode(after))  # must wait for Verified 0
        time.sleep(0.5)
        assert bus.clusters.empty()
        bus.verified.put(schema.encode(verified(0, [0], [5])))
        c1 = bus.clusters.get(timeout=5)
        assert c1.scan_seq == 1 and c1.category.tolist() == [0]
    finally:
        token.undeclare()
        router.stop("classifier-r6")


def test_model_saved_at_shutdown(router: Router, zenoh_client: zenoh.Session, tmp_path: Path) -> None:
    path = tmp_path / "model.msgpack"
    start_classifier(router, "r5", path, "--feedback-wait-ms", "5000")
    token: Any = zenoh_client.liveliness().declare_token("artrack/r5/tracker/alive")
    try:
        bus = Bus(zenoh_client, "r5")
        learn_legs(bus, 3)
        final = bus.scan(arc_scan(3, (2.0, 0.33)))  # gated: processed after Verified 2 was learned
        assert final.votes[0] >= 2.0
    finally:
        assert router.stop("classifier-r5", timeout=10) == 0
        token.undeclare()
    saved = ModelStore(path).load()
    assert saved is not None and saved.weights.shape == (1, 28)
    # every learned step is in the file: 3 verified clusters, at most one count forgotten meanwhile
    assert saved.version >= 3 and saved.votes[0] >= 2.0
    assert bus.wait_model(saved.version).version == saved.version  # the last publish matches the file


def test_restarted_classifier_without_its_file_is_taken_by_the_fleet_at_once(router: Router,
                                                                            zenoh_client: zenoh.Session,
                                                                            tmp_path: Path) -> None:
    """r1 runs a model of version 40; it is killed, its file deleted and it starts again: its new epoch (a
    few versions only) replaces the version-40 model in r2's view at once (before epochs: ignored until its
    version passed 40)."""
    from tests.test_classifier_model import make_model

    path = tmp_path / "r1.msgpack"
    ModelStore(path, "r1").save(make_model("r1", 40, 3, 5, epoch=1))
    start_classifier(router, "r1", path)
    try:
        bus1 = Bus(zenoh_client, "r1")
        assert bus1.query_model().version == 40
        start_classifier(router, "r2", tmp_path / "r2.msgpack")
        bus2 = Bus(zenoh_client, "r2")
        assert len(bus2.scan(arc_scan(0, (2.5, -0.4))).votes) == 3  # r2's view: r1's three categories
        router.kill("classifier-r1")
        path.unlink()
        while not bus1.models.empty():
            bus1.models.get()  # the models of the killed process
        start_classifier(router, "r1", path)
        learn_legs(bus1, 3)
        new = bus1.wait_model(3)
        assert new.epoch > 1 and new.version < 40 and new.weights.shape == (1, 28)
        deadline, votes = time.monotonic() + 10.0, None
        for k in range(1, 1000):
            votes = bus2.scan(arc_scan(k, (2.5, -0.4))).votes
            if votes.tolist() == new.votes.tolist() or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        assert votes is not None and votes.tolist() == new.votes.tolist(), "r2 kept r1's older epoch"
    finally:
        router.stop_all()
