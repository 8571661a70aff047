"""Scoring of a run against ground truth, and the run's own statistics (DESIGN §6).

Pure: numpy in, numbers out. Tracks are first put into the frame of the ground truth (world frame for
scenarios, the laser frame of each scan for recordings) by :func:`to_truth_frame`; the rest works on
per-frame :class:`FrameTracks` and :class:`FrameTargets`.

- CLEAR-MOT (Bernardin & Stiefelhagen 2008) through ``motmetrics``: confirmed tracks are the hypotheses,
  a pair is admissible when its Euclidean distance is below the gate (0.5 m by default); MOTP is the mean
  distance of matched pairs in metres.
- Targets that do not count in a frame are "don't care" (as the distractors of the MOT16 benchmark): a
  confirmed track on one is neither a hit nor a false positive. The rule, per frame: confirmed tracks are
  assigned to all targets of the frame, counting or not, by an optimal assignment of the pairs within
  the gate (``scipy.optimize.linear_sum_assignment`` on the distances); a track assigned to a don't-care
  target, or assigned to none and within the gate of a don't-care target, is removed before the
  ``motmetrics`` accumulator update. Targets of kind ``"unknown"`` (the recording's own people in an
  augmented scenario) never count: ``mota`` is over all other targets. ``mota_visible`` counts a target
  in a frame when a beam hit it within the last ``VISIBLE_GRACE_S`` (by stamps; sources without per-beam
  truth, such as labelled recordings: every labelled target counts). A track is a *false track* when it
  was a scored hypothesis (not don't care) in some labelled frame and never matched a target;
  ``false_tracks_per_min`` divides their number by the run's duration.
- ``static_tracks_per_min`` (recordings and augmented scenarios: :class:`StaticWorld`, the recording's
  occupancy grid and the laser poses of the offline registration): confirmed tracks whose positions, put
  in the grid's frame, lie within ``STATIC_NEAR_M`` of an occupied cell (centre to centre) in more than
  half of their confirmed frames (``near_static``), or whose positions over their confirmed life all lie
  within ``STATIC_MOTION_M`` of each other (``short_motion``); the union per minute. A lower bound on
  false tracks that needs no labels (a person who stands still all the time they are tracked is counted
  too).
- GOSPA (Rahmathullah, García-Fernández, Svensson 2017) with cut-off c = gate, order p = 2 and α = 2:
  ``d = (min_γ Σ_(i,j)∈γ d(x_i, y_j)^p + c^p/2 · (|X| + |Y| − 2|γ|))^(1/p)`` over assignments γ of pairs
  closer than c, solved with ``scipy.optimize.linear_sum_assignment`` on ``min(d, c)^p`` (a pair at the
  cut-off costs exactly what leaving both unassigned costs, so the optimum is the same).
- The tracker's own figures: RMS prediction error (paper eq. 9) and the time-averaged NIS with its
  95 % chi-square band (eq. 10–11), one value per frame as the tracker reports them.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from common.geometry import compose, inverse, transform_points, transform_vectors
from services.sim.scenario import UNKNOWN_KIND
from services.tracker.metrics import nis_upper_one_sided, terms_of_band

if TYPE_CHECKING:
    from services.sim.recording_world import OccupancyGrid

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
B = NDArray[np.bool_]

#: A target counts for ``mota_visible`` this long after a beam last hit it (s).
VISIBLE_GRACE_S = 1.0
#: Static tracks: within this of an occupied cell (m) most of their life, or moving less than STATIC_MOTION_M.
STATIC_NEAR_M = 0.3
STATIC_MOTION_M = 0.5


@dataclass(frozen=True)
class ScoringConfig:
    gate_m: float = 0.5  # DESIGN §6: matching gate
    gospa_p: float = 2.0
    gospa_alpha: float = 2.0


# --------------------------------------------------------------------------- per-frame data


@dataclass
class FrameTracks:
    """The tracks of one frame, in the frame of the ground truth."""

    frame: int
    stamp: float
    ids: I64
    xy: F64  # (t, 2)
    v: F64  # (t, 2)
    category: I64
    confirmed: B

    @staticmethod
    def empty(frame: int, stamp: float) -> FrameTracks:
        return FrameTracks(frame, stamp, np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2)),
                           np.zeros(0, np.int64), np.zeros(0, bool))

    def rows(self) -> list[dict[str, Any]]:
        """The ``tracks`` list of one line of tracks.jsonl (DESIGN §6)."""
        return [{"id": int(i), "x": float(p[0]), "y": float(p[1]), "vx": float(v[0]), "vy": float(v[1]),
                 "category": int(c), "confirmed": bool(k)}
                for i, p, v, c, k in zip(self.ids, self.xy, self.v, self.category, self.confirmed,
                                         strict=True)]


@dataclass
class FrameTargets:
    """The true targets of one labelled frame, in their own (ground-truth) frame."""

    frame: int
    stamp: float
    ids: I64
    kinds: list[str]
    xy: F64  # (t, 2)

    def rows(self) -> list[dict[str, Any]]:
        return [{"id": int(i), "kind": k, "x": float(p[0]), "y": float(p[1])}
                for i, k, p in zip(self.ids, self.kinds, self.xy, strict=True)]


def to_truth_frame(state: F64, estimated_pose: F64, true_pose: F64 | None) -> tuple[F64, F64]:
    """Positions and velocities of tracks with state rows [x, vx, y, vy, ω] in the tracker's absolute
    frame, expressed in the frame of the ground truth.

    The tracker's absolute frame is the one in which the background stage estimated the laser pose
    ``estimated_pose`` (odometry + ICP). A point p in it is ``estimated_pose⁻¹ ⊕ p`` in the laser frame of
    the scan (the frame of recording labels); with the true laser pose of a simulation it is
    ``true_pose ⊕ (estimated_pose⁻¹ ⊕ p)`` in the world frame. Velocities are rotated alike.
    """
    state = np.asarray(state, dtype=float).reshape(-1, 5)
    T = truth_transform(estimated_pose, true_pose)
    return transform_points(T, state[:, [0, 2]]), transform_vectors(T, state[:, [1, 3]])


def truth_transform(estimated_pose: F64, true_pose: F64 | None) -> F64:
    """The pose that takes the tracker's absolute frame to the frame of the ground truth."""
    T = inverse(np.asarray(estimated_pose, dtype=float))
    return compose(np.asarray(true_pose, dtype=float), T) if true_pose is not None else T


