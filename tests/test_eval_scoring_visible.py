"""Scoring that means what it says (issue 19 §4): don't-care tracks (targets not seen in the last second, the
recording's own "unknown" people), false tracks per minute, and static tracks per minute on a real recording
from a moving robot; and the keys `artrack eval` writes for an augmented scenario."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from common.geometry import inverse, transform_points
from services.eval.scoring import (
    FrameTargets,
    FrameTracks,
    RunLog,
    ScoringConfig,
    clear_mot,
    dont_care_hypotheses,
    static_tracks,
)
from services.eval.sources import open_source
from tests.conftest import ROOT, artrack_cmd, need_data


def _tracks(frame: int, rows: list[tuple[int, float, float]], stamp: float | None = None) -> FrameTracks:
    xy = np.array([[r[1], r[2]] for r in rows], float).reshape(-1, 2)
    return FrameTracks(frame, frame * 0.1 if stamp is None else stamp, np.array([r[0] for r in rows], np.int64),
                       xy, np.zeros_like(xy), np.zeros(len(rows), np.int64), np.ones(len(rows), bool))


def _targets(frame: int, rows: list[tuple[int, str, float, float]]) -> FrameTargets:
    return FrameTargets(frame, frame * 0.1, np.array([r[0] for r in rows], np.int64), [r[1] for r in rows],
                        np.array([[r[2], r[3]] for r in rows], float).reshape(-1, 2))


# --------------------------------------------------------------------------- don't care


def test_dont_care_rule_by_hand() -> None:
    targets = np.array([[0.0, 0.0], [2.0, 0.0], [2.3, 0.0]])
    counting = np.array([True, False, True])
    tracks = np.array([[0.1, 0.0],  # on the counting target 0
                       [1.9, 0.0],  # assigned to the don't-care target 1
                       [2.35, 0.0],  # assigned to the counting target 2 although within the gate of 1
                       [1.8, 0.1],  # assigned to none, within the gate of the don't-care target: don't care
                       [5.0, 0.0]])  # near nothing: a false positive
    np.testing.assert_array_equal(dont_care_hypotheses(targets, counting, tracks, 0.5),
                                  [False, True, False, True, False])
    assert not dont_care_hypotheses(targets, np.ones(3, bool), tracks, 0.5).any()


def test_tracks_on_unknown_people_are_neither_hits_nor_false_positives() -> None:
    truth = [_targets(k, [(1, "person", 1.0, 0.0), (100001, "unknown", 3.0, 0.0)]) for k in range(4)]
    tracks = {k: _tracks(k, [(7, 1.05, 0.0), (8, 3.1, 0.0), (9, 6.0, 0.0)]) for k in range(4)}
    mot = clear_mot(tracks, truth, 0.5)
    assert mot.counts["objects"] == 4 and mot.counts["matches"] == 4
    assert mot.counts["false_positives"] == 4  # track 9 only; track 8 sits on the unknown person
    assert mot.mota == pytest.approx(0.0) and mot.false_tracks == 1
    assert mot.target_ids == [1]  # an unknown person is not a target to find


def _msgs(rows: list[tuple[int, float, float]]) -> dict[str, object]:
    st = np.array([[x, 0.0, y, 0.0, 0.0] for _, x, y in rows]).reshape(-1, 5)
    tracks = SimpleNamespace(state=st, pose=np.zeros(3), ids=np.array([r[0] for r in rows]),
                             category=np.zeros(len(rows), int), confirmed=np.ones(len(rows), bool), rms=0.1,
                             nis=2.0, nis_lower=1.0, nis_upper=3.0)
    return {"tracks": tracks}


def test_mota_visible_counts_a_target_for_a_second_after_a_beam_hit_it() -> None:
    """Target 1 is hit by a beam in frames 0–4 only (0.125 s apart), then hidden; a confirmed track follows it
    all along. Frames 5–12 are within 1 s of the last hit (frame 4, 0.5 s): counted; frames 13–29 are not:
    the track on it is then don't care, not a false positive. Target 2 is never hit: never counted."""
    log = RunLog()
    for k in range(30):
        hit = np.array([0, 1, 1, 0]) if k < 5 else np.array([0, 0, 0, 0])
        log.add(k, k * 0.125, **_msgs([(5, 1.0 + 0.01 * k, 0.0), (6, 4.0, 0.0)]),
                targets=_targets(k, [(1, "person", 1.0 + 0.01 * k, 0.0), (2, "person", 4.0, 0.0)]),
                true_pose=np.zeros(3), beam_hit=hit)
    m = log.metrics(ScoringConfig(), scenario=True)
    assert m["mot_counts_visible"]["objects"] == 13  # frames 0–12: last hit at 0.5 s, counted until 1.5 s
    assert m["mot_counts_visible"]["false_positives"] == 0 and m["mota_visible"] == pytest.approx(1.0)
    assert m["mot_counts"]["objects"] == 60 and m["mota"] == pytest.approx(1.0)  # all targets, all tracked


