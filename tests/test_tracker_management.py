"""Track management rules that are easiest to check on a hand-made track table."""

from __future__ import annotations

import numpy as np

from common.config import ManagementParams, Params
from common.schema import FAMILIAR, FLEET_MOVING, FLEET_NOVEL, FLEET_STATIC, NOVEL, OUTLIER, STATIC, UNFAMILIAR
from services.tracker import imm, management


def _table(xy: list[tuple[float, float]], confirmed: list[bool], misses: list[int]) -> management.TrackTable:
    cfg = ManagementParams()
    z = np.asarray(xy, float)
    t = management.new_tracks(z, 1, 0.0, np.array([0.5, 0.5]), 0.06, np.zeros(len(xy), np.int64),
                              np.full(len(xy), UNFAMILIAR, np.int8), cfg)
    t.confirmed = np.asarray(confirmed)
    t.misses = np.asarray(misses, np.int64)
    return t


def _delete(t: management.TrackTable) -> list[bool]:
    xbar, Pbar = imm.combine(t.x, t.P, t.mu)
    return management.to_delete(t, xbar, Pbar, ManagementParams()).tolist()


def test_coalesced_confirmed_tracks_keep_the_older_or_the_one_that_sees_the_target() -> None:
    # ids 1, 2 on one target (0.1 m apart), id 3 alone: the younger duplicate goes
    assert _delete(_table([(0.0, 0.0), (0.1, 0.0), (2.0, 0.0)], [True, True, True], [0, 0, 0])) == [
        False, True, False]
    # the older one is coasting (3 misses), the younger sees the target: the coasting one goes
    assert _delete(_table([(0.0, 0.0), (0.1, 0.0)], [True, True], [3, 0])) == [True, False]
    # farther apart than merge_distance (0.3 m): two targets, both kept
    assert _delete(_table([(0.0, 0.0), (0.35, 0.0)], [True, True], [0, 0])) == [False, False]
    # a tentative track near a confirmed one goes, whatever its id (the rule that was there before)
    assert _delete(_table([(0.0, 0.0), (0.1, 0.0)], [False, True], [0, 0])) == [True, False]


def _walk(cfg: ManagementParams, evidence: int, frames: int, step_m: float = 0.11,
          pose_sigma: tuple[float, float] = (0.0, 0.0), laser: tuple[float, float] = (0.0, 0.0),
          d2: float | None = None) -> int | None:
    """A tentative track seen in every frame at 12.5 Hz, its cluster ``step_m`` further each frame, with the
    given evidence (and squared Mahalanobis distance ``d2``); the frame it is confirmed in (None: not within
    ``frames``)."""
    t = management.new_tracks(np.array([[3.0, 0.0]]), 1, 0.0, np.array([0.5, 0.5]), 0.06, np.zeros(1, np.int64),
                              np.full(1, evidence, np.int8), cfg)
    for k in range(1, frames):
        z = np.array([[3.0 + step_m * k, 0.0]])
        management.record_frame(t, np.array([True]), np.zeros(1, np.int64), np.full(1, evidence, np.int8), z,
                                np.asarray(pose_sigma), d2=None if d2 is None else np.array([d2]))
        xbar = np.array([[z[0, 0], step_m * 12.5, 0.0, 0.0, 0.0]])
        if management.confirmable(t, xbar, k / 12.5, np.asarray(laser), cfg)[0]:
            return k
    return None


def test_confirmation_is_graded_by_what_the_classifier_says() -> None:
    """Familiar clusters confirm on the familiar rule (4 of 6 hits, 0.3 m), unfamiliar ones on theirs (here 8
    of 10, 0.6 m), outliers never (their rule is off)."""
    cfg = Params().with_overrides({"tracker.management.confirmation.unfamiliar.m": 8,
                                   "tracker.management.confirmation.unfamiliar.n": 10,
                                   "tracker.management.confirmation.unfamiliar.min_displacement_m": 0.6}
                                  ).tracker.management
    assert cfg.confirmation.window == 10
    assert _walk(cfg, FAMILIAR, 20) == 3  # 4 hits (birth + 3), 0.33 m moved
    assert _walk(cfg, UNFAMILIAR, 20) == 7  # 8 hits, 0.77 m ≥ 0.6 m
    assert _walk(cfg, OUTLIER, 40) is None
    on = Params().with_overrides({"tracker.management.confirmation.outlier.enabled": True}).tracker.management
    assert _walk(on, OUTLIER, 20) == 3