# --------------------------------------------------------------------------- matching helpers


def pairwise_distance(a: F64, b: F64) -> F64:
    """Euclidean distances (len(a), len(b))."""
    a = np.asarray(a, dtype=float).reshape(-1, 2)
    b = np.asarray(b, dtype=float).reshape(-1, 2)
    return np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=-1))


def gospa(x: F64, y: F64, c: float = 0.5, p: float = 2.0, alpha: float = 2.0) -> float:
    """GOSPA distance between point sets x and y (see the module docstring)."""
    x = np.asarray(x, dtype=float).reshape(-1, 2)
    y = np.asarray(y, dtype=float).reshape(-1, 2)
    if alpha != 2.0:
        raise ValueError("only α = 2 (the assignment form of GOSPA) is implemented")
    unassigned = c**p / alpha
    if len(x) == 0 or len(y) == 0:
        return float((unassigned * (len(x) + len(y))) ** (1.0 / p))
    cost = np.minimum(pairwise_distance(x, y), c) ** p
    r, k = linear_sum_assignment(cost)
    assigned = cost[r, k] < c**p
    total = cost[r, k][assigned].sum() + unassigned * (len(x) + len(y) - 2 * int(assigned.sum()))
    return float(total ** (1.0 / p))


# --------------------------------------------------------------------------- CLEAR-MOT


@dataclass
class MotResult:
    mota: float
    motp_m: float
    id_switches: int
    false_tracks: int  # confirmed tracks never matched to a true target
    missed_targets: int  # true targets never matched
    matches: list[tuple[int, int, int]] = field(default_factory=list)  # (frame, target id, track id)
    confirmed_ids: list[int] = field(default_factory=list)
    target_ids: list[int] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)  # objects, matches, misses, false positives


