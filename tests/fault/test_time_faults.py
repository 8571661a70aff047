"""Time faults (issue 11): out-of-order, duplicated and late frames, a clock jump backwards and odometry
that stops, at the stage level (BackgroundStage, ClassifierStage, TrackerStage fed ``common.schema``
messages) and through the tracker process. What each stage does is written in docs/reliability.md;
these tests hold the stages to it, and nothing may raise.

The input is the first 200 frames of the bundled ``paper`` scenario (simulated telegrams decoded as the
driver does, with the odometry of each frame), run once clean through the in-process chain as the
reference.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import pytest
import zenoh

from common import keys, schema
from services.background.pipeline import BackgroundStage
from services.classifier.pipeline import ClassifierStage
from services.eval.chain import Chain, StepOutput
from services.eval.sources import SourceFrame, scenario_source
from services.tracker.pipeline import TrackerStage
from tests.conftest import Router
from tests.fault import Collector

N_FRAMES = 200
JUMP_AT = 100  # the frame at which faults are injected
ROBOT = "timefault"


def wire(msg: schema.Message) -> schema.Message:
    return schema.decode(schema.encode(msg), type(msg))


def shifted(msg: schema.Message, dt: float) -> schema.Message:
    m = wire(msg)
    m.stamp += dt
    return m


@dataclass
class Run:
    chain: Chain
    out: list[StepOutput]  # the frames taken (a dropped frame gives none)
    dropped: list[int]  # the indices of the inputs that gave no output


def run_chain(inputs: Sequence[tuple[schema.Scan, list[schema.Odom]]]) -> Run:
    ch = Chain(ROBOT)
    out, dropped = [], []
    for i, (s, os) in enumerate(inputs):
        o = ch.step(wire(s), [wire(m) for m in os])  # type: ignore[arg-type]
        if o is None:
            dropped.append(i)
        else:
            out.append(o)
    return Run(ch, out, dropped)


def assert_same_tracks(a: Sequence[StepOutput], b: Sequence[StepOutput]) -> None:
    """Frame by frame the same tracks, bit for bit (ids, state, covariance, μ, confirmed), and the same
    moving beams."""
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.tracks.ids, y.tracks.ids)
        for f in ("state", "cov", "mu", "confirmed"):
            assert np.asarray(getattr(x.tracks, f)).tobytes() == np.asarray(getattr(y.tracks, f)).tobytes(), f
        np.testing.assert_array_equal(x.moving.moving, y.moving.moving)


def renumbered(msg: schema.Message, seq: int) -> schema.Message:
    m = wire(msg)
    m.seq = seq
    if hasattr(m, "scan_seq"):
        m.scan_seq = seq  # type: ignore[attr-defined]
    return m


@pytest.fixture(scope="module")
def frames() -> list[SourceFrame]:
    return scenario_source("paper", robot=ROBOT, max_frames=N_FRAMES).frames


@pytest.fixture(scope="module")
def clean(frames: list[SourceFrame]) -> Run:
    return run_chain([(f.scan, f.odom) for f in frames])


def _agreement(a: Sequence[StepOutput], b: Sequence[StepOutput]) -> np.ndarray:
    """Per frame, the fraction of beams on whose moving / not-moving two runs agree."""
    return np.array([np.mean(x.moving.moving == y.moving.moving) for x, y in zip(a, b, strict=True)])


def _confirmed_ids(o: StepOutput) -> set[int]:
    return {int(i) for i, c in zip(o.tracks.ids, o.tracks.confirmed, strict=True) if c}


def test_the_clean_run_tracks_something(clean: Run) -> None:
    """The reference is worth comparing against: confirmed tracks, moving beams, no resets."""
    assert clean.chain.background.resets == 0 and clean.chain.tracker.stats["resets"] == 0
    assert sum(bool(_confirmed_ids(o)) for o in clean.out[JUMP_AT:]) >= 80
    assert sum(int(o.moving.moving.sum()) for o in clean.out) > 1000


# --------------------------------------------------------------------------- the whole chain


def test_late_frame(frames: list[SourceFrame], clean: Run) -> None:
    """The scan of frame 50 arrives again after frame 100 (a late or out-of-order frame): every stage would
    drop it by its seq; the background does, so nothing downstream sees it, and every other frame is
    exactly the clean run's. (Before: a map reset, two prediction resets, velocities zeroed.)"""
    late = frames[50]
    seq = [(f.scan, f.odom) for f in frames[: JUMP_AT + 1]] + [(late.scan, [])] + \
          [(f.scan, f.odom) for f in frames[JUMP_AT + 1:]]
    r = run_chain(seq)
    bg, cl, tr = r.chain.background, r.chain.classifier, r.chain.tracker
    assert r.dropped == [JUMP_AT + 1]
    assert bg.order.stats == {"dropped_duplicate": 0, "dropped_late": 1, "sequence_restarts": 0}
    assert bg.resets == 0 and tr.stats["resets"] == 0
    assert cl.order.dropped_late == tr.stats["dropped_late"] == 0  # dropped once, where it entered
    assert_same_tracks(r.out, clean.out)


