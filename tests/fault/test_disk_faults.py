"""Disk faults for the model file (issue 11): a full disk, a read-only folder and a truncated file, for
``ModelStore`` and for the running `artrack classifier`. The service keeps running with a clear error,
and a good model file is never replaced by a bad one (nor by nothing).

A real small file system is needed: a 64 kB tmpfs mounted in the test's folder (the tests run as root;
chmod does not stop root, a read-only remount does). Without the right to mount, they are skipped.
"""

from __future__ import annotations

import errno
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common import keys, schema
from services.classifier.model import ModelFileError, ModelStore
from services.classifier.pipeline import ClassifierStage
from tests.conftest import Router
from tests.fault import Collector, log_records, wait_for

ROBOT = "diskfault"


class Tmpfs:
    def __init__(self, path: Path, size: str) -> None:
        self.path = path
        path.mkdir()
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                           capture_output=True, text=True)
        if r.returncode:
            pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip()}): disk faults need a small file system")

    def remount(self, mode: str) -> None:
        subprocess.run(["mount", "-o", f"remount,{mode}", str(self.path)], check=True)

    def fill(self) -> Path:
        """Fill the file system to the last byte; returns the filler file (delete it to free the space)."""
        filler = self.path / "filler"
        fd = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        try:
            for block in (65536, 4096, 1):  # big writes, then the last partial page byte by byte
                while True:
                    try:
                        os.write(fd, bytes(block))
                    except OSError as exc:
                        assert exc.errno == errno.ENOSPC
                        break
        finally:
            os.close(fd)
        return filler

    def umount(self) -> None:
        subprocess.run(["umount", "-l", str(self.path)], capture_output=True)


@pytest.fixture
def small_fs(tmp_path: Path) -> Iterator[Tmpfs]:
    fs = Tmpfs(tmp_path / "state", "64k")
    try:
        yield fs
    finally:
        fs.umount()


def blob(seq: int, lo: int, width: int, dist: float, robot: str = ROBOT) -> schema.Moving:
    """A Moving message with one object of ``width`` beams at ``dist`` m: one cluster for the classifier."""
    n, inc, amin = 361, np.pi / 360, -np.pi / 2
    r = np.full(n, 6.0, np.float32)
    r[lo:lo + width] = dist
    mv = np.zeros(n, bool)
    mv[lo:lo + width] = True
    b = np.arange(lo, lo + width)
    a = amin + b * inc
    pts = np.stack([dist * np.cos(a), dist * np.sin(a)], axis=1)
    return schema.Moving(robot=robot, seq=seq, stamp=seq * 0.08, scan_seq=seq, ranges=r, angle_min=amin,
                         angle_increment=inc, moving=mv, points=pts, beams=b.astype(np.int32), pose=np.zeros(3))


def verified(seq: int, n_clusters: int, robot: str = ROBOT) -> schema.Verified:
    k = min(n_clusters, 1)
    return schema.Verified(robot=robot, seq=seq, stamp=seq * 0.08, scan_seq=seq, clusters=np.zeros(k, np.int32),
                           track_ids=np.ones(k, np.int32), occluded=np.zeros((0, 2), np.int32))


def shape(k: int) -> tuple[int, int, float]:
    """Blob k of a sequence that makes Fuzzy ART create new categories now and then."""
    return 100 + (k % 12) * 5, 3 + (k % 12) * 2, 1.0 + 0.5 * (k % 12)


def learned_model(scans: int) -> schema.Model:
    st = ClassifierStage(robot=ROBOT)
    for k in range(scans):
        c = st.on_moving(blob(k, *shape(k)))
        st.on_verified(verified(k, len(c.cog)))
    return st.model()


def _files(folder: Path) -> set[str]:
    return {p.name for p in folder.iterdir()}


# --------------------------------------------------------------------------- the store


