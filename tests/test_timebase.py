"""The time base of the frame counts: tracker.management.timebase_hz (management.py, "Time base") and
background.timebase_hz (services/background/pipeline.py, at_scan_rate)."""

from __future__ import annotations

import numpy as np

from common import schema
from common.config import CONFIRM_RULES, Params
from services.tracker import management
from services.tracker.pipeline import TrackerStage


def _clusters(k: int, cog: np.ndarray, rate_hz: float) -> schema.Clusters:
    z = np.asarray(cog, dtype=float).reshape(-1, 2)
    q = z.shape[0]
    return schema.Clusters(
        robot="t", seq=k, stamp=k / rate_hz, scan_seq=k, pose=np.array([0.5, -0.2, 0.1]), points=z,
        offsets=np.arange(q + 1, dtype=np.int32), cog=z, features=np.zeros((q, 14)),
        category=np.full(q, -1, np.int32), dominant=np.zeros(q, bool),
        beam_span=np.tile(np.array([[100, 110]], np.int32), (q, 1)), votes=np.zeros(0))


def _walker(k: int, rate_hz: float, speed: float = 1.0) -> np.ndarray:
    return np.array([1.0 + speed * k / rate_hz, 0.3 * speed * k / rate_hz])  # 1.04 m/s at speed 1


def _timebase(hz: float, shorten: str = "none") -> Params:
    return Params().with_overrides({"tracker.management.timebase_hz": hz,
                                    "tracker.management.timebase_shorten": shorten})


def test_the_frame_counts_scale_with_the_scan_rate() -> None:
    base = _timebase(12.5).tracker.management
    fast = management.at_scan_rate(base, 25.0)
    for name in CONFIRM_RULES:  # every rule: 4 of 6 → 8 of 12 (the fleet's 3 of 4 → 6 of 8)
        r0, r = getattr(base.confirmation, name), getattr(fast.confirmation, name)
        assert (r.m, r.n) == (2 * r0.m, 2 * r0.n) and r.min_displacement_m == r0.min_displacement_m
    assert (fast.tentative_max_misses, fast.confirmed_max_misses, fast.standing_max_misses) == (6, 20, 20)
    assert fast.confirmation.window == 12
    # below the time base (mit-csail's 4.7 Hz) the counts stay as given, unless timebase_shorten says so
    assert management.at_scan_rate(base, 4.7) == base
    both = _timebase(12.5, "all").tracker.management
    slow = management.at_scan_rate(both, 4.7)  # 4 of 6 (1.3 s) → 2 of 2 (0.43 s), 10 misses (2.1 s) → 4 (0.85 s)
    assert (slow.confirmation.familiar.m, slow.confirmation.familiar.n) == (2, 2)
    assert (slow.tentative_max_misses, slow.confirmed_max_misses, slow.standing_max_misses) == (1, 4, 4)
    deletion = management.at_scan_rate(_timebase(12.5, "deletion").tracker.management, 4.7)
    assert deletion.confirmation == base.confirmation and deletion.confirmed_max_misses == 4
    assert deletion.tentative_max_misses == 1
    coast = management.at_scan_rate(_timebase(12.5, "confirmed").tracker.management, 4.7)
    assert coast.confirmation == base.confirmation and coast.tentative_max_misses == 3
    assert (coast.confirmed_max_misses, coast.standing_max_misses) == (4, 4)
    # at the time base, and without one, the counts as given
    assert management.at_scan_rate(base, 12.5) == base
    off = Params().tracker.management
    assert management.at_scan_rate(off, 25.0) is off
    assert management.at_scan_rate(base, float("nan")) is base


def test_a_window_keeps_its_newest_frames_when_it_changes_length() -> None:
    stage = TrackerStage()
    for k in range(5):
        stage.on_clusters(_clusters(k, _walker(k, 12.5), 12.5))
    t = stage.tracks
    longer = management.with_window(t, 9)
    assert longer.hits.shape == (1, 9) and (longer.hits[:, -6:] == t.hits).all() and not longer.hits[:, :3].any()
    assert np.isnan(longer.d2[:, :3]).all() and (longer.categories[:, :3] == management.NO_CLUSTER).all()
    shorter = management.with_window(t, 4)
    assert (shorter.hits == t.hits[:, -4:]).all() and np.array_equal(shorter.d2, t.d2[:, -4:], equal_nan=True)
    assert management.with_window(t, 6) is t


def _dropout_at(rate_hz: float, params: Params, unseen_s: float) -> tuple[list[int], list[int]]:
    """A target walks 1.6 s, is unseen for ``unseen_s`` and seen again where it walked to: the confirmed ids
    before and 0.8 s after."""
    stage = TrackerStage(params)
    walk, gap, after = round(1.6 * rate_hz), round(unseen_s * rate_hz), round(0.8 * rate_hz)
    for k in range(walk):
        tracks, _ = stage.on_clusters(_clusters(k, _walker(k, rate_hz), rate_hz))
    before = tracks.ids[tracks.confirmed].tolist()
    for k in range(walk, walk + gap):
        stage.on_clusters(_clusters(k, np.zeros((0, 2)), rate_hz))
    for k in range(walk + gap, walk + gap + after):
        tracks, _ = stage.on_clusters(_clusters(k, _walker(k, rate_hz), rate_hz))
    return before, tracks.ids[tracks.confirmed].tolist()