def test_duplicated_frame(frames: list[SourceFrame], clean: Run) -> None:
    """The scan of frame 100 twice: the second is dropped; every other frame is exactly the clean run's.
    (Before: processed again as a frame without motion, one prediction reset.)"""
    dup = frames[JUMP_AT]
    seq = [(f.scan, f.odom) for f in frames[: JUMP_AT + 1]] + [(dup.scan, [])] + \
          [(f.scan, f.odom) for f in frames[JUMP_AT + 1:]]
    r = run_chain(seq)
    bg, tr = r.chain.background, r.chain.tracker
    assert r.dropped == [JUMP_AT + 1]
    assert bg.order.dropped_duplicate == 1 and bg.resets == 0 and tr.stats["resets"] == 0
    assert_same_tracks(r.out, clean.out)


def test_driver_restart_is_followed(frames: list[SourceFrame], clean: Run) -> None:
    """The driver restarts at frame 100: its scans are numbered from 0 again while the stamps move on.
    Nothing is dropped and the tracks are exactly the clean run's (only the seq numbers differ)."""
    seq = [(f.scan if f.frame < JUMP_AT else renumbered(f.scan, f.frame - JUMP_AT), f.odom) for f in frames]
    r = run_chain(seq)  # type: ignore[arg-type]
    ch = r.chain
    assert r.dropped == []
    assert ch.background.order.sequence_restarts == ch.classifier.order.sequence_restarts == 1
    assert ch.tracker.stats["sequence_restarts"] == 1 and ch.tracker.stats["resets"] == 0
    assert [o.tracks.scan_seq for o in r.out[JUMP_AT - 1: JUMP_AT + 2]] == [JUMP_AT - 1, 0, 1]
    assert_same_tracks(r.out, clean.out)
    # a source started again from the beginning (seq and stamps back, more than max_late_frames behind) is
    # taken too: its first scan starts a new map (time going back) rather than being dropped
    again = run_chain([(f.scan, f.odom) for f in frames[:150]] + [(f.scan, f.odom) for f in frames[:10]])
    assert again.dropped == [] and again.chain.background.resets == 1