def dont_care_hypotheses(target_xy: F64, counting: B, hyp_xy: F64, gate_m: float) -> B:
    """Which hypotheses (confirmed tracks) are "don't care" in one frame (see the module docstring)."""
    n_h = len(hyp_xy)
    out = np.zeros(n_h, bool)
    if n_h == 0 or len(target_xy) == 0 or bool(np.all(counting)):
        return out
    d = pairwise_distance(target_xy, hyp_xy)
    cost = np.where(d < gate_m, d, 1e6)
    r, c = linear_sum_assignment(cost)
    ok = cost[r, c] < gate_m
    owner = np.full(n_h, -1)
    owner[c[ok]] = r[ok]
    assigned = owner >= 0
    out[assigned] = ~counting[owner[assigned]]
    near_dont_care = (d[~counting] < gate_m).any(axis=0)
    return np.asarray(out | (~assigned & near_dont_care))


def known_targets(ft: FrameTargets) -> B:
    """Targets that can count at all (every kind but "unknown")."""
    return np.array([k != UNKNOWN_KIND for k in ft.kinds], dtype=bool)


def clear_mot(tracks: dict[int, FrameTracks], truth: list[FrameTargets], gate_m: float = 0.5,
              counting: list[B] | None = None) -> MotResult:
    """CLEAR-MOT over the labelled frames (``truth``) with the confirmed tracks of the same frames.
    Confirmed tracks of unlabelled frames count for nothing (unannotated scans are not empty).
    ``counting[i]`` marks the targets of ``truth[i]`` that count (default: all but "unknown"); tracks on
    the others are don't care (:func:`dont_care_hypotheses`)."""
    import motmetrics as mm

    acc = mm.MOTAccumulator(auto_id=False)
    confirmed: set[int] = set()
    scored: set[int] = set()
    targets: set[int] = set()
    for i, ft in enumerate(truth):
        tr = tracks.get(ft.frame) or FrameTracks.empty(ft.frame, ft.stamp)
        hyp_ids = tr.ids[tr.confirmed]
        hyp_xy = tr.xy[tr.confirmed]
        confirmed.update(int(h) for h in hyp_ids)
        count = counting[i] if counting is not None else known_targets(ft)
        keep = ~dont_care_hypotheses(ft.xy, count, hyp_xy, gate_m)
        hyp_ids, hyp_xy = hyp_ids[keep], hyp_xy[keep]
        d = pairwise_distance(ft.xy[count], hyp_xy)
        d[d >= gate_m] = np.nan
        acc.update([int(t) for t in ft.ids[count]], [int(h) for h in hyp_ids], d, frameid=ft.frame)
        scored.update(int(h) for h in hyp_ids)
        targets.update(int(t) for t in ft.ids[count])
    ev = acc.mot_events
    matched = ev[ev["Type"].isin(["MATCH", "SWITCH"])] if len(ev) else ev
    matches = [(int(f), int(o), int(h))
               for (f, _), o, h in zip(matched.index, matched["OId"], matched["HId"], strict=True)]
    matched_hyps = {h for _, _, h in matches}
    matched_objs = {o for _, o, _ in matches}
    if not truth:
        return MotResult(float("nan"), float("nan"), 0, len(confirmed), 0, [], sorted(confirmed), [])
    mh = mm.metrics.create()
    s = mh.compute(acc, metrics=["mota", "motp", "num_switches", "num_objects", "num_matches", "num_misses",
                                 "num_false_positives"], name="run")
    n_obj = int(s["num_objects"].iloc[0])
    mota = float(s["mota"].iloc[0]) if n_obj else float("nan")
    motp = float(s["motp"].iloc[0]) if matches else float("nan")
    return MotResult(
        mota=mota, motp_m=motp, id_switches=int(s["num_switches"].iloc[0]),
        false_tracks=len(scored - matched_hyps), missed_targets=len(targets - matched_objs),
        matches=matches, confirmed_ids=sorted(confirmed), target_ids=sorted(targets),
        counts={k: int(s[f"num_{k}"].iloc[0]) for k in ("objects", "matches", "misses", "false_positives",
                                                          "switches")},
    )


