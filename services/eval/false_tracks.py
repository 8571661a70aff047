"""What each confirmed false track was (issue 20): a diagnostic, not part of the pipeline.

``python -m services.eval.false_tracks SOURCE [--gate G] [--frames N] [--set K=V ...] [--preset P] [--json OUT]``

It runs the in-process chain on SOURCE (and, where the source knows the true laser pose, the true-motion
background stage of moving_causes.py beside it) and describes every confirmed track that never matched a
labelled target (CLEAR-MOT of scoring.py; a source without labels: every confirmed track) by:

- **where it sat**, on the raw scan around its birth cluster's beams (``SITES``, the first that applies):
  ``into_range`` (most of its moving beams had a no return as background: glass, a surface coming into
  range), ``thin`` (at most ``THIN_M`` wide with both neighbours ``EDGE_M`` farther: a furniture or table
  leg, a post), ``occluding_edge`` (one neighbour ``EDGE_M`` farther: a wall end, a door frame, the near
  side of a depth edge), ``revealed_edge`` (one neighbour ``EDGE_M`` nearer: structure beside an occluder),
  ``grazing`` (the surface within ``GRAZING_DEG`` of tangent), ``surface`` (the open face of a wall);
- **the robot**: its turn and travel from the track's birth to its confirmation (estimated poses), and
  ``turning`` when it turned faster than ``TURNING_DEG_S`` on average over that window;
- **the pose error at its birth**: the apparent displacement that the error of the estimated motion alone
  gives a static point at the track's birth position between birth and confirmation, against the true
  poses (``pose_error_m``) and against odometry alone (``odom_disagreement_m``: what a robot without truth
  can measure), with the displacement the track made (``travelled_m``) and the σ the tracker's pose model
  gives it (``model_sigma_m``, management.apparent_motion_sigma);
- **the causes of its moving beams** over that window (moving_causes.beam_causes).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.config import add_params_arguments, load_params
from common.geometry import inverse, relative, transform_points
from services.eval.moving_causes import CAUSES, EDGE_M, GRAZING_DEG, beam_causes, incidence_deg, open_diagnostic
from services.eval.scoring import RunLog, ScoringConfig, clear_mot

F64 = NDArray[np.float64]

SITES = ("into_range", "thin", "occluding_edge", "revealed_edge", "grazing", "surface")
THIN_M = 0.15
NEIGHBOURS = 3  # beams looked at beside a cluster's span
TURNING_DEG_S = 10.0
NEAR_CLUSTER_M = 0.5  # a track's cluster: the nearest centre of gravity within this


@dataclass
class FrameRecord:
    stamp: float
    pose: F64
    true_pose: F64 | None
    odom: F64 | None
    pose_sigma: F64
    icp_used: bool
    clean: F64  # ranges, NaN for no return
    bearings: F64
    cog: F64
    span: NDArray[np.int32]
    causes: NDArray[np.int8]
    track_ids: NDArray[np.int64]
    track_xy: F64
    confirmed: NDArray[np.bool_]


@dataclass
class TrackLife:
    birth: int
    confirm: int = -1
    frames: list[int] = field(default_factory=list)


def site_of(clean: F64, bearings: F64, span: tuple[int, int], causes: NDArray[np.int8]) -> str:
    """Where a cluster of beams ``span`` (first, last) sits on its raw scan (module docstring)."""
    a, b = span
    n = clean.size
    inside = clean[a:b + 1]
    rc = float(np.nanmedian(inside)) if np.isfinite(inside).any() else math.nan
    own = causes[a:b + 1]
    own = own[own >= 0]
    if own.size and np.mean(own == CAUSES.index("into_range")) > 0.5:
        return "into_range"

    def side(idx: range) -> float:
        vals = [clean[i] if np.isfinite(clean[i]) else 1e3 for i in idx if 0 <= i < n]
        return float(np.median(vals) - rc) if vals else 0.0  # > 0: farther

    left, right = side(range(a - NEIGHBOURS, a)), side(range(b + 1, b + 1 + NEIGHBOURS))
    pts = np.stack([inside * np.cos(bearings[a:b + 1]), inside * np.sin(bearings[a:b + 1])], axis=-1)
    pts = pts[np.isfinite(pts).all(axis=1)]
    width = float(np.hypot(*(pts[-1] - pts[0]))) if len(pts) > 1 else 0.0
    if width <= THIN_M and left >= EDGE_M and right >= EDGE_M:
        return "thin"
    if left >= EDGE_M or right >= EDGE_M:
        return "occluding_edge"
    if left <= -EDGE_M or right <= -EDGE_M:
        return "revealed_edge"
    inc = incidence_deg(clean, bearings)[a:b + 1]
    if np.isfinite(inc).any() and float(np.nanmedian(inc)) >= GRAZING_DEG:
        return "grazing"
    return "surface"


def apparent_displacement(p: F64, est_b: F64, est_c: F64, ref_b: F64, ref_c: F64) -> float:
    """How far a static point seen at ``p`` (estimated world frame) at frame b seems to move by frame c
    when the laser's poses are ``est_*`` and the reference (true, or odometry) motion is ``ref_b → ref_c``."""
    local_b = transform_points(inverse(est_b), p[None, :])  # in laser b
    ref_motion = relative(ref_b, ref_c)
    local_c = transform_points(inverse(ref_motion), local_b)  # the same point in laser c, by the reference
    seen_c = transform_points(est_c, local_c)  # where the estimated pose puts it
    return float(np.hypot(*(seen_c[0] - p)))


