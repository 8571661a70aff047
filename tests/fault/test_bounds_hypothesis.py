"""Every decoder and every stage with messages at and beyond each bound of ``limits`` (issue 22), by hypothesis.

The bounds are set small here (64 beams and points, 8 clusters and tracks, 24 categories: room for the own
model and one other, 4 targets) so that many sizes around each can be tried quickly; the code paths are the
ones of the defaults. At or under a bound a message decodes, each stage takes it, and what the stage sends
decodes under the same limits at the next service. One or more beyond, the decoder and the stage's entry
refuse it with ``LimitError`` and the stage's state is unchanged.
"""

from __future__ import annotations

import gzip
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import schema
from common.config import Params
from services.background.pipeline import BackgroundStage
from services.classifier.model import FleetModelRefused
from services.classifier.pipeline import ClassifierStage
from services.driver.recordings import RecordingError, read_recording
from services.sim.scenario import ScenarioError, parse_scenario
from services.tracker.pipeline import TrackerStage

PARAMS = Params().with_overrides({
    "limits.max_beams": 64, "limits.max_points": 64, "limits.max_clusters": 8, "limits.max_tracks": 8,
    "tracker.management.max_tracks": 8, "limits.max_categories": 24, "limits.max_targets": 4,
    "limits.max_message_bytes": 64 * 1024})
LIM = PARAMS.limits
CAP = PARAMS.classifier.fuzzy_art.max_categories  # 10: the per-model cap, under max_categories
HYP = settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
#: how far from the bound a size is drawn: at it, just under, just over, well over
OFFSETS = st.sampled_from([-3, -1, 0, 0, 1, 2, 17])


def _rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(seed)


def scan(n: int, seed: int, seq: int = 0) -> schema.Scan:
    r = _rng(seed).uniform(0.5, 8.0, n).astype(np.float32)
    r[_rng(seed + 1).random(n) < 0.1] = np.nan
    return schema.Scan(robot="r", seq=seq, stamp=0.08 * seq, ranges=r, angle_min=-np.pi / 2,
                       angle_increment=np.pi / max(n - 1, 1), range_max=9.6)


def moving(n: int, m: int, seed: int, seq: int = 0) -> schema.Moving:
    rng = _rng(seed)
    beams = np.sort(rng.integers(0, max(n, 1), m)).astype(np.int32)
    return schema.Moving(robot="r", seq=seq, stamp=0.08 * seq, scan_seq=seq,
                         ranges=rng.uniform(0.5, 8.0, n).astype(np.float32), angle_min=-np.pi / 2,
                         angle_increment=np.pi / max(n - 1, 1), moving=np.zeros(n, bool),
                         points=rng.uniform(-8, 8, (m, 2)) * rng.integers(0, 2, (m, 1)), beams=beams, pose=np.zeros(3))


def clusters(q: int, seed: int, seq: int = 0, p: int | None = None, votes: int = 0) -> schema.Clusters:
    rng = _rng(seed)
    p = q if p is None else p
    offsets = np.linspace(0, p, q + 1).astype(np.int32) if q else np.zeros(1, np.int32)
    return schema.Clusters(robot="r", seq=seq, stamp=0.08 * seq, scan_seq=seq, pose=np.zeros(3),
                           points=rng.uniform(-5, 5, (p, 2)), offsets=offsets, cog=rng.uniform(-5, 5, (q, 2)),
                           features=rng.random((q, 14)), category=np.full(q, -1, np.int32), dominant=np.zeros(q, bool),
                           beam_span=np.zeros((q, 2), np.int32), votes=np.zeros(votes))


def tracks(t: int) -> schema.Tracks:
    z = np.zeros
    return schema.Tracks(robot="r", seq=0, stamp=0.0, scan_seq=0, pose=z(3), ids=np.arange(t, dtype=np.int32),
                         state=z((t, 5)), cov=z((t, 5, 5)), mu=z((t, 2)), category=z(t, np.int32),
                         confirmed=z(t, bool))


def verified(v: int, occluded: int = 0, seq: int = 0) -> schema.Verified:
    return schema.Verified(robot="r", seq=0, stamp=0.0, scan_seq=seq, clusters=np.arange(v, dtype=np.int32),
                           track_ids=np.arange(v, dtype=np.int32), occluded=np.zeros((occluded, 2), np.int32))