def gospa_mean(tracks: dict[int, FrameTracks], truth: list[FrameTargets], cfg: ScoringConfig) -> float:
    """Mean over the labelled frames of the GOSPA distance between confirmed tracks and the targets that
    can count (tracks on "unknown" targets left out, as for CLEAR-MOT)."""
    if not truth:
        return float("nan")
    vals = []
    for ft in truth:
        tr = tracks.get(ft.frame) or FrameTracks.empty(ft.frame, ft.stamp)
        known = known_targets(ft)
        hyp = tr.xy[tr.confirmed]
        hyp = hyp[~dont_care_hypotheses(ft.xy, known, hyp, cfg.gate_m)]
        vals.append(gospa(hyp, ft.xy[known], cfg.gate_m, cfg.gospa_p, cfg.gospa_alpha))
    return float(np.mean(vals))


def recall_within(truth: list[FrameTargets], points: dict[int, F64], gate_m: float) -> float:
    """Fraction of labelled targets that have at least one of ``points[frame]`` within the gate."""
    hit = total = 0
    for ft in truth:
        if len(ft.xy) == 0:
            continue
        pts = points.get(ft.frame, np.zeros((0, 2)))
        total += len(ft.xy)
        if len(pts):
            hit += int((pairwise_distance(ft.xy, pts).min(axis=1) < gate_m).sum())
    return hit / total if total else float("nan")


def chain_ids(frames: list[tuple[int, float, F64]], link_m: float = 0.3) -> list[FrameTargets]:
    """Give identities to unlabelled-identity points (leg labels) by linking each frame's points to the
    previous labelled frame's points (optimal assignment, pairs closer than ``link_m``); the rest start
    new identities. Used only to make MOT counts meaningful for leg labels."""
    out: list[FrameTargets] = []
    next_id = 1
    prev_xy, prev_ids, prev_frame = np.zeros((0, 2)), np.zeros(0, np.int64), -10
    for frame, stamp, xy in frames:
        ids = np.zeros(len(xy), np.int64)
        assigned = np.zeros(len(xy), bool)
        if len(xy) and len(prev_xy) and frame - prev_frame <= 2:
            d = pairwise_distance(xy, prev_xy)
            r, k = linear_sum_assignment(np.minimum(d, 1e6))
            ok = d[r, k] < link_m
            ids[r[ok]] = prev_ids[k[ok]]
            assigned[r[ok]] = True
        for i in np.flatnonzero(~assigned):
            ids[i] = next_id
            next_id += 1
        out.append(FrameTargets(frame, stamp, ids, ["leg"] * len(xy), np.asarray(xy, float).reshape(-1, 2)))
        prev_xy, prev_ids, prev_frame = np.asarray(xy, float).reshape(-1, 2), ids, frame
    return out


# --------------------------------------------------------------------------- the tracker's own figures


def finite_summary(values: F64) -> dict[str, float]:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return {"mean": float("nan"), "std": float("nan"), "max": float("nan")}
    return {"mean": float(v.mean()), "std": float(v.std()), "max": float(v.max())}