def diagnose(source: str, *, gate: float = 0.5, frames: int | None = None, preset: str | None = None,
             sets: tuple[str, ...] = ()) -> dict[str, Any]:
    """Run SOURCE and describe its confirmed false tracks (module docstring)."""
    src, params, chain, oracle = open_diagnostic(source, frames=frames, preset=preset, sets=sets)
    has_truth = oracle is not None
    log = RunLog(funnel_gate_m=gate)
    recs: list[FrameRecord] = []
    lives: dict[int, TrackLife] = {}
    for f in src.frames:
        truth_moving = None if oracle is None else oracle.see(f)
        out = chain.step(f.scan, f.odom)
        if out is None:
            continue
        if oracle is not None:
            oracle.on_verified(out.verified)
        log.add(f.frame, f.stamp, tracks=out.tracks, moving=out.moving, clusters=out.clusters,
                verified=out.verified, targets=f.targets, true_pose=f.true_pose, beam_hit=f.beam_hit)
        mv = np.asarray(out.moving.moving, bool)
        ranges = np.asarray(f.scan.ranges, float)
        cand = np.ones(mv.size, bool) if f.beam_hit is None else np.asarray(f.beam_hit) == 0
        tm = None if truth_moving is None else np.asarray(truth_moving.moving, bool)
        causes = beam_causes(chain.background, mv, ranges, cand, tm)
        bg = chain.background
        ok = (ranges > 0) & (ranges < bg.max_range_m) & np.isfinite(ranges)
        bearings = np.asarray(f.scan.angle_min + f.scan.angle_increment * np.arange(mv.size), dtype=np.float64)
        st = np.asarray(out.tracks.state, float).reshape(-1, 5)
        odom = bg._last_odom
        ps = out.moving.pose_sigma
        k = len(recs)
        recs.append(FrameRecord(
            f.stamp, np.asarray(out.moving.pose, float), None if f.true_pose is None else np.asarray(f.true_pose),
            None if odom is None else np.asarray(odom, float).copy(),
            np.zeros(2) if ps is None else np.asarray(ps, float), bool(out.moving.icp_used),
            np.where(ok, ranges, np.nan), bearings, np.asarray(out.clusters.cog, float).reshape(-1, 2),
            np.asarray(out.clusters.beam_span, np.int32).reshape(-1, 2), causes,
            np.asarray(out.tracks.ids, np.int64), st[:, [0, 2]], np.asarray(out.tracks.confirmed, bool)))
        for tid, c in zip(out.tracks.ids, out.tracks.confirmed, strict=True):
            life = lives.setdefault(int(tid), TrackLife(birth=k))
            life.frames.append(k)
            if c and life.confirm < 0:
                life.confirm = k
    cfg = ScoringConfig(gate_m=gate)
    labelled = bool(log.truth)
    if labelled:
        mot = clear_mot(log.tracks, log.truth, cfg.gate_m)
        matched = {h for _, _, h in mot.matches}
        false_ids = [t for t in mot.confirmed_ids if t not in matched]
    else:
        false_ids = sorted(t for t, life in lives.items() if life.confirm >= 0)
    rows = [describe(tid, lives[tid], recs, params) for tid in false_ids if lives.get(tid) and lives[tid].confirm >= 0]
    return {"source": source, "labelled": labelled, "truth_pose": has_truth, "scans": len(recs),
            "duration_s": recs[-1].stamp - recs[0].stamp if len(recs) > 1 else 0.0,
            "confirmed": sum(1 for life in lives.values() if life.confirm >= 0), "false": len(rows),
            "summary": summarise(rows), "tracks": rows}