def model(c: int, seed: int, origin: str = "r2") -> schema.Model:
    x = _rng(seed).random((c, 14))
    return schema.Model(robot=origin, seq=1, stamp=0.0, origin=origin, version=1,
                        weights=np.concatenate([x, 1 - x], axis=1), votes=np.full(c, 3.0), origins=[origin] * c)


def truth(t: int, b: int = 4) -> schema.Truth:
    z = np.zeros
    return schema.Truth(robot="r", seq=0, stamp=0.0, scan_seq=0, ids=np.arange(t, dtype=np.int32),
                        kinds=["person"] * t, poses=z((t, 3)), sizes=z((t, 2)), observer=z(3),
                        beam_hit=z(b, np.int32))


#: (bound, message of that size): every bounded field of every message type
BOUNDED: list[tuple[str, Callable[[int, int], schema.Message]]] = [
    ("max_beams", lambda k, s: scan(k, s)),
    ("max_beams", lambda k, s: moving(k, 3, s)),
    ("max_points", lambda k, s: moving(8, k, s)),
    ("max_points", lambda k, s: clusters(2, s, p=max(k, 2))),
    ("max_clusters", lambda k, s: clusters(k, s, p=max(k, 1))),
    ("max_categories", lambda k, s: clusters(1, s, votes=k)),
    ("max_tracks", lambda k, s: tracks(k)),
    ("max_clusters", lambda k, s: verified(k)),
    ("max_clusters", lambda k, s: verified(1, occluded=k)),
    ("max_categories", lambda k, s: model(k, s)),
    ("max_targets", lambda k, s: truth(k)),
    ("max_beams", lambda k, s: truth(1, b=k)),
]


@HYP
@given(st.integers(0, len(BOUNDED) - 1), OFFSETS, st.integers(0, 2**16))
def test_every_decoder_at_and_beyond_each_bound(which: int, offset: int, seed: int) -> None:
    bound, make = BOUNDED[which]
    size = max(getattr(LIM, bound) + offset, 1 if bound == "max_points" else 0)
    msg = make(size, seed)
    payload = schema.encode(msg)
    if size <= getattr(LIM, bound):
        got = schema.decode(payload, type(msg), LIM)
        assert schema.encode(got) == payload
        schema.check_bounds(got, LIM)
    else:
        with pytest.raises(schema.LimitError, match=f"limits.{bound}"):
            schema.decode(payload, type(msg), LIM)
        with pytest.raises(schema.LimitError, match=f"limits.{bound}"):
            schema.check_bounds(msg, LIM)


@HYP
@given(OFFSETS, st.integers(0, 2**16), st.sampled_from(list(schema.MESSAGE_TYPES.values())))
def test_every_decoder_at_and_beyond_the_byte_bound(offset: int, seed: int, cls: type[schema.Message]) -> None:
    payload = _rng(seed).integers(0, 256, LIM.max_message_bytes + offset, dtype=np.uint8).tobytes()
    if offset > 0:
        with pytest.raises(schema.LimitError, match="limits.max_message_bytes"):
            schema.decode(payload, cls, LIM)
    else:
        with pytest.raises(schema.SchemaError):  # random bytes: not a message, but not over the bound
            schema.decode(payload, cls, LIM)


def _fits(msg: schema.Message) -> None:
    """What a stage sends is taken by the next service's decoder under the same limits."""
    schema.decode(schema.encode(msg), type(msg), LIM)


@HYP
@given(OFFSETS, st.integers(0, 2**16))
def test_background_at_and_beyond_the_beam_bound(offset: int, seed: int) -> None:
    stage = BackgroundStage(PARAMS)
    n = max(LIM.max_beams + offset, 2)
    first = stage.on_scan(scan(LIM.max_beams, seed, 0))
    _fits(first)
    resets = stage.resets
    if n <= LIM.max_beams:
        _fits(stage.on_scan(scan(n, seed + 1, 1)))
    else:
        with pytest.raises(schema.LimitError, match="limits.max_beams"):
            stage.on_scan(scan(n, seed + 1, 1))
        assert stage.resets == resets and stage.map is not None and stage.map.r_back.shape == (LIM.max_beams,)
    stage.on_verified(verified(min(LIM.max_clusters, 3), occluded=2, seq=1))
    with pytest.raises(schema.LimitError, match="limits.max_clusters"):
        stage.on_verified(verified(1, occluded=LIM.max_clusters + 1, seq=1))