def nis_summary(nis: F64, lower: F64, upper: F64) -> dict[str, float]:
    """Time-averaged NIS (eq. 10–11): its mean over the frames where it is defined, the mean of the
    per-frame two-sided 95 % chi-square band, the fraction of those frames inside their band, and the
    paper's own test (Fig. 6): the fraction at or below the upper end of the one-sided 95 % region
    (``paper_upper``, its mean; ``paper_inside_fraction``)."""
    nis, lower, upper = (np.asarray(a, dtype=float) for a in (nis, lower, upper))
    ok = np.isfinite(nis) & np.isfinite(lower) & np.isfinite(upper)
    if not ok.any():
        nan = float("nan")
        return {"mean": nan, "lower": nan, "upper": nan, "inside_fraction": nan, "below_upper_fraction": nan,
                "paper_upper": nan, "paper_inside_fraction": nan}
    inside = (nis[ok] >= lower[ok]) & (nis[ok] <= upper[ok])
    one_sided = np.array([nis_upper_one_sided(terms_of_band(u)) for u in upper[ok]])
    return {"mean": float(nis[ok].mean()), "lower": float(lower[ok].mean()), "upper": float(upper[ok].mean()),
            "inside_fraction": float(inside.mean()),
            "below_upper_fraction": float((nis[ok] <= upper[ok]).mean()),
            "paper_upper": float(np.nanmean(one_sided)) if np.isfinite(one_sided).any() else float("nan"),
            "paper_inside_fraction": float((nis[ok] <= one_sided).mean())}


# --------------------------------------------------------------------------- category profiles (Fig. 3)


def track_kinds(matches: list[tuple[int, int, int]], target_kind: dict[int, str]) -> dict[int, str]:
    """The kind of true target each track was matched to most often."""
    votes: dict[int, Counter[str]] = defaultdict(Counter)
    for _, oid, hid in matches:
        votes[hid][target_kind.get(oid, "?")] += 1
    return {h: c.most_common(1)[0][0] for h, c in votes.items()}


def category_profiles(histograms: dict[int, F64], kinds: dict[int, str]) -> dict[str, list[float]]:
    """Fig. 3: per class of target, the per-track category histograms added and normalised to one."""
    width = max((len(h) for h in histograms.values()), default=0)
    sums: dict[str, F64] = {}
    for tid, h in histograms.items():
        kind = kinds.get(tid)
        if kind is None:
            continue
        acc = sums.setdefault(kind, np.zeros(width))
        acc[: len(h)] += h
    return {k: (v / v.sum()).tolist() if v.sum() > 0 else v.tolist() for k, v in sorted(sums.items())}


# --------------------------------------------------------------------------- one run, frame by frame


@dataclass
class FrameStats:
    frame: int
    stamp: float
    rms: float
    nis: float
    nis_lower: float
    nis_upper: float
    active_tracks: int  # confirmed tracks this frame (Fig. 5 B)
    moving_points: int
    static_beams: int  # beams that hit the static world (scenarios)
    static_moving: int  # ... and were marked moving