def _cluster_near(rec: FrameRecord, xy: F64) -> int:
    if not len(rec.cog):
        return -1
    d = np.hypot(rec.cog[:, 0] - xy[0], rec.cog[:, 1] - xy[1])
    j = int(np.argmin(d))
    return j if d[j] <= NEAR_CLUSTER_M else -1


def describe(tid: int, life: TrackLife, recs: list[FrameRecord], params: Any) -> dict[str, Any]:
    """One confirmed false track (module docstring)."""
    b, c = life.birth, life.confirm
    rb, rc = recs[b], recs[c]
    xy_b = rb.track_xy[int(np.flatnonzero(rb.track_ids == tid)[0])]
    xy_c = rc.track_xy[int(np.flatnonzero(rc.track_ids == tid)[0])]
    j = _cluster_near(rb, xy_b)
    site = "no_cluster" if j < 0 else site_of(rb.clean, rb.bearings, (int(rb.span[j, 0]), int(rb.span[j, 1])),
                                              rb.causes)
    dt = max(rc.stamp - rb.stamp, 1e-9)
    turn = math.degrees(abs(float(np.unwrap([recs[k].pose[2] for k in range(b, c + 1)])[-1] - rb.pose[2])))
    travel = float(np.hypot(*(rc.pose[:2] - rb.pose[:2])))
    cause_count: Counter[str] = Counter()
    for k in range(b, c + 1):
        rk = recs[k]
        if tid not in rk.track_ids:
            continue
        jj = _cluster_near(rk, rk.track_xy[int(np.flatnonzero(rk.track_ids == tid)[0])])
        if jj < 0:
            continue
        cc = rk.causes[int(rk.span[jj, 0]):int(rk.span[jj, 1]) + 1]
        cause_count.update(CAUSES[int(x)] for x in cc[cc >= 0])
    var = np.sum([recs[k].pose_sigma ** 2 for k in range(b + 1, c + 1)], axis=0) if c > b else np.zeros(2)
    r = float(np.hypot(*(xy_b - rb.pose[:2])))
    row: dict[str, Any] = {
        "id": tid, "birth_s": rb.stamp - recs[0].stamp, "age_at_confirm_s": dt, "site": site,
        "range_m": r, "robot_turn_deg": turn, "robot_turn_deg_s": turn / dt, "robot_travel_m": travel,
        "turning": turn / dt >= TURNING_DEG_S, "travelled_m": float(np.hypot(*(xy_c - xy_b))),
        "model_sigma_m": float(math.sqrt(var[0] + r * r * var[1])),
        "icp_fraction": float(np.mean([recs[k].icp_used for k in range(b, c + 1)])),
        "causes": dict(cause_count), "main_cause": cause_count.most_common(1)[0][0] if cause_count else "none",
        "confirmed_frames": sum(1 for k in life.frames if recs[k].confirmed[recs[k].track_ids == tid].any()),
    }
    if rb.true_pose is not None and rc.true_pose is not None:
        row["pose_error_m"] = apparent_displacement(xy_b, rb.pose, rc.pose, rb.true_pose, rc.true_pose)
    if rb.odom is not None and rc.odom is not None:
        row["odom_disagreement_m"] = apparent_displacement(xy_b, rb.pose, rc.pose, rb.odom, rc.odom)
    return row


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The breakdown: counts by site, by main cause of the moving beams, turning or not, and the pose error
    against the displacement the track made."""
    out: dict[str, Any] = {"by_site": dict(Counter(r["site"] for r in rows)),
                           "by_main_cause": dict(Counter(r["main_cause"] for r in rows)),
                           "turning": sum(r["turning"] for r in rows)}
    for key in ("pose_error_m", "odom_disagreement_m"):
        v = [r for r in rows if key in r]
        if v:
            out[key] = {"median": float(np.median([r[key] for r in v])),
                        "explains_half": sum(r[key] >= 0.5 * r["travelled_m"] for r in v), "n": len(v)}
    for key in ("travelled_m", "model_sigma_m", "range_m", "robot_turn_deg_s", "age_at_confirm_s"):
        if rows:
            out[key + "_median"] = float(np.median([r[key] for r in rows]))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.eval.false_tracks", description=__doc__.split("\n")[0])
    ap.add_argument("source")
    ap.add_argument("--gate", type=float, default=0.5)
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--json", default=None, help="write the result here too")
    add_params_arguments(ap)
    a = ap.parse_args(argv)
    sets = tuple(a.set_params or ())
    load_params(preset=a.preset, sets=sets)
    res = diagnose(a.source, gate=a.gate, frames=a.frames, preset=a.preset, sets=sets)
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(res, fh, indent=1)
    print(json.dumps({k: v for k, v in res.items() if k != "tracks"}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
