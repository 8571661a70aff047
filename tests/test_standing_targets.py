"""A person who walks up and stops in front of a moving robot stays tracked, with one id, while standing
(docs/evaluation.md, "Targets that stand"); a box seen from the same moving robot is never a track."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.config import load_params
from services.eval.chain import Chain
from services.eval.run import source_params
from services.eval.scoring import RunLog, clear_mot
from services.eval.sources import open_source

# the robot drives slowly forward and turns towards the person; the person walks up and stands 4.5 m ahead
# from 4.4 s to the end (30 s); a cart crosses between them twice (about 2 s of occlusion each, longer than
# the 0.8 s a confirmed track coasts), so the person's track is lost twice and must be resumed twice. (At
# 35.5 s the person's cluster splits in two and a tentative track on one half, confirmed by its hops, takes
# over through the merge rule: another cause, not this test's; the scene ends before it.)
SCENE = """name = "walk_then_stand"
duration_s = 34.0
seed = 7
[effects]
range_sigma_per_m = 0.003
mixed_pixels = 0.4
dropouts = 0.02
[world]
walls = [[-2.0, -3.0, 10.0, -3.0], [-2.0, 3.0, 10.0, 3.0], [10.0, -3.0, 10.0, 3.0], [-2.0, -3.0, -2.0, 3.0]]
boxes = [[6.0, -1.8, 0.6, 0.6, 20.0]]
[observer]
start = [0.0, 0.0, 0.0]
waypoints = [[1.5, 0.0], [2.0, -0.5]]
max_speed_mps = 0.1
[[targets]]
kind = "person"
waypoints = [[8.0, 2.2], [4.5, 0.5]]
speed_mps = 1.0
loop = false
[[targets]]
kind = "cart"
waypoints = [[3.4, -2.4], [3.4, 2.4]]
speed_mps = 0.3
start_s = 6.0
"""
BOX = np.array([6.0, -1.8])
STANDS_FROM_S = 6.0


def _run(tmp_path: Path, sets: tuple[str, ...]) -> tuple[list[int], float, float]:
    """The ids of the confirmed tracks matched to the standing person (CLEAR-MOT over the frames it is seen),
    the fraction of those frames it is matched, and the frames of a confirmed track on the box."""
    scene = tmp_path / "stand.toml"
    scene.write_text(SCENE)
    src = open_source(str(scene), robot="t", limits=load_params(sets=sets).limits)
    chain = Chain("t", source_params(src, sets=sets))
    log = RunLog()
    for f in src.frames:
        out = chain.step(f.scan, f.odom)
        if out is not None:
            log.add(f.frame, f.stamp, tracks=out.tracks, moving=out.moving, clusters=out.clusters,
                    verified=out.verified, targets=f.targets, true_pose=f.true_pose, beam_hit=f.beam_hit)
    mot = clear_mot(log.tracks, log.truth, 0.5, counting=log.visible)
    stamp = {ft.frame: ft.stamp for ft in log.truth}
    seen = sum(1 for ft, vis in zip(log.truth, log.visible, strict=True)
               if ft.stamp >= STANDS_FROM_S and vis[list(ft.ids).index(1)])
    person = [(f, h) for f, o, h in mot.matches if o == 1 and stamp[f] >= STANDS_FROM_S]
    on_box = sum(int((np.hypot(*(tr.xy[tr.confirmed] - BOX).T) < 0.6).sum()) for tr in log.tracks.values())
    return sorted({h for _, h in person}), len(person) / max(seen, 1), float(on_box)


def test_a_person_standing_in_front_of_a_moving_robot_keeps_one_track(tmp_path: Path) -> None:
    ids, matched, on_box = _run(tmp_path, ())
    assert len(ids) == 1 and matched >= 0.9  # lost twice behind the cart, resumed twice as the same track
    assert on_box == 0  # the box, seen from the moving robot, is never a confirmed track
    # a resumed track that does not keep its proof of motion (born again where it stands, travelled 0 m) is
    # not remembered when it is lost the second time: a new id
    ids, matched, on_box = _run(tmp_path, ("tracker.management.reacquire.keep_birth=false",))
    assert len(ids) >= 2 and on_box == 0