def test_disk_full_keeps_the_good_file(small_fs: Tmpfs) -> None:
    store = ModelStore(small_fs.path / "robot" / "model.msgpack")
    good = learned_model(4)
    store.save(good)
    before = store.path.read_bytes()
    filler = small_fs.fill()
    bigger = learned_model(12)
    assert bigger.weights.shape[0] > good.weights.shape[0]
    with pytest.raises(ModelFileError, match="disk full"):
        store.save(bigger)
    assert store.path.read_bytes() == before  # untouched, not truncated
    assert _files(store.path.parent) == {"model.msgpack"}  # no temporary file left behind
    loaded = store.load()
    assert loaded is not None and schema.messages_equal(loaded, schema.decode(before, schema.Model))
    filler.unlink()
    store.save(bigger)  # space again: the save goes through
    got = store.load()
    assert got is not None and got.weights.shape[0] == bigger.weights.shape[0]


def test_read_only_folder_keeps_the_good_file(small_fs: Tmpfs) -> None:
    store = ModelStore(small_fs.path / "model.msgpack")
    good = learned_model(4)
    store.save(good)
    before = store.path.read_bytes()
    small_fs.remount("ro")
    try:
        with pytest.raises(ModelFileError, match="read-only file system"):
            store.save(learned_model(12))
        assert store.path.read_bytes() == before
        got = store.load()  # reading still works
        assert got is not None and got.version == good.version
    finally:
        small_fs.remount("rw")
    assert _files(small_fs.path) == {"model.msgpack"}