@HYP
@given(OFFSETS, OFFSETS, st.integers(0, 2**16))
def test_classifier_at_and_beyond_the_beam_and_point_bounds(dn: int, dm: int, seed: int) -> None:
    stage = ClassifierStage(PARAMS, robot="r")
    n, m = max(LIM.max_beams + dn, 2), max(LIM.max_points + dm, 0)
    msg = moving(n, m, seed)
    if n <= LIM.max_beams and m <= LIM.max_points:
        out = stage.on_moving(msg)
        _fits(out)
        assert out.cog.shape[0] <= LIM.max_clusters
    else:
        with pytest.raises(schema.LimitError):
            stage.on_moving(msg)
        assert stage._seq == -1 and not stage._history


@HYP
@given(OFFSETS, st.integers(0, 2**16))
def test_classifier_verified_at_and_beyond_the_cluster_bound(offset: int, seed: int) -> None:
    stage = ClassifierStage(PARAMS, robot="r")
    out = stage.on_moving(moving(LIM.max_beams, LIM.max_points, seed))
    v = max(LIM.max_clusters + offset, 0)
    msg = verified(v)
    if v <= LIM.max_clusters:
        stage.on_verified(msg)
        assert stage.art.n_categories <= CAP
        _fits(stage.model())
    else:
        before = stage.model_version
        with pytest.raises(schema.LimitError, match="limits.max_clusters"):
            stage.on_verified(msg)
        assert stage.model_version == before
    assert out.cog.shape[0] <= LIM.max_clusters


@HYP
@given(st.sampled_from([CAP - 1, CAP, CAP + 1, LIM.max_categories, LIM.max_categories + 1]), st.integers(0, 2**16))
def test_fleet_model_at_and_beyond_the_cap_and_the_category_bound(c: int, seed: int) -> None:
    stage = ClassifierStage(PARAMS, robot="own")
    msg = model(c, seed)
    payload = schema.encode(msg)
    if c > LIM.max_categories:
        with pytest.raises(schema.LimitError, match="limits.max_categories"):
            schema.decode(payload, schema.Model, LIM)
        return
    got = schema.decode(payload, schema.Model, LIM)
    if c <= CAP:
        assert stage.on_fleet_model(got, sender="r2")
        assert stage.view().count == c
        _fits(stage.on_moving(moving(16, 8, seed)))  # the view's votes fit Clusters.votes
    else:
        with pytest.raises(FleetModelRefused, match="cap"):
            stage.on_fleet_model(got, sender="r2")
        assert stage.view().count == 0


@HYP
@given(OFFSETS, st.integers(0, 2**16))
def test_tracker_at_and_beyond_the_cluster_bound(offset: int, seed: int) -> None:
    stage = TrackerStage(PARAMS)
    q = max(LIM.max_clusters + offset, 0)
    for k in range(2):  # a second frame: association of up to max_tracks tracks with the new clusters
        msg = clusters(q, seed + k, seq=k)
        if q <= LIM.max_clusters:
            t, v = stage.on_clusters(msg)
            _fits(t)
            _fits(v)
            assert t.ids.size <= LIM.max_tracks
        else:
            with pytest.raises(schema.LimitError, match="limits.max_clusters"):
                stage.on_clusters(msg)
            assert stage.tracks.count == 0 and stage._last_stamp is None


# --------------------------------------------------------------------------- the file readers

FILES = Params().with_overrides({"limits.max_beams": 64, "limits.max_points": 64, "limits.max_frames": 12,
                                 "limits.max_line_bytes": 2048, "limits.max_scenario_walls": 6,
                                 "limits.max_targets": 3, "limits.max_duration_s": 10.0}).limits