def test_a_shape_the_fleet_knows_confirms_sooner_one_it_never_saw_moving_needs_more() -> None:
    """The fleet rule (docs/fleet.md): familiar clusters (a dominant category of the votes, from the first frame
    with a fleet model) confirm on fewer hits than today's 4 of 6, novel ones (a mature vector does not know
    them) on more; an immature vector (a lone robot's first targets) keeps today's rule; a new shape is still
    confirmed within 3 s (37 frames at 12.5 Hz)."""
    cfg = Params().with_overrides({"tracker.management.confirmation.familiar.m": 3,
                                   "tracker.management.confirmation.familiar.n": 4,
                                   "tracker.management.confirmation.familiar.min_displacement_m": 0.2,
                                   "tracker.management.confirmation.novel.m": 7,
                                   "tracker.management.confirmation.novel.n": 8,
                                   "tracker.management.confirmation.novel.min_displacement_m": 0.5}
                                  ).tracker.management
    familiar, unfamiliar, novel = _walk(cfg, FAMILIAR, 40), _walk(cfg, UNFAMILIAR, 40), _walk(cfg, NOVEL, 40)
    assert (familiar, unfamiliar, novel) == (2, 3, 6)  # 3, 4 and 7 hits
    assert novel is not None and novel < 37
    # by default the novel rule is the unfamiliar one (a lone robot's confirmation is unchanged)
    assert _walk(Params().tracker.management, NOVEL, 40) == _walk(Params().tracker.management, UNFAMILIAR, 40) == 3


def test_clusters_of_a_category_seen_on_static_structure_confirm_on_the_static_rule() -> None:
    """STATIC evidence (a category whose verified clusters came from near-static tracks, classifier/motion.py)
    has its own rule: here 7 of 8 hits and 0.6 m, against familiar 3 of 4 and 0.2 m; by default it is the same
    rule as the others (a lone robot's confirmation is unchanged). A track half familiar, half static is
    familiar (the familiar side wins a tie)."""
    cfg = Params().with_overrides({"tracker.management.confirmation.familiar.m": 3,
                                   "tracker.management.confirmation.familiar.n": 4,
                                   "tracker.management.confirmation.familiar.min_displacement_m": 0.2,
                                   "tracker.management.confirmation.static.m": 7,
                                   "tracker.management.confirmation.static.n": 8,
                                   "tracker.management.confirmation.static.min_displacement_m": 0.6}
                                  ).tracker.management
    assert (_walk(cfg, FAMILIAR, 40), _walk(cfg, STATIC, 40)) == (2, 6)  # 3 hits 0.22 m; 7 hits 0.66 m
    off = Params().with_overrides({"tracker.management.confirmation.static.enabled": False}).tracker.management
    assert _walk(off, STATIC, 40) is None
    default = Params().tracker.management
    assert _walk(default, STATIC, 40) == _walk(default, FAMILIAR, 40) == 3
    t = management.new_tracks(np.zeros((1, 2)), 1, 0.0, np.array([0.5, 0.5]), 0.06, np.zeros(1, np.int64),
                              np.full(1, STATIC, np.int8), default)
    management.record_frame(t, np.array([True]), np.zeros(1, np.int64), np.full(1, FAMILIAR, np.int8),
                            np.zeros((1, 2)), np.zeros(2))
    assert management.track_evidence(t, 0.5).tolist() == [FAMILIAR]
    t.evidence[0, -1] = STATIC
    assert management.track_evidence(t, 0.5).tolist() == [STATIC]