def test_false_tracks_per_minute() -> None:
    """A minute at 10 Hz: a track on the target, one on an unknown person, and three false ones (one of
    them the whole time, two for a few frames each): 3 a minute."""
    log = RunLog()
    for k in range(600):
        rows = [(1, 2.0, 0.0), (2, 5.0, 5.0)]
        if k < 10:
            rows.append((3, -4.0, 0.0))
        if 300 <= k < 320:
            rows.append((4, 0.0, -6.0))
        rows.append((5, 9.0, 9.0))
        log.add(k, k * 0.1, **_msgs(rows), targets=_targets(k, [(1, "person", 2.0, 0.0),
                                                                 (100001, "unknown", 5.0, 5.2)]),
                true_pose=np.zeros(3), beam_hit=np.array([1]))
    m = log.metrics(ScoringConfig(), scenario=True, rate_hz=10.0)
    assert m["duration_s"] == pytest.approx(60.0)
    assert m["false_tracks"] == 3 and m["false_tracks_per_min"] == pytest.approx(3.0)
    assert m["tracks_confirmed"] == 5


# --------------------------------------------------------------------------- static tracks (no labels)


def test_static_tracks_on_a_moving_recording(tmp_path: Path) -> None:
    """On leigh_negative_2 (a robot driving, no odometry): a track sitting on a wall, in the laser frame of
    each scan as the pipeline would report it, is a static track; a track on an injected walking person is
    not. Positions go through the offline poses of the plain recording (the same as the augmented one's)."""
    rec_path = need_data("leigh_negative_2_left_scan.npz")
    scenario = tmp_path / "walk.toml"
    scenario.write_text(f'duration_s = 6.0\n[world]\nrecording = "{rec_path}"\n[[targets]]\n'
                        "waypoints = [[1.2, 0.8], [4.0, 0.3]]\nspeed_mps = 1.0\n")
    aug = open_source(str(scenario), robot="t")
    rec = open_source(str(rec_path), robot="t", max_frames=aug.n_frames)
    world = rec.static_world
    assert world is not None and world.poses is not None
    poses = np.array([world.poses[f.frame] for f in rec.frames])
    assert np.ptp(poses[:, 1]) > 1.0  # the robot drives about 2 m
    np.testing.assert_allclose(poses, np.array([f.true_pose for f in aug.frames]))  # one registration
    grid = world.grid
    iy, ix = np.nonzero(grid.occupied)
    centres = np.column_stack([grid.origin[0] + (ix + 0.5) * grid.resolution,
                               grid.origin[1] + (iy + 0.5) * grid.resolution])
    wall = centres[np.argmin(np.hypot(*(centres - [2.0, -2.0]).T))]  # the shelf south-east of the start
    tracks = {}
    for f, a in zip(rec.frames, aug.frames, strict=True):
        to_laser = inverse(world.poses[f.frame])
        person = a.targets.xy[a.targets.ids == 1]
        rows = np.concatenate([transform_points(to_laser, wall[None, :] + [0.05, 0.0]),
                               transform_points(to_laser, person)])
        tracks[f.frame] = FrameTracks(f.frame, f.stamp, np.array([1, 2]), rows, np.zeros((2, 2)),
                                      np.zeros(2, np.int64), np.ones(2, bool))
    laser = np.array([t.xy[0] for t in tracks.values()])
    assert np.ptp(laser, axis=0).max() > 1.0  # in the laser frame the wall track moves with the robot
    counts = static_tracks(tracks, world)
    assert counts == {"near_static": 1, "short_motion": 1, "union": 1, "confirmed": 2}  # the wall, not the person
    alone = {f: FrameTracks(t.frame, t.stamp, t.ids[1:], t.xy[1:], t.v[1:], t.category[1:], t.confirmed[1:])
             for f, t in tracks.items()}
    assert static_tracks(alone, world)["union"] == 0


# --------------------------------------------------------------------------- artrack eval on an augmented scenario


def test_eval_writes_the_scores_of_an_augmented_scenario(tmp_path: Path) -> None:
    need_data("corridor_2008_robotlaser1.npz")
    out = tmp_path / "ev"
    r = subprocess.run(artrack_cmd("eval", "augment_corridor_keep", "--out", str(out), "--max-frames", "60",
                                   "--no-figures"), cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["source_kind"] == "augment" and m["frames"] == 60
    for key in ("mota", "mota_visible", "false_tracks_per_min", "static_tracks_per_min", "static_false_moving_rate",
                "mot_counts", "mot_counts_visible", "time_to_track_s"):
        assert key in m, key
    assert set(m["static_tracks"]) == {"near_static", "short_motion", "union", "confirmed"}
    assert 0.0 <= m["static_false_moving_rate"] < 1.0
    truth = [json.loads(line) for line in (out / "truth.jsonl").read_text().splitlines()]
    assert len(truth) == 60
    kinds = {t["kind"] for line in truth for t in line["targets"]}
    assert kinds == {"person", "unknown"}  # the robot and the disc start later; the corridor's own people
    assert set(m["time_to_track_s"]) <= {"1", "2"}  # unknown people are not targets to track
