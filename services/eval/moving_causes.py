"""Where the false moving beams come from (issue 20): a diagnostic, not part of the pipeline.

``python -m services.eval.moving_causes SOURCE [--frames N] [--set K=V ...] [--preset P] [--json OUT]``

It runs the in-process chain (background → classifier → tracker, the verified feedback included) on SOURCE
and, where the source knows the true laser pose of each scan (generated and augmented scenarios: the
offline registration of the recording), a second background stage beside it that is fed the true
frame-to-frame motion instead of odometry + ICP (the same scans, the same verified targets). A beam of the
static world (``beam_hit == 0``) marked moving is a false moving beam; each is given one cause, the first
that applies:

- ``attached``: the same point in the laser frame (within ``ATTACHED_M``) was a return in most of the last
  ``MEMORY`` scans while the robot truly moved or turned: something that moves with the robot (its own body,
  a cable, a carried object);
- ``pose``: the true-motion stage does not mark it: an error of the frame-to-frame motion (odometry, ICP);
- ``completed``: moving only through the completion of a verified target's surface (surfaces.py);
- ``receding``: moving through the recession cue, not eq. 4;
- ``into_range``: the background of the bin was a no return (free to the range limit): a surface coming
  into range, or a dropout that had read as free;
- ``edge``: a neighbour within 2 beams is ``EDGE_M`` or more farther or nearer (a depth edge: structure
  revealed beside an occluding edge, the eq. 3 holes);
- ``grazing``: the surface at the beam is seen within ``GRAZING_DEG`` of tangent (range noise and the
  rebinning error grow with 1/cos of the incidence);
- ``marginal``: less than ``MARGINAL_M`` nearer than r* − δ − σ (range noise, flicker: vegetation);
- ``other``.

Without a true pose every moving beam counts (a recording's own people included) and the causes are the
same minus ``pose``. The registration error of each frame (the estimated Δ_k against the true one) is
summarised by where Δ_k came from (ICP, odometry alone, the constant-velocity guess).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from common import schema
from common.config import Params, add_params_arguments, load_params
from common.geometry import relative, wrap_angle
from services.background.attenuation import CASE_NEARER, beam_bearings
from services.background.pipeline import BackgroundStage, ScanReading
from services.background.registration import RegistrationResult
from services.eval.chain import Chain
from services.eval.run import source_params
from services.eval.sources import Source, open_source

F64 = NDArray[np.float64]

CAUSES = ("attached", "pose", "completed", "receding", "into_range", "edge", "grazing", "marginal", "other")
EDGE_M = 0.3
GRAZING_DEG = 70.0
MARGINAL_M = 0.1
MEMORY = 10
ATTACHED_M = 0.05
ATTACHED_MOTION_M, ATTACHED_TURN_DEG = 0.3, 15.0  # the robot moved this far or turned this much over MEMORY


class TrueMotionStage(BackgroundStage):
    """The background stage with the true frame-to-frame motion (``true_delta``, set before each scan)."""

    true_delta: F64 = np.zeros(3)
    _true_pose: F64 | None = None

    def see(self, frame: Any) -> schema.Moving | None:
        """One frame of a source with true poses: its true motion since the frame before, its odometry, its scan."""
        tp = np.asarray(frame.true_pose, float)
        self.true_delta = np.zeros(3) if self._true_pose is None else relative(self._true_pose, tp)
        self._true_pose = tp
        for o in frame.odom:
            self.on_odom(o)
        return self.on_scan(frame.scan)

    def _register(self, scan: ScanReading, odom: F64 | None, diag: dict[str, Any]
                  ) -> tuple[F64, RegistrationResult, F64]:
        d = self.true_delta.copy()
        # the true motion stands in for the measured one: the static memory acts where the chain's would
        diag["guess"] = "odom" if odom is not None and self._last_odom is not None else "constant_velocity"
        reg = RegistrationResult(delta=d, icp_delta=d, icp_used=False, fallback=False, inliers=math.nan,
                                 inliers_guess=math.nan, residual=math.nan, n_points=int(scan.points.shape[0]),
                                 reason="truth")
        return d, reg, np.zeros(2)


def incidence_deg(ranges: F64, bearings: F64) -> F64:
    """Angle between each beam and the normal of the surface through its two neighbours (NaN where a
    neighbour has no return or is more than ``EDGE_M`` away in range)."""
    r = np.asarray(ranges, dtype=float)
    x, y = r * np.cos(bearings), r * np.sin(bearings)
    out = np.full(r.shape, np.nan)
    if r.size < 3:
        return out
    tx, ty = x[2:] - x[:-2], y[2:] - y[:-2]
    ok = (np.isfinite(tx) & np.isfinite(ty) & (np.abs(r[2:] - r[1:-1]) < EDGE_M)
          & (np.abs(r[:-2] - r[1:-1]) < EDGE_M))
    bx, by = np.cos(bearings[1:-1]), np.sin(bearings[1:-1])
    t = np.hypot(tx, ty)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos_beam_tangent = np.abs(bx * tx + by * ty) / t
    # incidence from the normal = 90° − the angle between beam and tangent
    inc = np.degrees(np.arcsin(np.clip(cos_beam_tangent, 0.0, 1.0)))
    out[1:-1] = np.where(ok, inc, np.nan)
    return out


def near_edge(ranges: F64, reach: int = 2) -> NDArray[np.bool_]:
    """Beams with a neighbour within ``reach`` beams at least ``EDGE_M`` nearer or farther (a no return
    counts as far)."""
    r = np.where(np.isfinite(ranges), ranges, 1e3)
    out = np.zeros(r.shape, bool)
    for k in range(1, reach + 1):
        d = np.abs(r[k:] - r[:-k]) >= EDGE_M
        out[k:] |= d
        out[:-k] |= d
    return out


def beam_causes(stage: BackgroundStage, moving: NDArray[np.bool_], ranges: F64, candidates: NDArray[np.bool_],
                truth_moving: NDArray[np.bool_] | None, attached: NDArray[np.bool_] | None = None
                ) -> NDArray[np.int8]:
    """The cause of each candidate moving beam as an index into ``CAUSES`` (−1: not a candidate moving
    beam); the first that applies (module docstring)."""
    out = np.full(moving.shape, -1, np.int8)
    fr = stage.last_frame
    idx = np.flatnonzero(candidates & moving)
    if not idx.size or fr is None or stage.map is None:
        return out
    bearings = stage.map.trig[0] if stage.map.trig is not None else np.zeros(ranges.size)
    clean = np.where((ranges > 0) & (ranges < stage.map.max_range_m), ranges, np.nan)
    inc = incidence_deg(clean, bearings)
    edge = near_edge(clean)
    tol = stage.config.attenuation.delta_m + fr.sigma
    code = {c: np.int8(k) for k, c in enumerate(CAUSES)}
    for i in idx:
        if attached is not None and attached[i]:
            out[i] = code["attached"]
        elif truth_moving is not None and not truth_moving[i]:
            out[i] = code["pose"]
        elif not fr.moving[i]:
            out[i] = code["completed"]
        elif fr.case[i] != CASE_NEARER:
            out[i] = code["receding"]
        elif fr.r_prior[i] >= stage.map.max_range_m - 1e-6:
            out[i] = code["into_range"]
        elif edge[i]:
            out[i] = code["edge"]
        elif inc[i] >= GRAZING_DEG:
            out[i] = code["grazing"]
        elif (fr.r_prior[i] - tol[i]) - clean[i] < MARGINAL_M:
            out[i] = code["marginal"]
        else:
            out[i] = code["other"]
    return out


def classify(stage: BackgroundStage, moving: NDArray[np.bool_], ranges: F64, candidates: NDArray[np.bool_],
             truth_moving: NDArray[np.bool_] | None, attached: NDArray[np.bool_] | None = None) -> Counter[str]:
    """One cause per candidate beam (module docstring), counted."""
    codes = beam_causes(stage, moving, ranges, candidates, truth_moving, attached)
    return Counter(CAUSES[int(c)] for c in codes[codes >= 0])


def _percentiles(v: list[float]) -> dict[str, float]:
    if not v:
        return {}
    a = np.asarray(v)
    return {"n": int(a.size), "median": float(np.median(a)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def open_diagnostic(source: str, *, frames: int | None, preset: str | None, sets: tuple[str, ...]
                    ) -> tuple[Source, Params, Chain, TrueMotionStage | None]:
    """SOURCE opened for a diagnostic: its parameters, the in-process chain, and beside it, where every frame
    knows the laser's true pose, a background stage fed the true motion (:meth:`TrueMotionStage.see`)."""
    src = open_source(source, robot="diag", max_frames=frames)
    params = source_params(src, preset=preset, sets=sets)
    has_truth = all(f.true_pose is not None for f in src.frames)
    return src, params, Chain("diag", params, through_wire=False), TrueMotionStage(params) if has_truth else None


