"""Bus faults on a live pipeline (issue 11): random bytes, wrong types, wrong schema versions, payloads over
``MAX_PAYLOAD_BYTES`` and large ones under it, published on every artrack topic while background,
classifier and tracker run as processes on a real router.

The same recorded sequence (the first frames of the bundled ``paper`` scenario: Odom and Scan per frame)
is fed twice, in lockstep (scan k+1 after the Tracks of scan k), to fresh processes: once clean, once with
garbage interleaved between the frames. Every service stays up, counts exactly the garbage it received as
``invalid`` (and nothing reaches a handler: ``errors`` stays 0), and the Tracks of every scan are the
same in both runs.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from common import keys, schema
from services.eval.chain import Chain
from services.eval.sources import SourceFrame, scenario_source
from tests.conftest import Router
from tests.fault import Collector, LockstepFeeder, Pipeline, alive_nodes, wait_for

ROBOT = "busfault"
FLEET = "artrack"
N_FRAMES = 80
TOPIC_TYPE = {keys.SCAN: schema.Scan, keys.ODOM: schema.Odom, keys.MOVING: schema.Moving,
              keys.CLUSTERS: schema.Clusters, keys.TRACKS: schema.Tracks, keys.VERIFIED: schema.Verified,
              keys.MODEL: schema.Model, keys.TRUTH: schema.Truth}
#: Which service decodes which topic (the classifier hears models as <fleet>/*/classifier/model).
LISTENERS = {"background": (keys.SCAN, keys.ODOM, keys.VERIFIED), "classifier": (keys.MOVING, keys.VERIFIED,
             keys.MODEL), "tracker": (keys.CLUSTERS,)}


@pytest.fixture(scope="module")
def frames() -> list[SourceFrame]:
    return scenario_source("paper", robot=ROBOT, max_frames=N_FRAMES).frames


@pytest.fixture(scope="module")
def samples(frames: list[SourceFrame]) -> dict[tuple[str, str], bytes]:
    """One valid payload of each topic's type (from the in-process chain and the scenario's truth)."""
    ch = Chain(ROBOT)
    out = [ch.step(f.scan, f.odom) for f in frames[:30]]
    o = out[-1]
    model = ch.classifier.model()
    return {keys.SCAN: schema.encode(frames[29].scan), keys.ODOM: schema.encode(frames[29].odom[0]),
            keys.MOVING: schema.encode(o.moving), keys.CLUSTERS: schema.encode(o.clusters),
            keys.TRACKS: schema.encode(o.tracks), keys.VERIFIED: schema.encode(o.verified),
            keys.MODEL: schema.encode(model), keys.TRUTH: schema.encode(frames[29].truth)}  # type: ignore[arg-type]


def garbage(rng: np.random.Generator, topic: tuple[str, str], samples: dict[tuple[str, str], bytes],
            kind: str) -> bytes:
    """A payload that no service may accept on ``topic``."""
    if kind == "random":
        return rng.integers(0, 256, int(rng.integers(1, 3000)), dtype=np.uint8).tobytes()
    if kind == "wrong_type":  # a valid message, of another topic's type
        others = [t for t in TOPIC_TYPE if TOPIC_TYPE[t] is not TOPIC_TYPE[topic]]
        return samples[others[int(rng.integers(len(others)))]]
    if kind == "not_a_map":
        return msgpack.packb([1, 2, 3]) if rng.random() < 0.5 else msgpack.packb("scan")
    if kind in ("newer_version", "older_version", "bad_version"):
        obj = msgpack.unpackb(samples[topic], raw=False)
        obj["v"] = {"newer_version": f"{schema.SCHEMA_MAJOR + 1}.0", "older_version": "0.9",
                    "bad_version": 1}[kind]
        return msgpack.packb(obj, use_bin_type=True)
    if kind == "broken_field":  # the right type and version, one array with a wrong length of data
        obj = msgpack.unpackb(samples[topic], raw=False)
        name = next((k for k, v in obj.items() if isinstance(v, dict) and "data" in v), None)
        if name is None:  # no arrays (Odom): a number that is a string
            obj["x"] = "1.0"
        else:
            obj[name]["data"] = obj[name]["data"] + b"\x00"
        return msgpack.packb(obj, use_bin_type=True)
    if kind == "huge":  # over the limit: refused before msgpack looks at it
        return bytes(schema.MAX_PAYLOAD_BYTES + 1)
    if kind == "large":  # 2 MB, under the limit, valid msgpack of the right type, but not a valid message
        obj = msgpack.unpackb(samples[topic], raw=False)
        name = next((k for k, v in obj.items() if isinstance(v, dict) and "data" in v), "x")
        obj[name] = {"dtype": "<f4", "shape": [3], "data": rng.integers(0, 256, 2 << 20, dtype=np.uint8).tobytes()}
        return msgpack.packb(obj, use_bin_type=True)
    raise AssertionError(kind)


SMALL_KINDS = ("random", "wrong_type", "not_a_map", "newer_version", "older_version", "bad_version",
               "broken_field")


class Garbler:
    def __init__(self, session: zenoh.Session, samples: dict[tuple[str, str], bytes], seed: int) -> None:
        # reliable and blocking like the services' own publishers, so that every piece arrives and is counted
        self.pubs = {t: session.declare_publisher(keys.key(FLEET, ROBOT, *t), reliability=zenoh.Reliability.RELIABLE,
                                                  congestion_control=zenoh.CongestionControl.BLOCK)
                     for t in keys.DATA_TOPICS}
        self.samples, self.rng = samples, np.random.default_rng(seed)
        self.sent: Counter[tuple[str, str]] = Counter()
        self.kinds: Counter[str] = Counter()

    def send(self, topic: tuple[str, str], kind: str) -> None:
        self.pubs[topic].put(garbage(self.rng, topic, self.samples, kind))
        self.sent[topic] += 1
        self.kinds[kind] += 1

    def burst(self, n: int) -> None:
        for _ in range(n):
            topic = keys.DATA_TOPICS[int(self.rng.integers(len(keys.DATA_TOPICS)))]
            self.send(topic, SMALL_KINDS[int(self.rng.integers(len(SMALL_KINDS)))])

    def expected_invalid(self, node: str) -> int:
        return sum(self.sent[t] for t in LISTENERS[node])


def run_pipeline(router: Router, session: zenoh.Session, frames: list[SourceFrame], folder: Path,
                 garbler: Garbler | None) -> tuple[dict[int, schema.Tracks], dict[str, schema.Stats]]:
    bus = Collector(session, f"{FLEET}/{ROBOT}/**", {"tracks": schema.Tracks, "stats": schema.Stats})
    pipe = Pipeline(router, ROBOT, folder)
    feeder = LockstepFeeder(session, bus, FLEET, ROBOT)
    try:
        # the liveliness token is declared before the subscriptions; the first stats come after them
        bus.wait(lambda: all(bus.last_stats(n) is not None for n in pipe.children), 30, "the pipeline to be up")
        feeder.wait_matching()
        tracks: dict[int, schema.Tracks] = {}
        for f in frames:
            if garbler is not None:
                garbler.burst(3)
                if f.frame in (10, 40):  # every topic gets each big payload at two moments
                    for t in keys.DATA_TOPICS:
                        garbler.send(t, "huge" if f.frame == 10 else "large")
                        garbler.send(t, "large" if f.frame == 10 else "huge")
            tracks[f.scan.seq] = feeder.step(f.scan, f.odom)  # type: ignore[assignment]
        if garbler is not None:
            garbler.burst(20)  # and after the last frame
            for node in LISTENERS:  # every piece of garbage is counted, by every service that heard it
                want = garbler.expected_invalid(node)
                bus.wait(lambda n=node, w=want: (s := bus.last_stats(n)) is not None and s.invalid == w, 10,
                         f"{node} to count {want} invalid messages")
        wait_for(lambda: all(bus.last_stats(n) is not None for n in LISTENERS), 5, "stats")
        stats = {n: bus.last_stats(n) for n in LISTENERS}
        assert pipe.dead() == [], f"died: {pipe.dead()}"
        assert set(pipe.children) <= alive_nodes(session, FLEET, ROBOT)
    finally:
        feeder.close()
        codes = pipe.stop_all()
        bus.close()
    assert codes == dict.fromkeys(pipe.children, 0)  # and each still shuts down cleanly
    return tracks, stats  # type: ignore[return-value]


@pytest.fixture
def session(router: Router, zenoh_client: zenoh.Session) -> Iterator[zenoh.Session]:
    yield zenoh_client


def test_garbage_on_every_topic_changes_no_track(router: Router, session: zenoh.Session,
                                                 frames: list[SourceFrame], samples: dict[tuple[str, str], bytes],
                                                 tmp_path: Path) -> None:
    clean, clean_stats = run_pipeline(router, session, frames, tmp_path / "clean", None)
    garbler = Garbler(session, samples, seed=11)
    dirty, dirty_stats = run_pipeline(router, session, frames, tmp_path / "dirty", garbler)

    # the garbage was real: every topic, every kind, a lot of it
    assert set(garbler.sent) == set(keys.DATA_TOPICS) and min(garbler.sent.values()) >= 10
    assert set(garbler.kinds) == {*SMALL_KINDS, "huge", "large"}
    for node in LISTENERS:
        assert clean_stats[node].invalid == 0
        assert dirty_stats[node].invalid == garbler.expected_invalid(node) > 0
        assert dirty_stats[node].extra.get("errors", 0) == 0  # nothing reached a handler
    # the clean run tracked something, and the run with garbage tracked exactly the same
    assert sum(int(t.confirmed.sum()) > 0 for t in clean.values()) >= 10
    assert sum(len(t.ids) for t in clean.values()) >= 50
    assert sorted(clean) == sorted(dirty) == [f.scan.seq for f in frames]
    for k in clean:
        a, b = clean[k], dirty[k]
        np.testing.assert_array_equal(a.ids, b.ids, err_msg=f"scan {k}")
        np.testing.assert_array_equal(a.confirmed, b.confirmed, err_msg=f"scan {k}")
        np.testing.assert_array_equal(a.category, b.category, err_msg=f"scan {k}")
        np.testing.assert_allclose(a.state, b.state, rtol=0, atol=1e-9, err_msg=f"scan {k}")