def test_clock_jump_backwards(frames: list[SourceFrame], clean: Run) -> None:
    """From frame 100 on, scans and odometry are stamped 1000 s earlier (a host clock set back)."""
    seq = [(f.scan, f.odom) if f.frame < JUMP_AT else (shifted(f.scan, -1000.0), [shifted(o, -1000.0) for o in f.odom])
           for f in frames]
    r = run_chain(seq)  # type: ignore[arg-type]
    bg, tr = r.chain.background, r.chain.tracker
    assert [o.moving.diagnostics["reset"] for o in r.out[JUMP_AT - 1: JUMP_AT + 2]] == ["", "time_backwards", ""]
    assert bg.resets == 1
    # the odometry buffer went back in time with the scans: it was cleared and pairs again, exactly
    assert bg.odom_sources == {"odom": N_FRAMES}
    assert tr.stats["resets"] == 1  # one prediction reset (dt = -1000 s)
    # the tracks go on: a track confirmed before the jump is still there after it
    assert _confirmed_ids(r.out[JUMP_AT - 1]) & set(map(int, r.out[JUMP_AT + 1].tracks.ids))
    assert sum(bool(_confirmed_ids(o)) for o in r.out[-50:]) >= 40
    assert _agreement(r.out[-50:], clean.out[-50:]).mean() >= 0.97


def test_odometry_stops_and_comes_back(frames: list[SourceFrame], clean: Run) -> None:
    """No odometry for frames 100–159 (the base stopped publishing); then it comes back."""
    seq = [(f.scan, [] if JUMP_AT <= f.frame < 160 else f.odom) for f in frames]
    r = run_chain(seq)
    bg = r.chain.background
    # the first two scans without odometry at their stamps (within extrapolate_s = 0.2 s of the last Odom)
    # carry its motion on; the rest run on ICP alone from a constant-velocity guess
    assert bg.odom_sources == {"odom": N_FRAMES - 60, "extrapolated": 2, "icp_only": 58}
    assert [o.moving.diagnostics["odom_source"] for o in r.out[JUMP_AT - 1: JUMP_AT + 3]] == \
        ["odom", "extrapolated", "extrapolated", "icp_only"]
    assert r.out[160].moving.diagnostics["odom_source"] == "odom"
    assert bg.resets == 0
    agree = _agreement(r.out[JUMP_AT:], clean.out[JUMP_AT:])
    # moving / background as good as with odometry, beam for beam; where the two runs' tracks verify a target
    # in different frames, the completion of its surface (attenuation.complete_verified, up to ~25 beams of a
    # robot) differs too: measured min 0.928, mean 0.992
    assert agree.mean() >= 0.98 and agree.min() >= 0.9
    assert sum(bool(_confirmed_ids(o)) for o in r.out[JUMP_AT:160]) >= 45


# --------------------------------------------------------------------------- single stages


def test_non_finite_stamps_crash_nothing(frames: list[SourceFrame], clean: Run) -> None:
    """On the wire a NaN or infinite stamp is refused by the decoder (the frame is as if lost); in process,
    where nothing decodes, the stages take it as a clock fault: nothing crashes, the tracks stay finite and
    every tracker output still goes on the wire."""
    bg, cl, tr = BackgroundStage(), ClassifierStage(robot=ROBOT), TrackerStage()
    for k, f in enumerate(frames[:60]):
        scan = wire(f.scan)
        bad = k in (20, 21, 40)
        if bad:
            scan.stamp = (math.nan, math.inf, -math.inf)[(k - 20) % 3 if k != 40 else 2]
            with pytest.raises(schema.SchemaError, match="not a finite time"):
                wire(scan)
        for o in f.odom:
            bg.on_odom(o)
        mv = bg.on_scan(scan)  # type: ignore[arg-type]
        cs = cl.on_moving(mv if bad else wire(mv))  # type: ignore[arg-type]
        tracks, ver = tr.on_clusters(cs if bad else wire(cs))  # type: ignore[arg-type]
        cl.on_verified(wire(ver))  # type: ignore[arg-type]
        bg.on_verified(wire(ver))  # type: ignore[arg-type]
        schema.encode(tracks)  # every output still goes on the wire
        assert np.isfinite(tracks.state).all()
    assert tr.stats["resets"] >= 1