def _flaser(n: int, k: int) -> str:
    return " ".join(["FLASER", str(n), *["1.5"] * n, "0 0 0 0 0 0", f"{0.1 * k:.1f}", "host", f"{0.1 * k:.1f}"])


@HYP
@given(OFFSETS, OFFSETS, st.booleans())
def test_carmen_reader_at_and_beyond_the_beam_and_frame_bounds(db: int, df: int, gz: bool) -> None:
    n, frames = max(FILES.max_beams + db, 2), max(FILES.max_frames + df, 1)
    text = "\n".join(_flaser(n, k) for k in range(frames)) + "\n"
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / ("log.clf.gz" if gz else "log.clf")
        p.write_bytes(gzip.compress(text.encode()) if gz else text.encode())
        if n <= FILES.max_beams and frames <= FILES.max_frames:
            rec = read_recording(p, FILES)
            assert len(rec.scans) == frames and rec.scans[0].ranges.size == n
        else:
            with pytest.raises(RecordingError, match="limits.max_beams|limits.max_frames"):
                read_recording(p, FILES)


@HYP
@given(OFFSETS)
def test_carmen_reader_at_and_beyond_the_line_bound(offset: int) -> None:
    length = FILES.max_line_bytes + offset  # with its newline
    text = "#" + "x" * (length - 2) + "\n" + _flaser(4, 0) + "\n"
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "log.log"
        p.write_text(text)
        if length <= FILES.max_line_bytes:
            assert len(read_recording(p, FILES).scans) == 1
        else:
            with pytest.raises(RecordingError, match="log.log:1: .*limits.max_line_bytes"):
                read_recording(p, FILES)


@HYP
@given(OFFSETS, OFFSETS)
def test_npz_reader_at_and_beyond_the_beam_and_frame_bounds(db: int, df: int) -> None:
    n, frames = max(FILES.max_beams + db, 2), max(FILES.max_frames + df, 1)
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "r.npz"
        np.savez(p, ranges=np.ones((frames, n)), angle_min=np.array(-1.0), angle_increment=np.array(0.01))
        if n <= FILES.max_beams and frames <= FILES.max_frames:
            assert len(read_recording(p, FILES).scans) == frames
        else:
            with pytest.raises(RecordingError, match="limits.max_beams|limits.max_frames"):
                read_recording(p, FILES)


@HYP
@given(OFFSETS, OFFSETS, st.sampled_from([-1.0, 0.0, 0.04, 5.0]))
def test_scenario_at_and_beyond_the_wall_target_and_duration_bounds(dw: int, dt: int, dd: float) -> None:
    walls, targets = max(FILES.max_scenario_walls + dw, 0), max(FILES.max_targets + dt, 0)
    duration = FILES.max_duration_s + dd
    wall_list = ", ".join(f"[{k}.0, 0.0, {k}.0, 1.0]" for k in range(walls))
    text = (f"duration_s = {duration}\n[world]\nwalls = [{wall_list}]\n"
            + '[[targets]]\nkind = "disc"\nwaypoints = [[1.0, 1.0]]\n' * targets)
    limits = FILES.model_copy(update={"max_frames": 1000})  # 10 s at 12.5 Hz: the frame bound is not the one here
    ok = walls <= FILES.max_scenario_walls and targets <= FILES.max_targets and duration <= FILES.max_duration_s
    if ok:
        sc = parse_scenario(text, limits=limits)
        assert len(sc.world.walls) == walls and len(sc.targets) == targets
    else:
        with pytest.raises(ScenarioError, match="limits.max_scenario_walls|limits.max_targets|limits.max_duration_s"):
            parse_scenario(text, limits=limits)


@HYP
@given(OFFSETS)
def test_scenario_at_and_beyond_the_frame_bound(offset: int) -> None:
    frames = FILES.max_frames + offset
    text = f"duration_s = {frames / 12.5}\n"  # the default scanner: 12.5 Hz
    if 1 <= frames <= FILES.max_frames:
        assert parse_scenario(text, limits=FILES.model_copy(update={"max_duration_s": 1e6})).n_frames == frames
    elif frames > FILES.max_frames:
        with pytest.raises(ScenarioError, match="limits.max_frames"):
            parse_scenario(text, limits=FILES.model_copy(update={"max_duration_s": 1e6}))