def test_a_static_object_seen_from_a_robot_that_knows_its_pose_poorly_is_not_confirmed() -> None:
    """Pose errors alone make a static object 4 m away seem to move: 2° of heading error a frame moves it
    0.14 m a frame. Its apparent 0.05 m a frame is within 3σ of that, so it is never confirmed; a person 1.5 m
    away walking 0.1 m a frame is, once its motion outgrows the √k growth of the pose error."""
    cfg = Params().with_overrides({"tracker.management.pose_error_sigmas": 3.0}).tracker.management
    poor = (0.02, np.radians(2.0))
    assert _walk(cfg, FAMILIAR, 60, step_m=0.05, pose_sigma=poor, laser=(-1.0, 0.0)) is None
    assert _walk(cfg, FAMILIAR, 60, step_m=0.05, laser=(-1.0, 0.0)) == 7  # a known pose: 0.35 m, confirmed
    person = _walk(cfg, FAMILIAR, 60, step_m=0.1, pose_sigma=poor, laser=(1.5, 0.0))
    print('the person is confirmed in frame', person)
    assert person is not None and person > 3


def test_a_track_whose_clusters_are_not_where_it_predicts_is_not_confirmed() -> None:
    """max_mean_d2 (on by default, 2: the mean of χ²₂): a tentative track that takes a cluster 2.5σ from its
    prediction every frame (d² = 6.25, hopping between pieces of clutter or static structure that jitters
    under pose errors) is never confirmed; one whose clusters fit (d² = 1.4) is, as it is with the rule off."""
    on = ManagementParams()
    assert on.max_mean_d2 == 2.0
    off = Params().with_overrides({"tracker.management.max_mean_d2": float("inf")}).tracker.management
    assert _walk(on, UNFAMILIAR, 40, d2=6.25) is None
    assert _walk(off, UNFAMILIAR, 40, d2=6.25) == 3
    assert _walk(on, UNFAMILIAR, 40, d2=1.4) == 3


def _kd_tree_pairs(z: np.ndarray, r: float) -> np.ndarray:
    """The close pairs as initiation found them before: a k-d tree a hair wider, then the strict test."""
    from scipy.spatial import cKDTree

    pairs = cKDTree(z).query_pairs(r * (1.0 + 1e-9), output_type="ndarray")
    if pairs.size:
        d = np.sqrt(((z[pairs[:, 0]] - z[pairs[:, 1]]) ** 2).sum(axis=-1))
        pairs = pairs[d < r]
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))].reshape(-1, 2) if pairs.size else pairs.reshape(0, 2)


def test_close_pairs_are_the_k_d_tree_pairs_on_both_sides_of_the_matrix_size() -> None:
    rng = np.random.default_rng(7)
    r = ManagementParams().init_min_separation
    compared = 0
    for n in (2, 3, 10, management.PAIRS_MATRIX_MAX, management.PAIRS_MATRIX_MAX + 1, 300):
        for quantised in (False, True):
            z = rng.uniform(0.0, np.sqrt(n) * 1.5 * r, size=(n, 2))
            if quantised:  # on a grid of r/4: many pairs exactly r apart, which the strict test excludes
                z = np.round(z / (0.25 * r)) * (0.25 * r)
            got, want = management.close_pairs(z, r), _kd_tree_pairs(z, r)
            assert got.dtype == np.int64 and got.shape == want.shape
            assert np.array_equal(got, want)
            compared += want.shape[0]
    assert compared > 300  # the sets are not trivially empty


def test_the_tracker_service_starts_without_scipy_spatial() -> None:
    # scipy.spatial and what it imports are ~16 MB of resident memory; the tracker only needs a k-d tree for
    # a flood of initiation candidates, and imports it then
    import subprocess
    import sys

    code = "import sys, services.tracker.service; print('scipy.spatial' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def _kind_by_loop(table: management.TrackTable, min_fraction: float) -> np.ndarray:
    """track_evidence as one count and one comparison per kind, the last that holds winning (its earlier form)."""
    hits = np.maximum(table.hits.sum(axis=1), 1)
    kind = np.full(table.count, UNFAMILIAR, np.int8)
    for code in (NOVEL, OUTLIER, STATIC, FAMILIAR, FLEET_NOVEL, FLEET_MOVING, FLEET_STATIC):
        kind[(table.evidence == code).sum(axis=1) >= min_fraction * hits] = code
    return kind