def test_classifier_out_of_order_and_late_feedback(clean: Run) -> None:
    cl = ClassifierStage(robot=ROBOT)
    order = list(range(60))
    order[30], order[31] = order[31], order[30]  # two frames swapped
    outs = {}
    for k in order:
        outs[k] = cl.on_moving(clean.out[k].moving)
        cl.on_verified(clean.out[k].verified)
    # scan 30 comes after 31: late, dropped; every other scan is answered
    assert outs[30] is None and cl.order.dropped_late == 1
    assert all(outs[k].scan_seq == clean.out[k].moving.scan_seq for k in order if k != 30)  # type: ignore[union-attr]
    # a Verified older than the feature history is ignored (counted), the model does not change
    version, missing = cl.model_version, cl.missing_verified
    old = next(o.verified for o in clean.out if len(o.verified.clusters))
    cl.on_verified(old)
    assert cl.model_version == version and cl.missing_verified == missing + 1


def test_classifier_learns_a_duplicated_verified_once(clean: Run) -> None:
    k = next(i for i, o in enumerate(clean.out) if len(o.verified.clusters))
    a, b = ClassifierStage(robot=ROBOT), ClassifierStage(robot=ROBOT)
    for st, dup in ((a, False), (b, True)):
        st.on_moving(clean.out[k].moving)
        st.on_verified(clean.out[k].verified)
        if dup:
            st.on_verified(clean.out[k].verified)
    assert np.array_equal(a.model().votes, b.model().votes)


def test_tracker_out_of_order_stamps(clean: Run) -> None:
    """A new frame (its seq after the last) stamped earlier than the last one (a clock fault) resets
    prediction (velocities to zero) and keeps ids."""
    tr = TrackerStage()
    for o in clean.out[:JUMP_AT]:
        last = tr.on_clusters(o.clusters)[0]  # type: ignore[index]
    before = {int(i): s for i, s in zip(last.ids, last.state, strict=True)}
    early = wire(clean.out[JUMP_AT].clusters)
    early.stamp = clean.out[JUMP_AT - 5].clusters.stamp  # type: ignore[attr-defined]
    tracks, _ = tr.on_clusters(early)  # type: ignore[arg-type,misc]
    assert tr.stats["resets"] == 1
    assert set(before) & set(map(int, tracks.ids))
    after = tr.on_clusters(clean.out[JUMP_AT + 1].clusters)[0]  # type: ignore[index]
    assert tr.stats["resets"] == 1  # dt from the early frame to the next is 0.48 s: no second reset
    assert np.isfinite(after.state).all()


def _tracker_run(cs: Sequence[schema.Clusters], extra: dict[int, schema.Clusters]) -> tuple[TrackerStage,
                                                                                               list[schema.Tracks]]:
    """``cs`` into a fresh tracker, with ``extra[k]`` put in after frame k; the tracks of ``cs``."""
    tr, out = TrackerStage(), []
    for k, c in enumerate(cs):
        got = tr.on_clusters(c)
        assert got is not None
        out.append(got[0])
        if k in extra:
            assert tr.on_clusters(wire(extra[k])) is None  # type: ignore[arg-type]
    return tr, out


def test_tracker_drops_duplicated_and_late_clusters_and_leaves_the_tracks_untouched(clean: Run) -> None:
    """Clusters of scan 60 twice and of scan 70 after scan 90: both dropped by scan_seq, counted, and the
    track estimates of every frame are bit-identical to the run without them. (Before: each was a time
    fault, dt ≤ 0, and reset the velocities of every track.)"""
    cs = [o.clusters for o in clean.out[:120]]
    _, want = _tracker_run(cs, {})
    moving = [k for k in (60, 90) if any(abs(s[1]) + abs(s[3]) > 0.1 for s in want[k].state)]
    assert moving == [60, 90], "tracks with a velocity to lose at the injected frames"
    tr, got = _tracker_run(cs, {60: cs[60], 90: cs[70]})
    assert tr.stats["dropped_duplicate"] == 1 and tr.stats["dropped_late"] == 1 and tr.stats["resets"] == 0
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g.ids, w.ids)
        for f in ("state", "cov", "mu", "confirmed"):
            assert np.asarray(getattr(g, f)).tobytes() == np.asarray(getattr(w, f)).tobytes(), f