@dataclass
class RunLog:
    """What a run (in-process or distributed) produced, reduced frame by frame to what is scored and
    drawn. Both paths feed it the same messages through :meth:`add`."""

    tracks: dict[int, FrameTracks] = field(default_factory=dict)
    truth: list[FrameTargets] = field(default_factory=list)
    #: per labelled frame, the targets that count for ``mota_visible`` (a beam hit them within the last
    #: VISIBLE_GRACE_S; without per-beam truth every target but "unknown" ones)
    visible: list[B] = field(default_factory=list)
    last_hit: dict[int, float] = field(default_factory=dict)  # target id -> stamp a beam last hit it
    stats: list[FrameStats] = field(default_factory=list)
    cogs: dict[int, F64] = field(default_factory=dict)  # cluster centres, truth frame
    histograms: dict[int, F64] = field(default_factory=dict)  # track id -> category counts (verified)
    votes: F64 = field(default_factory=lambda: np.zeros(0))
    categories: int = 0
    processing_s: float = 0.0
    observer: list[F64] = field(default_factory=list)  # true laser poses (scenarios)
    first_seen: dict[int, float] = field(default_factory=dict)  # target id -> stamp a beam first hit it
    absolute: dict[int, FrameTracks] = field(default_factory=dict)  # tracks in the tracker's own frame
    #: per kind of target: labelled target-frames, and how many of them were hit by a beam, had a moving
    #: point, a cluster centre and a confirmed track within ``funnel_gate_m`` (which stage loses them)
    funnel: dict[str, Counter[str]] = field(default_factory=dict)
    funnel_gate_m: float = 0.5
    est_poses: list[F64] = field(default_factory=list)  # laser poses the background estimated

    def add(self, frame: int, stamp: float, *, tracks: Any, moving: Any = None, clusters: Any = None,
            verified: Any = None, targets: FrameTargets | None = None, true_pose: F64 | None = None,
            beam_hit: NDArray[np.int32] | None = None) -> None:
        """One frame: ``tracks`` (schema.Tracks), ``moving`` (schema.Moving), ``clusters``
        (schema.Clusters), ``verified`` (schema.Verified); ``targets`` already in the truth frame;
        ``true_pose`` the true laser pose in the world (scenarios) and ``beam_hit`` what each beam hit."""
        est_pose = np.asarray(moving.pose if moving is not None else tracks.pose, dtype=float)
        if tracks is not None:
            xy, v = to_truth_frame(tracks.state, est_pose, true_pose)
            self.tracks[frame] = FrameTracks(frame, stamp, np.asarray(tracks.ids, np.int64), xy, v,
                                             np.asarray(tracks.category, np.int64),
                                             np.asarray(tracks.confirmed, bool))
            st = np.asarray(tracks.state, dtype=float).reshape(-1, 5)
            self.absolute[frame] = FrameTracks(frame, stamp, self.tracks[frame].ids, st[:, [0, 2]],
                                               st[:, [1, 3]], self.tracks[frame].category,
                                               self.tracks[frame].confirmed)
        self.est_poses.append(est_pose)
        if beam_hit is not None:
            for tid in np.unique(np.asarray(beam_hit)[np.asarray(beam_hit) > 0]):
                self.first_seen.setdefault(int(tid), float(stamp))
                self.last_hit[int(tid)] = float(stamp)
        if targets is not None:
            self.truth.append(targets)
            vis = known_targets(targets)
            if beam_hit is not None:
                last = np.array([self.last_hit.get(int(i), -np.inf) for i in targets.ids], dtype=float)
                vis &= last >= float(stamp) - VISIBLE_GRACE_S
            self.visible.append(vis)
        if true_pose is not None:
            self.observer.append(np.asarray(true_pose, dtype=float))
        static_beams = static_moving = 0
        if beam_hit is not None and moving is not None and len(beam_hit) == len(moving.moving):
            on_static = np.asarray(beam_hit) == 0
            static_beams = int(on_static.sum())
            static_moving = int((on_static & np.asarray(moving.moving, bool)).sum())
        nan = float("nan")
        self.stats.append(FrameStats(
            frame, stamp,
            rms=float(tracks.rms) if tracks is not None else nan,
            nis=float(tracks.nis) if tracks is not None else nan,
            nis_lower=float(tracks.nis_lower) if tracks is not None else nan,
            nis_upper=float(tracks.nis_upper) if tracks is not None else nan,
            active_tracks=int(np.asarray(tracks.confirmed, bool).sum()) if tracks is not None else 0,
            moving_points=int(len(moving.points)) if moving is not None else 0,
            static_beams=static_beams, static_moving=static_moving,
        ))
        if clusters is not None:
            if len(clusters.cog):
                self.cogs[frame], _ = to_truth_frame(
                    np.column_stack([clusters.cog[:, 0], np.zeros(len(clusters.cog)), clusters.cog[:, 1],
                                     np.zeros((len(clusters.cog), 2))]), est_pose, true_pose)
            self.votes = np.asarray(clusters.votes, dtype=float)
            if verified is not None:
                pairs = zip(np.asarray(verified.clusters), np.asarray(verified.track_ids), strict=True)
                for idx, tid in pairs:
                    if not 0 <= idx < len(clusters.category) or clusters.category[idx] < 0:
                        continue
                    cat = int(clusters.category[idx])
                    h = self.histograms.get(int(tid), np.zeros(0))
                    if len(h) <= cat:
                        h = np.concatenate([h, np.zeros(cat + 1 - len(h))])
                    h[cat] += 1
                    self.histograms[int(tid)] = h
        if targets is not None and len(targets.ids):
            T = truth_transform(est_pose, true_pose)
            pts = transform_points(T, moving.points) if moving is not None else np.zeros((0, 2))
            ft = self.tracks.get(frame)
            conf = ft.xy[ft.confirmed] if ft is not None else np.zeros((0, 2))
            self._count_funnel(targets, beam_hit, pts, self.cogs.get(frame, np.zeros((0, 2))), conf)

    def _count_funnel(self, targets: FrameTargets, beam_hit: NDArray[np.int32] | None, moving: F64,
                      cogs: F64, confirmed: F64) -> None:
        g = self.funnel_gate_m

        def near(pts: F64) -> B:
            if len(pts) == 0:
                return np.zeros(len(targets.ids), bool)
            return np.asarray(pairwise_distance(targets.xy, pts).min(axis=1) < g)

        hit = (np.isin(targets.ids, np.asarray(beam_hit)) if beam_hit is not None
               else np.ones(len(targets.ids), bool))
        stages = {"visible": hit, "moving": near(moving), "clustered": near(cogs), "tracked": near(confirmed)}
        for i, kind in enumerate(targets.kinds):
            if kind == UNKNOWN_KIND:
                continue
            c = self.funnel.setdefault(kind, Counter())
            c["frames"] += 1
            for name, flags in stages.items():
                c[name] += int(flags[i])

    # ---- the metrics of DESIGN §6

    def metrics(self, cfg: ScoringConfig, *, scenario: bool, rate_hz: float | None = None) -> dict[str, Any]:
        st = self.stats
        frames = len(st)
        stamps = np.array([s.stamp for s in st])
        if frames > 1:
            duration = float((stamps[-1] - stamps[0]) * frames / (frames - 1))
        else:
            duration = 1.0 / rate_hz if (frames and rate_hz) else 0.0
        confirmed_ever = {int(i) for t in self.tracks.values() for i in t.ids[t.confirmed]}
        out: dict[str, Any] = {
            "frames": frames,
            "duration_s": duration,
            "processing_fps": frames / self.processing_s if self.processing_s > 0 else float("nan"),
            "tracks_confirmed": len(confirmed_ever),
            "rms_pred_error_m": finite_summary(np.array([s.rms for s in st])),
            "nis": nis_summary(np.array([s.nis for s in st]), np.array([s.nis_lower for s in st]),
                               np.array([s.nis_upper for s in st])),
            "categories": int(self.categories or len(self.votes)),
            "votes": [float(v) for v in self.votes],
            "moving_points_per_frame": float(np.mean([s.moving_points for s in st])) if st else 0.0,
        }
        if self.truth:
            mot = clear_mot(self.tracks, self.truth, cfg.gate_m)
            out.update({
                "mota": mot.mota, "motp_m": mot.motp_m, "id_switches": mot.id_switches,
                "false_tracks": mot.false_tracks, "missed_targets": mot.missed_targets,
                "gospa_mean": gospa_mean(self.tracks, self.truth, cfg),
                "labelled_frames": len(self.truth),
                "mot_counts": mot.counts,
                "true_targets": len(mot.target_ids),
            })
            out["false_tracks_per_min"] = mot.false_tracks / (duration / 60.0) if duration > 0 else float("nan")
            out["time_to_track_s"] = self.time_to_track(mot)
            vis = clear_mot(self.tracks, self.truth, cfg.gate_m, counting=self.visible)
            out["mota_visible"] = vis.mota  # targets a beam hit within the last VISIBLE_GRACE_S
            out["mot_counts_visible"] = vis.counts
            out["detection_funnel"] = {k: dict(v) for k, v in sorted(self.funnel.items())}
        if scenario:
            sb = sum(s.static_beams for s in st)
            out["static_false_moving_rate"] = sum(s.static_moving for s in st) / sb if sb else float("nan")
        return out

    def time_to_track(self, mot: MotResult) -> dict[str, dict[str, Any]]:
        """Per true target: when it appeared (first labelled), was first hit by a beam (scenarios) and
        first matched to a confirmed track, and the delay from first seen (or appeared) to tracked."""
        stamp_of = {s.frame: s.stamp for s in self.stats}
        appeared: dict[int, tuple[float, str]] = {}
        for ft in self.truth:
            for i, k in zip(ft.ids, ft.kinds, strict=True):
                if k != UNKNOWN_KIND:
                    appeared.setdefault(int(i), (ft.stamp, k))
        tracked: dict[int, float] = {}
        for frame, oid, _ in mot.matches:
            t = stamp_of.get(frame, float("nan"))
            tracked[oid] = min(tracked.get(oid, t), t)
        out: dict[str, dict[str, Any]] = {}
        for tid, (t0, kind) in sorted(appeared.items()):
            seen = self.first_seen.get(tid, t0)
            t1 = tracked.get(tid, float("nan"))
            out[str(tid)] = {"kind": kind, "appeared_s": t0, "first_seen_s": seen, "tracked_s": t1,
                             "delay_s": t1 - seen}
        return out

    def mot(self, cfg: ScoringConfig) -> MotResult:
        return clear_mot(self.tracks, self.truth, cfg.gate_m)

    def static_track_metrics(self, world: StaticWorld) -> dict[str, Any]:
        """``static_tracks`` {``near_static``, ``short_motion``, ``union``, ``confirmed``} and
        ``static_tracks_per_min`` (the union per minute of the run)."""
        counts = static_tracks(self.tracks, world)
        stamps = [s.stamp for s in self.stats]
        n = len(stamps)
        duration = (stamps[-1] - stamps[0]) * n / (n - 1) if n > 1 else 0.0
        return {"static_tracks": counts,
                "static_tracks_per_min": counts["union"] / (duration / 60.0) if duration > 0 else float("nan")}