def _confirmable_by_loop(table: management.TrackTable, xbar: np.ndarray, stamp: float, laser_xy: np.ndarray,
                         cfg: ManagementParams, resumes: np.ndarray) -> np.ndarray:
    """confirmable in its earlier form: the M-of-N rule of each kind in turn, each with the sum of its window's
    slice (what the lookup by kind replaces); rules 1–4 and the mean d² as confirmable has them."""
    speed = np.hypot(xbar[:, 1], xbar[:, 3])
    moved = management.travelled(table)
    age = np.maximum(stamp - table.birth_stamp, 1e-9)
    motion = (speed >= cfg.min_speed) & (speed <= cfg.max_speed) & (moved / age >= cfg.min_speed)
    if cfg.pose_error_sigmas > 0.0:
        motion &= moved >= cfg.pose_error_sigmas * management.apparent_motion_sigma(table, laser_xy)
    ok = table.hits[:, -1] & (motion | resumes)
    seen = np.isfinite(table.d2)
    ok &= np.where(seen, table.d2, 0.0).sum(axis=1) / np.maximum(seen.sum(axis=1), 1) <= cfg.max_mean_d2
    conf = cfg.confirmation
    kind = _kind_by_loop(table, conf.min_fraction)
    passes = np.zeros(table.count, bool)
    for code, rule in ((FAMILIAR, conf.familiar), (UNFAMILIAR, conf.unfamiliar), (NOVEL, conf.novel),
                       (OUTLIER, conf.outlier), (STATIC, conf.static), (FLEET_MOVING, conf.fleet_moving),
                       (FLEET_STATIC, conf.fleet_static), (FLEET_NOVEL, conf.fleet_novel)):
        if rule.enabled:
            hits = table.hits[:, -rule.n:].sum(axis=1)
            passes |= (kind == code) & (hits >= rule.m) & ((moved >= rule.min_displacement_m) | resumes)
    return ok & passes & ~table.confirmed


def test_track_kinds_and_confirmation_rules_by_table_lookup_equal_the_rule_by_rule_loop() -> None:
    rng = np.random.default_rng(7)
    trees = [Params(), Params().with_overrides({"tracker.management.confirmation.outlier.enabled": True,
                                                "tracker.management.confirmation.novel.n": 3,
                                                "tracker.management.confirmation.novel.m": 2,
                                                "tracker.management.confirmation.familiar.n": 40,
                                                "tracker.management.confirmation.static.enabled": False})]
    kinds_seen: set[int] = set()
    confirmed = 0
    for params in trees:
        cfg = params.tracker.management
        N = cfg.confirmation.window
        for trial in range(150):
            T = int(rng.integers(0, 25))
            t = management.TrackTable(
                np.arange(T), rng.normal(size=(T, 2, 5)), np.zeros((T, 2, 5, 5)), np.full((T, 2), 0.5),
                rng.random(T) < 0.2, rng.random((T, N)) < rng.random(), rng.integers(-2, 10, (T, N)),
                rng.integers(-2, 8, (T, N)).astype(np.int8), rng.integers(0, 5, T), rng.normal(size=(T, 2)),
                rng.random(T), rng.normal(size=(T, 2)), rng.random((T, 2)) * 1e-4, rng.random(T) * 1e-2,
                np.where(rng.random((T, N)) < 0.5, rng.random((T, N)) * 4, np.nan))
            xbar = rng.normal(size=(T, 5))
            resumes = rng.random(T) < 0.2 if trial % 2 else np.zeros(T, bool)
            for min_fraction in (0.0, 0.4, 0.5, 1.0):
                kind = management.track_evidence(t, min_fraction)
                assert kind.dtype == np.int8
                assert kind.tolist() == _kind_by_loop(t, min_fraction).tolist()
                kinds_seen.update(kind.tolist())
            new = management.confirmable(t, xbar, 3.0, np.zeros(2), cfg, resumes)
            assert new.tolist() == _confirmable_by_loop(t, xbar, 3.0, np.zeros(2), cfg, resumes).tolist()
            confirmed += int(new.sum())
    assert kinds_seen == {FAMILIAR, UNFAMILIAR, OUTLIER, NOVEL, STATIC, FLEET_MOVING, FLEET_STATIC, FLEET_NOVEL}
    assert confirmed > 20  # the cases confirm some tracks, not only refuse all