def test_truncated_file_is_refused_and_kept_aside(tmp_path: Path) -> None:
    store = ModelStore(tmp_path / "model.msgpack")
    store.save(learned_model(12))
    data = store.path.read_bytes()
    store.path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError, match="refused"):
        store.load()
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("model.msgpack.rejected-")]
    assert len(aside) == 1 and aside[0].read_bytes() == data[: len(data) // 2]
    assert store.load() is None  # the bad file is out of the way: start empty


def test_an_invalid_model_never_replaces_a_good_file(tmp_path: Path) -> None:
    store = ModelStore(tmp_path / "model.msgpack")
    store.save(learned_model(4))
    before = store.path.read_bytes()
    bad = learned_model(12)
    for w in (np.full_like(bad.weights, np.nan), bad.weights * 3.0, bad.weights[:, :10]):
        with pytest.raises(ModelFileError, match="invalid model"):
            store.save(schema.Model(**{**bad.__dict__, "weights": w}))
        assert store.path.read_bytes() == before
    with pytest.raises(ModelFileError):
        store.save(schema.Model(**{**bad.__dict__, "votes": bad.votes[:1]}))
    assert store.path.read_bytes() == before and _files(tmp_path) == {"model.msgpack"}


# --------------------------------------------------------------------------- the running classifier


@pytest.fixture
def bus(router: Router, zenoh_client: zenoh.Session) -> Iterator[Collector]:
    c = Collector(zenoh_client, f"artrack/{ROBOT}/**",
                  {"clusters": schema.Clusters, "model": schema.Model, "stats": schema.Stats})
    yield c
    c.close()


class Feeder:
    """Plays background and tracker for the classifier: Moving k, wait for Clusters k, Verified k."""

    def __init__(self, session: zenoh.Session, bus: Collector) -> None:
        self.moving = session.declare_publisher(keys.key("artrack", ROBOT, *keys.MOVING))
        self.verified = session.declare_publisher(keys.key("artrack", ROBOT, *keys.VERIFIED))
        self.bus, self.k = bus, 0

    def learn(self, scans: int) -> None:
        for _ in range(scans):
            k = self.k
            self.moving.put(schema.encode(blob(k, *shape(k))))
            self.bus.wait(lambda k=k: any(m.scan_seq == k for m in self.bus.of("classifier/clusters")), 10,
                          f"clusters of scan {k}")
            c = next(m for m in self.bus.of("classifier/clusters") if m.scan_seq == k)  # type: ignore[attr-defined]
            self.verified.put(schema.encode(verified(k, len(c.cog))))  # type: ignore[attr-defined]
            self.k += 1


def _extra(bus: Collector) -> dict[str, object]:
    st = bus.last_stats("classifier")
    return dict(st.extra) if st is not None else {}


def _log_errors(log: Path) -> list[str]:
    return [str(r.get("msg")) for r in log_records(log) if r.get("level") in ("warning", "error")]


def test_classifier_survives_a_read_only_and_a_full_disk(router: Router, bus: Collector, small_fs: Tmpfs,
                                                        zenoh_client: zenoh.Session, tmp_path: Path) -> None:
    store = ModelStore(small_fs.path / "model.msgpack")
    good = learned_model(4)
    store.save(good)
    good_bytes = store.path.read_bytes()
    proc = router.start("classifier", "classifier", "--robot", ROBOT, "--model-file", str(store.path),
                        "--fleet-query-s", "0.2")
    log = router.log("classifier")
    feeder = Feeder(zenoh_client, bus)
    try:
        bus.wait(lambda: "save_errors" in _extra(bus), 20, "the classifier's stats")
        small_fs.remount("ro")
        feeder.learn(12)  # learning changes the model; every save now fails
        bus.wait(lambda: int(_extra(bus).get("save_errors", 0)) >= 2, 10, "save errors to be counted")  # type: ignore[call-overload]
        assert proc.poll() is None
        assert store.path.read_bytes() == good_bytes and _files(small_fs.path) == {"model.msgpack"}
        assert any("read-only file system" in m for m in _log_errors(log))
        version = int(_extra(bus)["model_version"])  # type: ignore[call-overload]
        assert version > good.version

        small_fs.remount("rw")  # the folder comes back: the next save goes through
        wait_for(lambda: store.path.read_bytes() != good_bytes, 10, "the model to be saved")
        saved = store.load()
        assert saved is not None and saved.version >= version
        assert saved.weights.shape[0] >= good.weights.shape[0]  # no learned category lost

        filler = small_fs.fill()
        errors_before = int(_extra(bus)["save_errors"])  # type: ignore[call-overload]
        last_good = store.path.read_bytes()
        feeder.learn(12)
        bus.wait(lambda: int(_extra(bus)["save_errors"]) > errors_before, 10,  # type: ignore[call-overload]
                 "disk-full save errors")
        assert store.path.read_bytes() == last_good and proc.poll() is None
        # the save error log is rate limited per kind (5 lines per 5 s): the reason shows within a window
        wait_for(lambda: any("disk full" in m for m in _log_errors(log)), 12, "the disk-full error in the log")
        assert len(bus.of("classifier/clusters")) == 24  # it kept classifying every scan
        filler.unlink()
        wait_for(lambda: store.path.read_bytes() != last_good, 10, "the model to be saved after space came back")
        final = store.load()
        assert final is not None and final.weights.shape[0] >= saved.weights.shape[0]
    finally:
        router.stop("classifier")
    assert proc.returncode == 0
    assert {p for p in _files(small_fs.path) if not p.startswith("model.msgpack")} == set()


def test_classifier_with_a_truncated_model_file_starts_empty(router: Router, bus: Collector, tmp_path: Path,
                                                            zenoh_client: zenoh.Session) -> None:
    store = ModelStore(tmp_path / "state" / "model.msgpack")
    store.save(learned_model(12))
    data = store.path.read_bytes()
    store.path.write_bytes(data[:-7])
    proc = router.start("classifier", "classifier", "--robot", ROBOT, "--model-file", str(store.path),
                        "--fleet-query-s", "0.2")
    log = router.log("classifier")
    try:
        bus.wait(lambda: "save_errors" in _extra(bus), 20, "the classifier's stats")
        Feeder(zenoh_client, bus).learn(3)
        wait_for(lambda: store.path.exists(), 10, "a new model file")
        assert proc.poll() is None
    finally:
        router.stop("classifier")
    aside = [p for p in store.path.parent.iterdir() if ".rejected-" in p.name]
    assert len(aside) == 1 and aside[0].read_bytes() == data[:-7]  # the bad file is kept for a human
    assert any("refused" in m for m in _log_errors(log))
    new = store.load()
    assert new is not None and new.weights.shape[0] >= 1
    assert os.path.getsize(store.path) > 0