# --------------------------------------------------------------------------- static tracks (no labels)


@dataclass(frozen=True)
class StaticWorld:
    """The recording's occupancy grid and, per frame, the laser pose in the grid's frame (None: the
    tracks are already in the grid's frame, as in an augmented scenario)."""

    grid: OccupancyGrid
    poses: dict[int, F64] | None = None


def static_tracks(tracks: dict[int, FrameTracks], world: StaticWorld, near_m: float = STATIC_NEAR_M,
                  motion_m: float = STATIC_MOTION_M) -> dict[str, int]:
    """Count the confirmed tracks that lie on static structure or barely move (module docstring)."""
    ids, xy = [], []
    for frame in sorted(tracks):
        t = tracks[frame]
        if not t.confirmed.any():
            continue
        pts = t.xy[t.confirmed]
        if world.poses is not None:
            pose = world.poses.get(frame)
            if pose is None:
                continue
            pts = transform_points(pose, pts)
        ids.append(t.ids[t.confirmed])
        xy.append(pts)
    if not ids:
        return {"near_static": 0, "short_motion": 0, "union": 0, "confirmed": 0}
    all_ids, all_xy = np.concatenate(ids), np.concatenate(xy)
    near = world.grid.distance_to_occupied(all_xy) <= near_m
    order = np.argsort(all_ids, kind="stable")
    uniq, starts = np.unique(all_ids[order], return_index=True)
    bounds = [*starts[1:], len(order)]
    near_static = short_motion = union = 0
    for a, b in zip(starts, bounds, strict=True):
        rows = order[a:b]
        on_static = bool(near[rows].mean() > 0.5)
        still = _extent(all_xy[rows]) < motion_m
        near_static += on_static
        short_motion += still
        union += on_static or still
    return {"near_static": near_static, "short_motion": short_motion, "union": union, "confirmed": len(uniq)}


def _extent(pts: F64) -> float:
    """Largest distance between two of the points (over their convex hull when there are many)."""
    from scipy.spatial import ConvexHull, QhullError
    from scipy.spatial.distance import pdist

    if len(pts) < 2:
        return 0.0
    if len(pts) > 500:
        try:
            pts = pts[ConvexHull(pts).vertices]
        except QhullError:  # all on one line: its two ends are among the extremes of x or y
            pts = pts[[np.argmin(pts[:, 0]), np.argmax(pts[:, 0]), np.argmin(pts[:, 1]), np.argmax(pts[:, 1])]]
    return float(pdist(pts).max())