def test_the_prediction_gate_of_re_acquisition_grows_with_the_time_lost_and_is_bounded() -> None:
    """A track lost at (0, 0) walking at 1 m/s along x: a tentative track born t s later near (t, 0) resumes it
    within radius_m + predicted_growth_mps·t (0.5 + 0.5 t), at most predicted_max_m (2 m); gated by the last
    cluster alone (predicted off) only within radius_m of (0, 0)."""
    cfg = ManagementParams().model_copy(update={"reacquire": ManagementParams().reacquire.model_copy(
        update={"predicted": True})})
    lost = management.LostTracks(np.array([7]), np.zeros((1, 2)), np.zeros(1), np.zeros((1, 2)),
                                 np.zeros((1, 2)), np.array([[1.0, 0.0]]))

    def near(born_at: tuple[float, float], t: float, predicted: bool = True) -> int:
        table = _table([born_at], [False], [0])
        table.birth_stamp = np.array([t])
        return int(management.lost_track_nearby(table, lost, t, cfg, predicted)[0])

    assert near((2.0, 0.9), 2.0) == 0  # 0.9 m off the prediction, gate 1.5 m
    assert near((2.0, 1.6), 2.0) == -1  # 1.6 m off: outside
    assert near((4.0, 1.9), 4.0) == 0 and near((4.0, 2.1), 4.0) == -1  # gate 2.5 m bounded to 2 m
    assert near((2.0, 0.0), 2.0, predicted=False) == -1 and near((0.3, 0.0), 2.0, predicted=False) == 0


def test_off_structure_with_nothing_marked_equals_the_masked_lookup() -> None:
    """``off_structure``'s return for a frame with no cluster marked (all True) is the lookup's own answer,
    on random cluster indices (in range, −1 for no cluster, beyond the frame's clusters) and random marks."""
    rng = np.random.default_rng(8)

    def lookup(cluster: np.ndarray, on: np.ndarray) -> np.ndarray:  # the straightforward form
        out = np.ones(cluster.size, bool)
        inside = (cluster >= 0) & (cluster < on.size)
        out[inside] = ~on[cluster[inside]]
        return out

    marked_frames = 0
    for _ in range(400):
        m = int(rng.integers(0, 12))
        on = rng.random(m) < rng.choice([0.0, 0.2, 0.7])
        cluster = rng.integers(-1, m + 3, int(rng.integers(0, 25)))
        got = management.off_structure(cluster, on)
        assert got.dtype == bool and np.array_equal(got, lookup(cluster, on))
        marked_frames += int(on.any())
    assert 50 < marked_frames < 350


def test_verified_tracked_kind_of_resumed_tracks_is_the_isin_answer() -> None:
    """``TrackerStage.tracked`` takes which held tracks resumed a lost one from its set of ids (a Python
    membership test), as ``np.isin`` says: kinds of random resumed sets (with ids no longer held) on the
    bench's 10 targets in clutter."""
    from common import schema
    from services.tracker import bench_support
    from services.tracker.pipeline import TrackerStage

    # proof by travel out of reach: whether a track resumed decides its kind
    stage = TrackerStage(bench_support.tracker_params().with_overrides(
        {"tracker.management.reacquire.min_travel_m": 1000.0}))
    for m in bench_support.clusters_messages(bench_support.make_scene(10, 120, 0)):
        stage.on_clusters(m)
    table, mc = stage.tracks, stage.config.management
    xbar = imm.combine(table.x, table.P, table.mu)[0]
    rng = np.random.default_rng(4)
    proved_by_travel = management.travelled(table) >= mc.reacquire.min_travel_m
    decided_by_resumed = 0
    for _ in range(30):
        resumed = set(rng.choice(table.ids, int(rng.integers(0, table.count + 1)), replace=False).tolist())
        stage._resumed = resumed | {int(table.ids.max()) + 7}  # one id that is no longer held
        _, kind, _ = stage.tracked(xbar, float(120 / bench_support.RATE_HZ))
        proved = proved_by_travel | np.isin(table.ids, list(resumed))
        expected = np.where(table.confirmed, np.where(proved, schema.TRACK_PROVED, schema.TRACK_CONFIRMED), -99)
        held = kind[:table.count]
        assert np.array_equal(np.where(table.confirmed, held, -99), expected)
        assert stage._resumed == resumed
        decided_by_resumed += int((table.confirmed & ~proved_by_travel & np.isin(table.ids, list(resumed))).sum())
    assert table.confirmed.sum() >= 5 and decided_by_resumed > 10