def diagnose(source: str, *, frames: int | None = None, preset: str | None = None,
             sets: tuple[str, ...] = ()) -> dict[str, Any]:
    """Run SOURCE and count its false moving beams by cause (module docstring)."""
    src, params, chain, oracle = open_diagnostic(source, frames=frames, preset=preset, sets=sets)
    has_truth = oracle is not None
    causes: Counter[str] = Counter()
    static_beams = 0
    scans = 0
    err_t: dict[str, list[float]] = {}
    err_r: dict[str, list[float]] = {}
    prev_true: F64 | None = None
    prev_pose: F64 | None = None
    true_path: list[F64] = []
    prev_true_delta: F64 | None = None
    laser_memory: list[F64] = []  # laser-frame points of the returns of the last MEMORY scans
    memory: list[F64] = []  # world points (estimated pose) of the static returns of the last MEMORY scans
    seen: dict[str, list[float]] = {"false": [], "target": []}
    for f in src.frames:
        if oracle is not None:
            truth_moving = oracle.see(f)
        odom_before = chain.background._last_odom
        out = chain.step(f.scan, f.odom)
        if out is None:
            continue
        odom_after = chain.background._last_odom
        if oracle is not None:
            oracle.on_verified(out.verified)
        scans += 1
        mv = np.asarray(out.moving.moving, bool)
        ranges = np.asarray(f.scan.ranges, float)
        cand = np.ones(mv.size, bool) if f.beam_hit is None else np.asarray(f.beam_hit) == 0
        static_beams += int((cand & np.isfinite(ranges)).sum())
        tm = None if oracle is None or truth_moving is None else np.asarray(truth_moving.moving, bool)
        ok = (ranges > 0) & (ranges < chain.background.max_range_m) & np.isfinite(ranges)
        lb = beam_bearings(mv.size, f.scan.angle_min, f.scan.angle_increment)
        local = np.stack([ranges * np.cos(lb), ranges * np.sin(lb)], axis=-1)
        attached = np.zeros(mv.size, bool)
        if f.true_pose is not None:
            true_path.append(np.asarray(f.true_pose, float))
            del true_path[:-(MEMORY + 1)]
        # only on a robot that moved over the window (a standing scanner sees everything static "attached")
        steps = [relative(a, b) for a, b in zip(true_path[:-1], true_path[1:], strict=True)]
        moved = (sum(math.hypot(d[0], d[1]) for d in steps) >= ATTACHED_MOTION_M
                 or sum(abs(float(d[2])) for d in steps) >= math.radians(ATTACHED_TURN_DEG))
        if len(laser_memory) == MEMORY and moved:
            hits = np.zeros(mv.size)
            for pts in laser_memory:
                if len(pts):
                    d, _ = cKDTree(pts).query(np.where(ok[:, None], local, 1e6), k=1)
                    hits += d < ATTACHED_M
            attached = ok & (hits >= 0.8 * MEMORY)
        laser_memory.append(local[ok])
        del laser_memory[:-MEMORY]
        causes += classify(chain.background, mv, ranges, cand, tm, attached)
        pose = np.asarray(out.moving.pose, float)
        bb = lb + pose[2]
        world = np.stack([pose[0] + ranges * np.cos(bb), pose[1] + ranges * np.sin(bb)], axis=-1)
        if memory:
            tree = cKDTree(np.concatenate(memory))
            for key, sel in (("false", cand & mv & ok), ("target", (np.asarray(f.beam_hit) > 0) & mv & ok
                                                        if f.beam_hit is not None else np.zeros(0, bool))):
                if sel.any():
                    d, _ = tree.query(world[sel], k=1)
                    seen[key].extend(d.tolist())
        memory.append(world[ok & ~mv])
        del memory[:-MEMORY]
        if has_truth and prev_pose is not None and prev_true is not None and not out.moving.diagnostics.get("reset"):
            est = relative(prev_pose, pose)
            true = relative(prev_true, np.asarray(f.true_pose, float))
            key = ("icp" if out.moving.icp_used else str(out.moving.diagnostics.get("guess", "none")))
            err_t.setdefault(key, []).append(float(math.hypot(est[0] - true[0], est[1] - true[1])))
            err_r.setdefault(key, []).append(float(abs(math.degrees(float(wrap_angle(est[2] - true[2]))))))
            if odom_before is not None and odom_after is not None:  # the odometry motion alone, every frame
                g = relative(odom_before, odom_after)
                err_t.setdefault("odometry_guess", []).append(float(math.hypot(g[0] - true[0], g[1] - true[1])))
                err_r.setdefault("odometry_guess", []).append(float(abs(math.degrees(float(wrap_angle(
                    g[2] - true[2]))))))
            # the constant-velocity guess (the last true motion carried on): what ICP starts from without
            # odometry, and what the stage uses when ICP fails
            if prev_true_delta is not None:
                err_t.setdefault("constant_velocity_guess", []).append(
                    float(math.hypot(prev_true_delta[0] - true[0], prev_true_delta[1] - true[1])))
                err_r.setdefault("constant_velocity_guess", []).append(
                    float(abs(math.degrees(float(wrap_angle(prev_true_delta[2] - true[2]))))))
            prev_true_delta = true
        prev_pose = pose
        prev_true = None if f.true_pose is None else np.asarray(f.true_pose, float)
    total = sum(causes.values())
    return {
        "source": source, "scans": scans, "truth": has_truth,
        "false_moving_per_scan": total / scans if scans else math.nan,
        "false_moving_rate": total / static_beams if static_beams else math.nan,
        "by_cause_per_scan": {c: causes[c] / scans for c in CAUSES if scans},
        "seen_static_within": {k: {str(e): float(np.mean(np.asarray(v) < e)) if v else math.nan
                                   for e in (0.03, 0.05, 0.1, 0.15)} for k, v in seen.items()},
        "odom_sources": dict(chain.background.odom_sources),
        "icp_fallbacks": chain.background.icp_fallbacks,
        "delta_error_m": {k: _percentiles(v) for k, v in err_t.items()},
        "delta_error_deg": {k: _percentiles(v) for k, v in err_r.items()},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.eval.moving_causes", description=__doc__.split("\n")[0])
    ap.add_argument("source")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--json", default=None, help="write the result here too")
    add_params_arguments(ap)
    a = ap.parse_args(argv)
    sets = tuple(a.set_params or ())
    load_params(preset=a.preset, sets=sets)  # fail early on a bad --set
    res = diagnose(a.source, frames=a.frames, preset=a.preset, sets=sets)
    text = json.dumps(res, indent=1)
    if a.json:
        with open(a.json, "w") as fh:
            fh.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