def test_classifier_drops_a_duplicated_moving(clean: Run) -> None:
    """The same Moving twice: the second gives no clusters and leaves the feature history and the
    forgetting counter as they were."""
    cl = ClassifierStage(robot=ROBOT)
    for o in clean.out[:30]:
        cl.on_moving(o.moving)
    iteration, history = cl.voting.iteration, dict(cl._history)
    assert cl.on_moving(wire(clean.out[29].moving)) is None  # type: ignore[arg-type]
    assert cl.on_moving(wire(clean.out[25].moving)) is None  # type: ignore[arg-type]
    assert cl.voting.iteration == iteration and cl._history.keys() == history.keys()
    assert cl.order.stats == {"dropped_duplicate": 1, "dropped_late": 1, "sequence_restarts": 0}


# --------------------------------------------------------------------------- through the tracker process


@pytest.fixture
def bus(router: Router, zenoh_client: zenoh.Session) -> Iterator[Collector]:
    c = Collector(zenoh_client, f"artrack/{ROBOT}/**", {"tracks": schema.Tracks, "stats": schema.Stats})
    yield c
    c.close()


def test_tracker_process_handles_time_faults_like_the_stage(router: Router, bus: Collector, clean: Run,
                                                           zenoh_client: zenoh.Session) -> None:
    """Duplicated, late and clock-jumped Clusters into the running tracker: it stays up, answers every
    message it takes (the duplicate and the late one are dropped), and its tracks are those of the stage
    fed the same sequence."""
    cs = [o.clusters for o in clean.out[:120]]
    seq: list[schema.Message] = list(cs[:40]) + [cs[39]] + list(cs[40:70]) + [cs[20]] + \
        [shifted(c, -500.0) for c in cs[70:120]]
    seq = [wire(m) for m in seq]
    for i, m in enumerate(seq):
        m.seq = i  # the messages as a classifier would number them
    stage = TrackerStage()
    outs = [stage.on_clusters(m) for m in seq]  # type: ignore[arg-type]
    want = [o[0] for o in outs if o is not None]
    assert len(want) == len(seq) - 2
    proc = router.start("tracker", "tracker", "--robot", ROBOT, "--state-dir", str(router.logdir / "state"))
    pub = zenoh_client.declare_publisher(keys.key("artrack", ROBOT, *keys.CLUSTERS))
    try:
        bus.wait(lambda: bus.last_stats("tracker") is not None, 20, "the tracker")
        answered = 0
        for i, m in enumerate(seq):
            pub.put(schema.encode(m))
            if outs[i] is None:
                continue
            answered += 1
            bus.wait(lambda n=answered: len(bus.of("tracker/tracks")) >= n, 10, f"tracks of message {i}")
        bus.wait(lambda: (bus.last_stats("tracker") or schema.Stats(robot="", seq=0, stamp=0.0, node="")).frames_in
                 == len(seq), 5, "the tracker's stats")
        assert proc.poll() is None
    finally:
        router.stop("tracker")
    got = bus.of("tracker/tracks")
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        assert g.scan_seq == w.scan_seq  # type: ignore[attr-defined]
        np.testing.assert_array_equal(g.ids, w.ids)  # type: ignore[attr-defined]
        np.testing.assert_allclose(g.state, w.state, rtol=0, atol=1e-9)  # type: ignore[attr-defined]
    extra = bus.last_stats("tracker").extra  # type: ignore[union-attr]
    assert extra["resets"] == stage.stats["resets"] == 1  # the clock jump; the duplicate and late frame dropped
    assert extra["dropped_duplicate"] == extra["dropped_late"] == 1