def test_select_by_a_mask_takes_the_rows_boolean_indexing_takes() -> None:
    """``TrackTable.select`` turns a mask into row indices once: every array of the table is the array
    indexed by the mask (values, dtype, shape), for random masks (none, all, some) on the bench's tracks."""
    import dataclasses

    from services.tracker import bench_support
    from services.tracker.pipeline import TrackerStage

    stage = TrackerStage(bench_support.tracker_params())
    for m in bench_support.clusters_messages(bench_support.make_scene(10, 60, 1)):
        stage.on_clusters(m)
    table = stage.tracks
    rng = np.random.default_rng(5)
    for fraction in (0.0, 1.0, 0.3, 0.5, 0.8):
        keep = rng.random(table.count) < fraction
        got = table.select(keep)
        for f in dataclasses.fields(table):
            want = getattr(table, f.name)[keep]
            have = getattr(got, f.name)
            assert have.dtype == want.dtype and have.shape == want.shape and np.array_equal(have, want, equal_nan=True)
    assert table.count >= 10


def _tentative(z: np.ndarray) -> management.TrackTable:
    """Tentative tracks born at z (T, 2), T ≥ 0."""
    T = z.shape[0]
    return management.new_tracks(z.reshape(T, 2), 1, 0.0, np.array([0.5, 0.5]), 0.06, np.zeros(T, np.int64),
                                 np.full(T, UNFAMILIAR, np.int8), ManagementParams())


def _lost_track_nearby_axis_by_axis(table: management.TrackTable, lost: management.LostTracks, stamp: float,
                                    cfg: ManagementParams, predicted: bool | None = None) -> np.ndarray:
    """The straightforward form of ``lost_track_nearby``: each axis apart, the fresh mask last."""
    out = np.full(table.count, -1, np.int64)
    rc = cfg.reacquire
    fresh = lost.stamp >= stamp - rc.within_s
    if rc.within_s <= 0.0 or table.count == 0 or not fresh.any():
        return out
    d = np.hypot(table.birth[:, None, 0] - lost.xy[None, :, 0], table.birth[:, None, 1] - lost.xy[None, :, 1])
    d = np.where(d <= rc.radius_m, d / max(rc.radius_m, 1e-9), np.inf)
    if rc.predicted if predicted is None else predicted:
        dt = table.birth_stamp[:, None] - lost.stamp[None, :]
        px = lost.pos[None, :, 0] + lost.vel[None, :, 0] * dt
        py = lost.pos[None, :, 1] + lost.vel[None, :, 1] * dt
        gate = np.minimum(rc.radius_m + rc.predicted_growth_mps * np.abs(dt), rc.predicted_max_m)
        dp = np.hypot(table.birth[:, None, 0] - px, table.birth[:, None, 1] - py)
        d = np.minimum(d, np.where(dp <= gate, dp / np.maximum(gate, 1e-9), np.inf))
    d = np.where(fresh[None, :], d, np.inf)
    near = np.isfinite(d).any(axis=1)
    out[near] = d[near].argmin(axis=1)
    return out