def test_a_fast_scanner_coasts_a_confirmed_track_as_long_in_seconds() -> None:
    # 0.6 s unseen at 25 Hz is 15 frames: deleted after 10 misses (0.4 s) in frames, a new track after
    assert _dropout_at(25.0, Params(), 0.6) == ([1], [2])
    # with the time base of 12.5 Hz the 10 misses are 0.8 s there too (20 frames): the same track goes on
    assert _dropout_at(25.0, _timebase(12.5), 0.6) == ([1], [1])
    # and at 12.5 Hz itself nothing changes: 0.6 s (8 frames) is held either way, 1.2 s (15) is not
    for params in (Params(), _timebase(12.5)):
        assert _dropout_at(12.5, params, 0.6) == ([1], [1])
        assert _dropout_at(12.5, params, 1.2)[1] != [1]


def _confirmed_after_s(rate_hz: float, params: Params, speed: float = 1.0) -> float:
    stage = TrackerStage(params)
    for k in range(40):
        tracks, _ = stage.on_clusters(_clusters(k, _walker(k, rate_hz, speed), rate_hz))
        if tracks.confirmed.any():
            return k / rate_hz
    return float("inf")


def test_a_slow_scanner_confirms_on_the_seconds_of_evidence_of_the_time_base() -> None:
    # at 4.7 Hz 4 hits of 6 take 0.64 s; scaled down (timebase_shorten "all") 2 of 2, and the 0.3 m of rule 3
    # (two steps of 0.22 m) decides: 0.43 s; by default the 4 hits are kept
    assert round(_confirmed_after_s(4.7, Params()), 2) == 0.64
    assert round(_confirmed_after_s(4.7, _timebase(12.5, "all")), 2) == 0.43
    assert round(_confirmed_after_s(4.7, _timebase(12.5)), 2) == 0.64
    # at 25 Hz 4 of 6 is 0.12 s of evidence: a runner (2.1 m/s) is confirmed once it made its 0.3 m, 0.16 s;
    # with the time base 8 of 12 (0.28 s), as 4 of 6 are at 12.5 Hz
    assert round(_confirmed_after_s(25.0, Params(), 2.0), 2) == 0.16
    assert round(_confirmed_after_s(25.0, _timebase(12.5), 2.0), 2) == 0.28
    assert _confirmed_after_s(12.5, Params()) == _confirmed_after_s(12.5, _timebase(12.5))


def _coasts_s(rate_hz: float, params: Params) -> float:
    """A target walks 3 s and vanishes: how long its confirmed track coasts before it is deleted."""
    stage = TrackerStage(params)
    walk = round(3.0 * rate_hz)
    for k in range(walk):
        tracks, _ = stage.on_clusters(_clusters(k, _walker(k, rate_hz), rate_hz))
    assert tracks.confirmed.tolist() == [True]
    for k in range(walk, walk + 40):
        tracks, _ = stage.on_clusters(_clusters(k, np.zeros((0, 2)), rate_hz))
        if not tracks.ids.size:
            return (k - walk + 1) / rate_hz
    return float("inf")


def test_a_slow_scanner_coasts_a_lost_target_as_long_in_seconds_with_timebase_shorten_confirmed() -> None:
    # at 4.7 Hz (mit-csail) 10 misses are 2.1 s of coasting, in which the prediction's gate grows over the
    # scene; with "confirmed" 4 misses, 0.85 s (0.8 s at 12.5 Hz), and the tentative rules stay as given
    assert round(_coasts_s(4.7, Params()), 2) == 2.13
    assert round(_coasts_s(4.7, _timebase(12.5, "confirmed")), 2) == 0.85
    assert round(_coasts_s(4.7, _timebase(12.5)), 2) == 2.13  # "none": the frames as given
    assert _coasts_s(12.5, Params()) == _coasts_s(12.5, _timebase(12.5, "confirmed")) == 0.8


def _absorbed_after_s(rate_hz: float, params: Params) -> float:
    """A person (a disc of 0.25 m) appears standing before the stationary scanner of the background tests
    and stays, never verified: how long its beams stay moving before eq. 6 absorbs them (s)."""
    from services.background.pipeline import BackgroundStage
    from tests.test_background_pipeline import PILLARS, cast, scan_msg

    stage = BackgroundStage(params.with_overrides({"background.registration.enabled": False}))
    pose, first = np.zeros(3), round(2.0 * rate_hz)
    for k in range(first + round(4.0 * rate_hz)):
        discs = PILLARS + ([(4.0, 0.0, 0.25)] if k >= first else [])
        m = stage.on_scan(scan_msg(k, cast(pose, discs), stamp=k / rate_hz))
        if k > first and np.count_nonzero(m.moving) <= 2:  # its edge beam may stay
            return (k - first) / rate_hz
    return float("inf")


def test_a_fast_scanner_absorbs_a_standing_target_as_late_in_seconds_with_the_background_time_base() -> None:
    from services.background.pipeline import at_scan_rate

    base = Params().with_overrides({"background.timebase_hz": 12.5}).background
    fast = at_scan_rate(base, 25.0)
    assert (fast.attenuation.w_init, fast.attenuation.w_max, fast.attenuation.w_no_return) == (20, 40, 4)
    assert fast.attenuation.w_min == 1 and fast.verified.freeze_hold_frames == 8
    assert at_scan_rate(base, 10.0) is base and at_scan_rate(Params().background, 25.0) is Params().background
    on = Params().with_overrides({"background.timebase_hz": 12.5})
    at_12 = _absorbed_after_s(12.5, Params())
    assert at_12 == _absorbed_after_s(12.5, on) == 1.52  # the wall behind it at w_max = 20: 19 frames
    # at 25 Hz in frames the weights run down in half the seconds; with the time base as at 12.5 Hz
    assert abs(_absorbed_after_s(25.0, Params()) - at_12 / 2) <= 0.08
    assert abs(_absorbed_after_s(25.0, on) - at_12) <= 0.08
