"""The tracker stage frame by frame: initiation, confirmation rules, ids, modes, bad input, Verified."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import schema
from common.config import Params
from services.tracker import bench_support
from services.tracker.pipeline import TrackerStage

RATE = 12.5
DT = 1.0 / RATE


def clusters(k: int, cog: np.ndarray, *, stamp: float | None = None, category: list[int] | None = None,
             dominant: list[bool] | None = None, votes: list[float] | None = None,
             spans: np.ndarray | None = None, evidence: list[int] | None = None) -> schema.Clusters:
    z = np.asarray(cog, dtype=float).reshape(-1, 2)
    q = z.shape[0]
    return schema.Clusters(
        robot="t", seq=k, stamp=k * DT if stamp is None else stamp, scan_seq=k, pose=np.array([0.5, -0.2, 0.1]),
        points=np.nan_to_num(z), offsets=np.arange(q + 1, dtype=np.int32), cog=z, features=np.zeros((q, 14)),
        category=np.asarray(category if category is not None else [-1] * q, dtype=np.int32),
        dominant=np.asarray(dominant if dominant is not None else [False] * q, dtype=bool),
        beam_span=(np.asarray(spans, dtype=np.int32) if spans is not None
                   else np.tile(np.array([[100, 110]], np.int32), (q, 1))),
        votes=np.asarray(votes if votes is not None else [], dtype=float),
        evidence=None if evidence is None else np.asarray(evidence, dtype=np.int8))


def walker(k: int, start: tuple[float, float] = (1.0, 0.0), v: tuple[float, float] = (1.0, 0.3)) -> np.ndarray:
    return np.array([start[0] + v[0] * k * DT, start[1] + v[1] * k * DT])


def check_message(tracks: schema.Tracks, verified: schema.Verified) -> None:
    """Both messages encode (shapes and dtypes valid) and the estimates are finite."""
    schema.encode(tracks)
    schema.encode(verified)
    assert np.isfinite(tracks.state).all() and np.isfinite(tracks.cov).all() and np.isfinite(tracks.mu).all()


def test_static_world_gives_no_confirmed_tracks() -> None:
    """Static objects leaking through the background (noisy, sometimes missed) plus clutter: never confirmed."""
    rng = np.random.default_rng(7)
    objects = rng.uniform(-6.0, 6.0, (8, 2))
    stage = TrackerStage()
    confirmed_ever = 0
    for k in range(800):
        seen = rng.random(8) < 0.8
        z = objects[seen] + rng.normal(0.0, 0.04, (int(seen.sum()), 2))
        z = np.concatenate([z, rng.uniform(-8.0, 8.0, (rng.poisson(1.0), 2))])
        tracks, verified = stage.on_clusters(clusters(k, z))
        confirmed_ever += int(tracks.confirmed.sum())
        assert verified.clusters.size == 0
    assert confirmed_ever == 0
    assert stage.stats["initiated"] >= 8  # tentative tracks were started on them, and stayed tentative


def test_walking_target_is_confirmed_followed_and_verified() -> None:
    stage = TrackerStage()
    rng = np.random.default_rng(1)
    confirmed_at = None
    for k in range(60):
        z = walker(k) + rng.normal(0.0, 0.04, 2)
        # a NaN cluster first, so that Verified must map indices back to the message
        cog = np.stack([[np.nan, np.nan], z])
        spans = np.array([[0, 3], [150, 158]])
        tracks, verified = stage.on_clusters(clusters(k, cog, spans=spans))
        check_message(tracks, verified)
        if tracks.confirmed.any() and confirmed_at is None:
            confirmed_at = k
        if confirmed_at is not None:
            assert list(tracks.ids[tracks.confirmed]) == [1]
            assert verified.clusters.tolist() == [1] and verified.track_ids.tolist() == [1]
            assert verified.occluded.tolist() == [[148, 160]]  # span widened by 2 beams each side
    assert confirmed_at is not None and confirmed_at <= 10  # 0.3 m at 1 m/s, and 4 of 6 hits
    state = tracks.state[0]
    truth = walker(59)
    assert np.hypot(state[0] - truth[0], state[2] - truth[1]) < 0.1
    assert abs(state[1] - 1.0) < 0.15 and abs(state[3] - 0.3) < 0.15
    assert stage.stats["dropped_nan"] == 60
    assert tracks.pose.tolist() == [0.5, -0.2, 0.1] and tracks.scan_seq == 59
    np.testing.assert_allclose(tracks.mu.sum(axis=1), 1.0)
    assert tracks.nis_lower < tracks.nis_upper and np.isfinite(tracks.rms)


def test_speed_limits_block_confirmation() -> None:
    """Too fast (5 m/s, above max_speed) is never confirmed; a slow robot (0.3 m/s) is, once it moved."""
    fast, slow = TrackerStage(), TrackerStage()
    rng = np.random.default_rng(2)
    slow_confirmed = None
    for k in range(80):
        tf, _ = fast.on_clusters(clusters(k, walker(k, v=(5.0, 0.0)) + rng.normal(0.0, 0.03, 2)))
        ts, _ = slow.on_clusters(clusters(k, walker(k, v=(0.3, 0.0)) + rng.normal(0.0, 0.03, 2)))
        assert not tf.confirmed.any()
        if ts.confirmed.any() and slow_confirmed is None:
            slow_confirmed = k
    assert slow_confirmed is not None and slow_confirmed * DT * 0.3 >= 0.3 - 0.1  # it had to move 0.3 m


@pytest.mark.parametrize("evidence,confirmed", [(schema.FAMILIAR, True), (schema.UNFAMILIAR, True),
                                                (schema.OUTLIER, False)])
def test_the_classifiers_evidence_gates_confirmation(evidence: int, confirmed: bool) -> None:
    """Clusters of dominant categories (familiar) and of shapes not learned yet (unfamiliar) confirm; clusters
    of categories that do not dominate a mature voting vector (outliers) do not, by default."""
    stage = TrackerStage()
    for k in range(40):
        tracks, _ = stage.on_clusters(clusters(k, walker(k), category=[1], evidence=[evidence]))
    assert bool(tracks.confirmed.any()) is confirmed
    assert tracks.category.tolist() == [1]


def test_a_classifier_that_says_nothing_leaves_the_clusters_unfamiliar() -> None:
    stage = TrackerStage()
    for k in range(40):
        tracks, _ = stage.on_clusters(clusters(k, walker(k), category=[1], dominant=[False], votes=[40.0, 5.0]))
    assert tracks.confirmed.tolist() == [True]  # no evidence field: the unfamiliar rule


def test_ids_increase_from_one_and_are_never_reused() -> None:
    stage = TrackerStage()
    seen: list[int] = []
    for k in range(200):
        z = []
        if k < 60:
            z.append(walker(k))
        if 40 <= k < 150:
            z.append(walker(k - 40, start=(-3.0, 2.0), v=(0.0, -1.0)))
        if k >= 120:
            z.append(walker(k - 120, start=(2.0, 5.0), v=(-1.0, 0.0)))
        tracks, _ = stage.on_clusters(clusters(k, np.array(z).reshape(-1, 2)))
        for i in tracks.ids.tolist():
            if i not in seen:
                seen.append(i)
    assert seen == list(range(1, len(seen) + 1))
    assert len(seen) == 3  # each target kept one track; the finished ones were deleted, not reused
    assert tracks.ids.tolist() == [3]


def test_track_is_deleted_after_misses_and_covariance_growth() -> None:
    stage = TrackerStage()
    for k in range(30):
        tracks, _ = stage.on_clusters(clusters(k, walker(k)))
    assert tracks.confirmed.tolist() == [True]
    for k in range(30, 60):
        tracks, _ = stage.on_clusters(clusters(k, np.zeros((0, 2))))
        if k < 30 + stage.config.management.confirmed_max_misses - 1:
            assert tracks.ids.tolist() == [1]
    assert tracks.ids.size == 0 and stage.stats["deleted"] == 1


def turning_run(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """CT probability through a straight segment, a 0.8 rad/s turn, and a straight segment again."""
    rng = np.random.default_rng(seed)
    stage = TrackerStage()
    pos, heading, mus = np.zeros(2), 0.2, []
    for k in range(300):
        heading += (0.8 if 100 <= k < 200 else 0.0) * DT
        pos = pos + DT * np.array([np.cos(heading), np.sin(heading)])
        tracks, _ = stage.on_clusters(clusters(k, pos + rng.normal(0.0, 0.05, 2)))
        mus.append(tracks.mu[0])
    mu = np.array(mus)
    return mu[30:100].mean(axis=0), mu[130:200].mean(axis=0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ct_mode_wins_in_turns_and_cv_on_straight_paths(seed: int) -> None:
    straight, turn = turning_run(seed)
    assert straight[0] > 0.55  # CV
    assert turn[1] > 0.6  # CT
    assert turn[1] > straight[1] + 0.15


def test_bad_time_steps_reset_prediction_safely() -> None:
    stage = TrackerStage()
    k = 0
    for k in range(30):
        tracks, _ = stage.on_clusters(clusters(k, walker(k)))
    assert tracks.confirmed.tolist() == [True]
    stamp = 29 * DT
    # new scans (seq 30, 31, 32) whose clock fails: the same stamp again (dt = 0), a stamp going back
    # (dt < 0), a NaN stamp: reset, keep the track. (The same scan again is dropped by its seq instead.)
    for n, s in enumerate((stamp, stamp - 0.5, float("nan"))):
        out = stage.on_clusters(clusters(30 + n, walker(29), stamp=s))
        assert out is not None
        tracks, verified = out
        check_message(tracks, verified)
        assert tracks.ids.tolist() == [1] and tracks.confirmed.tolist() == [True]
        assert tracks.state[0, 1] == 0.0 or abs(tracks.state[0, 1]) < 0.5  # velocity re-initialised
    assert stage.stats["resets"] == 3
    # a 5 s gap (dt > 1 s): reset again; the target then continues and is tracked on
    for j in range(40):
        tracks, verified = stage.on_clusters(clusters(33 + j, walker(29 + j), stamp=stamp + 5.0 + j * DT))
        check_message(tracks, verified)
    assert stage.stats["resets"] == 4
    assert tracks.ids.tolist() == [1] and tracks.confirmed.tolist() == [True]
    assert abs(tracks.state[0, 1] - 1.0) < 0.2


def test_nan_and_absurd_clusters_are_dropped_and_counted() -> None:
    stage = TrackerStage()
    cog = np.array([[np.nan, 1.0], [np.inf, 0.0], [1e300, 2.0], [2.0, 2.0]])
    tracks, verified = stage.on_clusters(clusters(0, cog))
    check_message(tracks, verified)
    assert stage.stats["dropped_nan"] == 2 and stage.stats["dropped_far"] == 1
    assert tracks.ids.tolist() == [1]
    np.testing.assert_allclose(tracks.state[0, [0, 2]], [2.0, 2.0])


def test_a_category_beyond_the_fleet_views_bound_is_no_category() -> None:
    """One corrupt category (2^31 − 1, which int32 allows) is counted and taken as "none": the tracks are those
    of the same walk without it (the track's category count is as wide as its largest category, and that
    one asked for 6 GB)."""
    runs = []
    for corrupt in (False, True):
        stage = TrackerStage()
        for k in range(20):
            category = [2**31 - 1 if corrupt and k == 10 else -1]
            tracks, _ = stage.on_clusters(clusters(k, walker(k), category=category))
        runs.append((tracks, stage.stats["category_out_of_range"]))
    (clean, n_clean), (bad, n_bad) = runs
    assert (n_clean, n_bad) == (0, 1)
    assert bad.ids.tolist() == clean.ids.tolist() == [1] and bad.confirmed.tolist() == [True]
    np.testing.assert_array_equal(bad.state, clean.state)


finite = st.floats(-50.0, 50.0, allow_nan=False)
anything = st.one_of(finite, st.just(float("nan")), st.just(float("inf")), st.just(-1e308), st.just(1e12))


@settings(max_examples=40, deadline=None, derandomize=True)
@given(frames=st.lists(st.tuples(st.lists(st.tuples(anything, anything), max_size=8),
                                 st.one_of(st.floats(-0.5, 2.0), st.just(float("nan")))),
                       min_size=1, max_size=25))
def test_random_bad_input_never_crashes(frames: list[tuple[list[tuple[float, float]], float]]) -> None:
    stage = TrackerStage()
    stamp = 0.0
    for k, (cogs, step) in enumerate(frames):
        stamp = stamp + step if np.isfinite(step) else step
        tracks, verified = stage.on_clusters(clusters(k, np.array(cogs, dtype=float).reshape(-1, 2), stamp=stamp))
        check_message(tracks, verified)
        if not np.isfinite(stamp):
            stamp = 0.0
        assert np.all(np.diff(tracks.ids) > 0)


def test_splitting_groups_changes_nothing_in_the_stage() -> None:
    msgs = bench_support.clusters_messages(bench_support.make_scene(12, 60, seed=4))
    a = TrackerStage(bench_support.tracker_params())
    # one group: exact EHM over all tracks
    b = TrackerStage(bench_support.tracker_params().with_overrides({"tracker.split_groups": False,
                                                                   "tracker.jpda.enumeration_max_events": 0}))
    largest = 0
    for m in msgs:
        ta, va = a.on_clusters(m)
        tb, vb = b.on_clusters(m)
        largest = max(largest, a.stats["largest_group"])
        assert ta.ids.tolist() == tb.ids.tolist()
        np.testing.assert_allclose(ta.state, tb.state, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ta.mu, tb.mu, rtol=0, atol=1e-9)
        assert va.clusters.tolist() == vb.clusters.tolist()
    assert a.stats["groups"] > 1 and b.stats["groups"] == 1
    assert largest >= 2  # groups of several tracks did occur


def test_default_config_is_the_documented_one() -> None:
    cfg = Params().tracker
    assert cfg.nis_window == 20 and cfg.max_dt == 1.0
    assert cfg.imm.transition == ((0.95, 0.05), (0.05, 0.95))


def test_a_flood_of_clusters_is_capped() -> None:
    stage = TrackerStage(Params().with_overrides({"tracker.management.max_tracks": 50}))
    rng = np.random.default_rng(0)
    for k in range(3):
        tracks, verified = stage.on_clusters(clusters(k, rng.uniform(-40.0, 40.0, (400, 2))))
        check_message(tracks, verified)
        assert tracks.ids.size <= 50
    assert stage.stats["initiation_refused"] > 0


def _stop_and_drop_out(params: Params, dropout: int) -> tuple[list[int], list[int]]:
    """A target walks for 30 frames, stands for 25, is not seen for ``dropout`` frames (a dropout, a person
    passing in front) and is seen again where it stands: the confirmed ids after the walk and at the end."""
    stage = TrackerStage(params)
    k = 0
    for k in range(30):
        tracks, _ = stage.on_clusters(clusters(k, walker(k)))
    walked = tracks.ids[tracks.confirmed].tolist()
    stand = walker(29)
    for k in range(30, 55):
        stage.on_clusters(clusters(k, stand))
    for k in range(55, 55 + dropout):
        stage.on_clusters(clusters(k, np.zeros((0, 2))))
    for k in range(55 + dropout, 60 + dropout):
        tracks, _ = stage.on_clusters(clusters(k, stand))
    return walked, tracks.ids[tracks.confirmed].tolist()


def test_a_confirmed_target_that_stands_keeps_its_track_through_a_dropout() -> None:
    # (re-acquisition off: this is the deletion rule alone)
    standing = Params().with_overrides({"tracker.management.standing_speed": 0.3,
                                        "tracker.management.standing_max_misses": 25,
                                        "tracker.management.reacquire.within_s": 0.0})
    # 20 frames unseen (1.6 s): a walking target's limit is 10 misses, a standing one's 25
    assert _stop_and_drop_out(standing, 20) == ([1], [1])
    off = Params().with_overrides({"tracker.management.standing_speed": 0.0,
                                   "tracker.management.reacquire.within_s": 0.0})
    walked, after = _stop_and_drop_out(off, 20)
    assert walked == [1] and after == []  # deleted, and standing it is never confirmed again
    # a moving target still goes after confirmed_max_misses (the rule reads the estimated speed)
    stage = TrackerStage(standing)
    for k in range(30):
        stage.on_clusters(clusters(k, walker(k)))
    for k in range(30, 42):
        tracks, _ = stage.on_clusters(clusters(k, np.zeros((0, 2))))
    assert tracks.ids.size == 0


def test_a_target_lost_while_it_stands_is_resumed_with_its_id() -> None:
    # 30 frames unseen (2.4 s): the confirmed track is deleted after 10 misses either way
    on = Params().with_overrides({"tracker.management.reacquire.within_s": 5.0})
    assert _stop_and_drop_out(on, 30) == ([1], [1])  # confirmed again within 5 frames, as track 1
    off = Params().with_overrides({"tracker.management.reacquire.within_s": 0.0})
    assert _stop_and_drop_out(off, 30) == ([1], [])  # standing, the new tentative track is never confirmed
    # static structure where no confirmed track was lost still needs to move to be confirmed
    stage = TrackerStage(on)
    for k in range(40):
        tracks, _ = stage.on_clusters(clusters(k, np.array([3.0, 1.0])))
    assert not tracks.confirmed.any() and stage.stats["resumed"] == 0


def _walk_behind_a_box(params: Params, hidden: int, stranger: bool = False) -> tuple[list[int], list[int]]:
    """A target walks 30 frames (about 1.2 m), is unseen for ``hidden`` frames (behind a box) and comes out
    where it walked to, walking on; ``stranger``: what comes out is another target, 3 m aside of that. The
    confirmed ids before the box and 15 frames after it."""
    stage = TrackerStage(params)
    for k in range(30):
        tracks, _ = stage.on_clusters(clusters(k, walker(k)))
    before = tracks.ids[tracks.confirmed].tolist()
    for k in range(30, 30 + hidden):
        stage.on_clusters(clusters(k, np.zeros((0, 2))))
    aside = np.array([-0.9, 3.0]) if stranger else np.zeros(2)
    for k in range(30 + hidden, 45 + hidden):
        tracks, _ = stage.on_clusters(clusters(k, walker(k) + aside))
    return before, tracks.ids[tracks.confirmed].tolist()


def test_a_target_that_walked_on_behind_a_box_resumes_its_id_where_it_comes_out() -> None:
    """Lost for 2 s (25 frames, deleted after 10 misses) while it walks at 1.04 m/s, the target comes out
    2.1 m on from its last cluster: outside ``reacquire.radius_m`` of it, inside the gate of its prediction
    (``reacquire.predicted``), and it keeps its id."""
    predicted = Params().with_overrides({"tracker.management.reacquire.predicted": True})
    assert _walk_behind_a_box(predicted, 25) == ([1], [1])
    # gated by the last cluster alone (the default) it comes out as a new track
    assert _walk_behind_a_box(Params(), 25) == ([1], [2])
    # another target that comes out 3 m from the prediction does not take the lost track's id
    assert _walk_behind_a_box(predicted, 25, stranger=True) == ([1], [2])


def _stand_and_drop_out_twice(params: Params) -> tuple[list[int], list[int], list[float]]:
    """A target walks 30 frames (about 1 m), stands, and is unseen for 30 frames twice (a person passing in
    front, then another): the confirmed ids after each return and the ``Verified.travelled`` at the end."""
    stage = TrackerStage(params)
    for k in range(30):
        stage.on_clusters(clusters(k, walker(k)))
    stand, ids = walker(29), []
    frame = iter(range(30, 1000))
    for _ in range(2):
        for _ in range(20):
            stage.on_clusters(clusters(next(frame), stand))
        for _ in range(30):
            stage.on_clusters(clusters(next(frame), np.zeros((0, 2))))
        for _ in range(10):
            tracks, verified = stage.on_clusters(clusters(next(frame), stand))
        ids.append(tracks.ids[tracks.confirmed].tolist())
    return ids[0], ids[1], np.asarray(verified.travelled).tolist()


def test_a_resumed_track_keeps_its_proof_that_it_moved_and_is_resumed_again() -> None:
    """Re-acquisition resumes a standing target lost for 2.4 s; lost a second time, it is resumed again (one
    id through both) only if the resumed track kept the lost track's birth: born again where it stands, it
    had travelled 0 m, less than ``reacquire.min_travel_m``, and is not remembered as lost."""
    first, second, travelled = _stand_and_drop_out_twice(Params())
    assert first == [1] and second == [1]
    assert len(travelled) == 1 and travelled[0] >= 1.0  # the background's last free range still sees it proved
    off = Params().with_overrides({"tracker.management.reacquire.keep_birth": False})
    first, second, travelled = _stand_and_drop_out_twice(off)
    assert first == [1] and second == []


def test_verified_tracked_equals_the_straightforward_concatenation() -> None:
    """``TrackerStage.tracked``'s arrays (positions by a slice, each concatenation casting into its dtype)
    are those of list indexing and ``astype`` after the concatenation, values, dtypes and shapes, on the
    bench's 10 targets in clutter frame by frame, with the cap above and below the held tracks."""
    from common import schema as sch
    from services.tracker import bench_support, imm, management, models
    from services.tracker.pipeline import TrackerStage

    for cap in (200, 12):
        params = bench_support.tracker_params().with_overrides({"limits.max_tracks": cap,
                                                                "tracker.management.max_tracks": cap})
        stage = TrackerStage(params)
        lost_frames = 0
        for k, m in enumerate(bench_support.clusters_messages(bench_support.make_scene(10, 150, 2))):
            stage.on_clusters(m)
            table, mc = stage.tracks, stage.config.management
            xbar = imm.combine(table.x, table.P, table.mu)[0]
            stamp = float(m.stamp)
            resumed = set(stage._resumed)
            xy, kind, travel = stage.tracked(xbar, stamp)
            stage._resumed = resumed
            moved = management.travelled(table)
            proved = (moved >= mc.reacquire.min_travel_m) | np.isin(table.ids, list(resumed))
            resuming = management.lost_track_nearby(table, stage._lost, stamp, mc) >= 0
            want_kind = np.where(table.confirmed, np.where(proved, sch.TRACK_PROVED, sch.TRACK_CONFIRMED),
                                 np.where(resuming, sch.TRACK_RESUMING, sch.TRACK_TENTATIVE))[:cap]
            held = xbar[:cap, [models.IX, models.IY]].reshape(-1, 2)
            room = max(cap - held.shape[0], 0)
            lost = stage._lost.xy[-room:] if room else np.zeros((0, 2))
            want = (np.concatenate([held, lost]).astype(np.float64),
                    np.concatenate([want_kind, np.full(lost.shape[0], sch.TRACK_LOST)]).astype(np.int8),
                    np.concatenate([moved[:cap], np.full(lost.shape[0], np.nan)]).astype(np.float32))
            for have, w in zip((xy, kind, travel), want, strict=True):
                assert have.dtype == w.dtype and have.shape == w.shape and np.array_equal(have, w, equal_nan=True)
            lost_frames += int(lost.shape[0] > 0)
            if k == 149:
                assert lost_frames > 10 if cap == 200 else table.count >= cap - 2