def test_lost_track_nearby_equals_the_axis_by_axis_form() -> None:
    """``lost_track_nearby`` on (T, L, 2) differences, with the fresh mask in its gate, gives the index the
    axis-by-axis form gives, on random tables and lost tracks (stale ones, ties of two lost tracks at one
    place, births on a gate's edge, none or every one near), with and without the predicted gate."""
    base = ManagementParams()
    rng = np.random.default_rng(21)
    found = {False: 0, True: 0}
    for k in range(400):
        predicted = bool(k % 2)
        cfg = base.model_copy(update={"reacquire": base.reacquire.model_copy(update={"predicted": predicted})})
        T, L = int(rng.integers(0, 9)), int(rng.integers(0, 7))
        spread = float(rng.choice([0.3, 1.0, 4.0]))
        table = _tentative(rng.normal(0.0, spread, (T, 2)))
        table.birth_stamp = rng.uniform(0.0, 10.0, T)
        xy = rng.normal(0.0, spread, (L, 2))
        if L >= 2:
            xy[1] = xy[0]  # a tie: the first of the two is the nearest
        if T and L:
            xy[-1] = table.birth[0] + np.array([cfg.reacquire.radius_m, 0.0])  # on the gate's edge
        lost = management.LostTracks(np.arange(L), xy, rng.uniform(0.0, 10.0, L), np.zeros((L, 2)),
                                     xy + rng.normal(0.0, 0.2, (L, 2)), rng.normal(0.0, 1.0, (L, 2)))
        stamp = float(rng.uniform(5.0, 16.0))
        got = management.lost_track_nearby(table, lost, stamp, cfg)
        want = _lost_track_nearby_axis_by_axis(table, lost, stamp, cfg)
        assert got.dtype == np.int64 and np.array_equal(got, want)
        for p in (False, True):
            assert np.array_equal(management.lost_track_nearby(table, lost, stamp, cfg, p),
                                  _lost_track_nearby_axis_by_axis(table, lost, stamp, cfg, p))
        found[predicted] += int((want >= 0).sum())
    assert found[False] > 100 and found[True] > 100


def test_travelled_equals_the_axis_by_axis_distance() -> None:
    """``travelled`` from one subtraction of the (T, 2) positions is √ of each axis's difference, bit for bit."""
    rng = np.random.default_rng(22)
    for _ in range(50):
        T = int(rng.integers(0, 30))
        table = _tentative(rng.normal(0.0, 5.0, (T, 2)))
        table.last_z = table.birth + rng.normal(0.0, rng.choice([1e-6, 0.1, 3.0]), (T, 2))
        want = np.hypot(table.last_z[:, 0] - table.birth[:, 0], table.last_z[:, 1] - table.birth[:, 1])
        got = management.travelled(table)
        assert got.shape == (T,) and np.array_equal(got, want)


def test_select_by_take_equals_indexing_every_array() -> None:
    """TrackTable.select gathers the rows of its arrays of several dimensions by take: against indexing every
    array with the same rows (a boolean mask and an integer list, repeated and reordered rows too), each array
    bit for bit with its dtype and shape, on random tables."""
    import dataclasses

    rng = np.random.default_rng(23)
    N = 8
    for _ in range(100):
        T = int(rng.integers(0, 15))
        t = management.TrackTable(
            np.arange(T) + 3, rng.normal(size=(T, 2, 5)), rng.normal(size=(T, 2, 5, 5)), rng.random((T, 2)),
            rng.random(T) < 0.5, rng.random((T, N)) < 0.5, rng.integers(-2, 10, (T, N)),
            rng.integers(-2, 8, (T, N)).astype(np.int8), rng.integers(0, 5, T), rng.normal(size=(T, 2)),
            rng.random(T), rng.normal(size=(T, 2)), rng.random((T, 2)), rng.random(T), rng.random((T, N)),
            rng.random(T), rng.random(T), rng.random((T, N)) < 0.3)
        rows = rng.integers(0, T, int(rng.integers(0, 2 * T + 1))) if T else np.zeros(0, np.int64)
        for keep in (rng.random(T) < 0.6, rows):
            got = t.select(keep)
            for f in dataclasses.fields(t):
                want = getattr(t, f.name)[keep]
                have = getattr(got, f.name)
                assert have.dtype == want.dtype and have.shape == want.shape, f.name
                assert have.tobytes() == want.tobytes(), f.name
