"""Stationary background attenuation: the 1D range map of the paper, section I.B–C (eq. 2–6).

The background is one range per bin (bin l looks along the bearing of beam l of the scanner), a weight per
bin (eq. 6) and a ring buffer of the last ``sigma_window`` background values of each bin, from which the
adaptive σ of eq. 4 is taken. One frame is:

1. eq. 2  :func:`propagate_background`: the background points of frame k-1 moved into the laser frame of
   frame k by the frame-to-frame rigid motion (odometry refined by ICP, see ``registration.py``);
2. eq. 3  :func:`rebin_by_bearing`: the moved points put back into bins by their new bearing, for any
   scanner geometry (angle_min, angle_increment of either sign, n beams); weights travel with their points;
3. eq. 4  :func:`update_background` with the eq. 6 weights, the refresh at weight 1 and the occlusion freeze;
4. eq. 5  :func:`moving_points`: the moving beams in absolute coordinates.

:func:`attenuate_background` chains 1–3 on a :class:`BackgroundMap` and returns the next map. Everything is
batched numpy over bins; there is no loop over beams.

Conventions the paper leaves open, chosen here (each has a switch in the ``background`` table of
:mod:`common.config`):

- No return (NaN, inf, ≤ 0, beyond ``max_range_m``) reads as "free up to ``max_range_m``" (the paper
  ignores readings beyond 9.6 m; the background holds the maximum distance seen free). It is weak evidence:
  behind a background surface it only lowers that bin's weight (dropouts on dark or shiny surfaces are
  common in real scans), and a return just inside the range limit, in a bin that was free, is not yet a
  surface (see :func:`update_background`).
- eq. 3 leaves holes where propagated points spread apart (the robot approaching a surface); then farther
  points fill them and the near surface looks "moving". Consecutive background points closer than
  ``rebin_connect_m`` are therefore one surface and also fill the bins between them. Among several
  candidates for a bin the nearest wins (it is what that bin sees). A bin nothing lands in is unknown: it
  takes the current reading with weight ``w_init`` and is not moving.
- The paper finds "non-static objects by detecting occupation of previously unoccupied space". A nearer
  reading (case 3) is moving only if frame k-1 had seen its place free: the background of k-1 must reach
  beyond the point (moved into the frame of k-1) on both beams that bracket it there. Otherwise, if the
  background there was stable (σ ≤ ``reveal_stable_sigma_m``), the reading is revealed static structure (a
  box side coming into view behind its corner, an edge sliding over a far wall as the robot moves): case
  4, the bin takes it with weight ``w_init``. The σ gate keeps a moving object that the background has
  absorbed (one present in the first scan, say) from hiding its own motion. ``free_space_check=False``
  gives eq. 4 alone.
- Slow approach. In case 1 the paper takes the reading as the new background. A target that comes
  straight towards the scanner slower than δ + σ per scan (the paper's robot at 0.4 m/s moves 3 cm per
  scan at 12.5 Hz, a person turning round slows to a standstill) is then consistent in every scan: the
  background follows it and it is never "nearer", never moving. Here a consistent reading nearer than
  the background moves the background only a fraction ``follow_nearer`` of the way towards it per scan
  (a farther consistent reading is taken at once: seen-free space is evidence), so a slow approach
  accumulates until it leaves the tolerance and occupies space the background had seen free. Range noise
  on a static surface only biases its background slightly towards the far side of the noise (well inside
  δ). ``follow_nearer = 1`` is eq. 4 as printed.
- Boundary readings: ``r == r* - δ - σ`` is consistent (case 1, as the paper's ``≥``); ``r == r* + δ + σ``
  counts as farther (case 2).
- The refresh: a case 3 bin whose weight is ``w_min`` after the decrement takes the current reading (it is
  still reported moving in that frame, as eq. 5 reads). Frozen bins never decrement, so never refresh.
- Verified targets. eq. 6 keeps the weights of bins occluded by verified targets, so a target that stops
  is not refreshed into the background. Its intent, a verified target is not learned into the background,
  is applied to the ranges too: in those bins a consistent reading nearer than the background does not pull
  the background (``follow_nearer``), the reveal rule does not apply (the reading is the target), and σ is
  capped at ``frozen_sigma_max_m``: σ comes from the bin's own history, which holds the target's ranges of
  the times it was absorbed (present in the first scan, say) and the no-return/wall edges the moving observer
  sweeps over, and with σ ≈ 1–2 m a target 1 m in front of the wall behind it read "consistent".
  Holding a bin does not undo what the background learned before the target was verified: a robot present
  in the first scan, or one that recedes along the beams while untracked, leaves its own ranges in the
  bins, and eq. 4 then finds only the few beams where it is in front of the wall, at one edge, and loses
  the rest as it moves: surfaces.py completes the surface of a verified target.
- The last free range (``verified.free_range_frames``; 0 = off, the default). The paper's freeze (eq. 6)
  holds a standing target out of the background only while its track verifies it: case 3 keeps r* (eq. 4)
  and the frozen weight never reaches 1. Once the track is lost (a few scans without a cluster: one beam
  left, a passer-by in front), case 3 lowers the weights and within 1–2 s the refresh of section I.C takes
  the target into the bin; eq. 4 then compares it with itself and it is never "nearer" again, so nothing
  can ask for it again (a re-acquisition, tracker/management.py, needs moving beams). With the option, a
  bin in which a verified target is nearer than the background (case 3 while frozen), of a track that
  travelled ``free_range_min_travel_m`` (``Verified.travelled``: it proved that it moves; a false track on
  static structure hops within its extent), remembers the target's range there, moved with the observer
  as a point of its own (eq. 2, eq. 3). For ``free_range_frames`` scans after that, a bin whose reading is
  still that target (within ``free_range_tolerance_m``) keeps its weight as under the freeze: it keeps the
  range it had before the target came, the target stays nearer than it (eq. 4 case 3, eq. 5: moving) and
  a new track can take it up. Nothing else of the freeze applies there (σ, the reveal rule), and a reading
  behind the remembered range (the target left) forgets it. With ``free_range_moving`` such a bin is also
  reported moving (eq. 5: the target is still in front of the range that was free before it came, whatever
  the background learned since), and a bin that still reads the target while its track verifies it renews
  its place: a target that came and stands keeps its moving beams, its cluster and its track for as long
  as it stands there, and loses them when it leaves (the reading behind it is seen). Only a reading still
  δ nearer than the free range behind the place (the gap, carried with its point) is kept, and a place
  lands only in its own points' bins (no eq. 3 fill between them). Static structure the background holds is
  never case 3 under a verified target, so it is never remembered; what such a track froze while nearer is.
- Receding targets (a surface moving away along the beams reads as consistent background): surfaces.py,
  :func:`services.background.surfaces.receding_surfaces`.
- σ is the population standard deviation of the bin's last ``sigma_window`` background values (0 with fewer
  than two); the history stays with the bin index, not with the moved points, so σ grows while the observer
  moves, as the paper intends ("additional uncertainty when the robotic observer is moving").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from common.config import BackgroundParams, FreeSpaceParams
from common.geometry import column_pairs
from services.background.surfaces import near_background_surface, receding_surfaces

F64 = NDArray[np.float64]
I32 = NDArray[np.int32]
I64 = NDArray[np.int64]
B = NDArray[np.bool_]

#: case codes per bin (returned by :func:`update_background`): eq. 4's three, unknown, and revealed
CASE_UNKNOWN, CASE_CONSISTENT, CASE_FARTHER, CASE_NEARER, CASE_REVEALED = 0, 1, 2, 3, 4
#: the age of a bin that keeps no free range (the last free range, module docstring)
FORGOTTEN = np.iinfo(np.int32).max


@dataclass
class BackgroundMap:
    """The state of eq. 3–6 for one scanner geometry (n bins).

    ``r_back`` background range per bin (m, eq. 4); ``weight`` eq. 6 weights; ``history`` (sigma_window, n)
    ring buffer of the last background values, rows filled in order from 0; ``is_free`` bins whose
    background came from a no return; ``head`` the next row to write; ``frames`` the frames seen.
    """

    angle_min: float
    angle_increment: float
    max_range_m: float  # readings at or beyond are no return (the scanner's limit and the scan's own range_max)
    r_back: F64
    weight: I32
    history: F64
    is_free: B | None = None  # bins whose background value is a no return (free to the range limit)
    trig: tuple[F64, F64, F64] | None = None  # bearings, their cos and sin (computed once per geometry)
    sums: tuple[F64, F64] | None = None  # running Σr and Σr² of the ring buffer's columns (for σ)
    recession: F64 | None = None  # per bin: how far consistent farther readings pushed the background (m)
    free_range: F64 | None = None  # per bin: the remembered range of a verified target, NaN none (module docstring)
    free_age: I32 | None = None  # per bin: scans since that place was last verified
    free_gap: F64 | None = None  # per bin: how far behind that place the free range was (m; free_range_moving)
    head: int = 0
    frames: int = 0

    @property
    def n(self) -> int:
        return int(self.r_back.shape[0])

    def same_geometry(self, n: int, angle_min: float, angle_increment: float, max_range_m: float,
                      tol: float = 1e-6) -> bool:
        return (n == self.n and abs(angle_min - self.angle_min) <= tol
                and abs(angle_increment - self.angle_increment) <= tol and max_range_m == self.max_range_m)


@dataclass
class FrameResult:
    """What one frame of :func:`attenuate_background` found (all (n,))."""

    moving: B  # eq. 5 condition per beam
    case: NDArray[np.int8]  # CASE_* per bin
    sigma: F64  # σ used
    r_prior: F64  # r*(k|k-1), NaN in holes
    w_prior: I32  # propagated weights
    refreshed: B  # bins that took the current reading at weight w_min
    frozen: B  # bins whose weights were held (occluded by verified targets)
    counts: dict[str, int] = field(default_factory=dict)


# --------------------------------------------------------------------------- helpers


def beam_bearings(n: int, angle_min: float, angle_increment: float) -> F64:
    """φ_l of beam l in the laser frame."""
    return angle_min + angle_increment * np.arange(n, dtype=np.float64)


def beam_trig(n: int, angle_min: float, angle_increment: float) -> tuple[F64, F64, F64]:
    """φ_l, cos φ_l and sin φ_l of a scan geometry (:func:`beam_bearings`), read-only and cached: a scanner's
    geometry repeats scan after scan, so its bearings and their trigonometry are computed once."""
    return _beam_trig(int(n), float(angle_min), float(angle_increment))


@lru_cache(maxsize=8)
def _beam_trig(n: int, angle_min: float, angle_increment: float) -> tuple[F64, F64, F64]:
    b = beam_bearings(n, angle_min, angle_increment)
    out = (b, np.cos(b), np.sin(b))
    for a in out:
        a.flags.writeable = False
    return out


def returns_mask(ranges: NDArray[np.floating], max_range_m: float) -> B:
    """Beams with a real return (finite, positive, below ``max_range_m``)."""
    r = np.asarray(ranges, dtype=np.float64)
    return (r > 0.0) & (r < max_range_m)  # False for NaN; inf is not < max_range_m


def clean_ranges(ranges: NDArray[np.floating], max_range_m: float) -> F64:
    """Ranges with every kind of no return (NaN, inf, ≤ 0, beyond ``max_range_m``) set to ``max_range_m``."""
    r = np.asarray(ranges, dtype=np.float64)
    return np.where(returns_mask(r, max_range_m), r, max_range_m)


def occlusion_mask(spans: NDArray[np.integer] | None, n: int) -> B:
    """Bins inside any of the beam spans ``[first, last]`` (inclusive, (v, 2)); spans are clipped to the
    scan; empty or reversed spans are ignored."""
    if spans is None:
        return np.zeros(n, dtype=bool)
    s = np.asarray(spans, dtype=np.int64).reshape(-1, 2)
    first, last = np.maximum(s[:, 0], 0), np.minimum(s[:, 1], n - 1)
    ok = first <= last
    # +1 where a span starts, −1 after it ends (np.add.at's integer sums, by two bincounts)
    edges = np.bincount(first[ok], minlength=n + 1) - np.bincount(last[ok] + 1, minlength=n + 1)
    return edges[:n].cumsum() > 0


def background_sigma(history: F64, count: int, sigma_max_m: float = math.inf) -> F64:
    """σ of eq. 4 per bin: the standard deviation of the first ``count`` rows of the ring buffer (all of it
    once full); 0 with fewer than two values."""
    count = min(int(count), history.shape[0])
    if count < 2:
        return np.zeros(history.shape[1])
    sigma = history[:count].std(axis=0)
    return np.minimum(sigma, sigma_max_m) if math.isfinite(sigma_max_m) else sigma


def _fractional_bin(x: F64, y: F64, angle_min: float, angle_increment: float, n: int) -> F64:
    """Bearing of points as a fractional beam index. The bearing is wrapped around the middle of the field
    of view, so any field of view up to 360° and either sign of increment works."""
    half = 0.5 * angle_increment * (n - 1)
    rel = np.arctan2(y, x) - (angle_min + half)
    rel = (rel + np.pi) % (2.0 * np.pi) - np.pi
    return (rel + half) / angle_increment


# --------------------------------------------------------------------------- eq. 2, 3


def propagate_background(r_back: F64, bearings: F64, delta: F64,
                         trig: tuple[F64, F64] | None = None) -> F64:
    """eq. 2 (and eq. 1 for scan points): the background points ``[r_back, φ]`` of frame k-1 as (n, 2)
    Cartesian points in the laser frame of frame k.

    ``delta`` = (x, y, θ) is the pose of the laser at k in the laser frame at k-1 (the frame-to-frame motion,
    odometry refined by ICP). A point p of k-1 is ``R(θ)ᵀ (p - t)`` at k: eq. 2's ``R p + T`` with
    ``R = R(θ)ᵀ`` and ``T = -R(θ)ᵀ t``. ``trig`` = (cos φ, sin φ) if already known.
    """
    cos_b, sin_b = trig if trig is not None else (np.cos(bearings), np.sin(bearings))
    c, s, dx, dy = _motion_terms(delta)
    px = r_back * cos_b - dx
    py = r_back * sin_b - dy
    return column_pairs(c * px + s * py, -s * px + c * py)


def _motion_terms(delta: F64) -> tuple[F64 | float, F64 | float, F64 | float, F64 | float]:
    """cos θ, sin θ, x, y of a motion (3,), or of one motion per bin (n, 3) (deskew.py, ``bin_motion``)."""
    d = np.asarray(delta, dtype=np.float64)
    if d.ndim == 1:
        return math.cos(float(d[2])), math.sin(float(d[2])), float(d[0]), float(d[1])
    return np.cos(d[:, 2]), np.sin(d[:, 2]), d[:, 0], d[:, 1]


def rebin_by_bearing(points: F64, n: int, angle_min: float, angle_increment: float,
                     max_range_m: float = math.inf, connect_m: float = 0.0,
                     max_fill_bins: int = 32) -> tuple[F64, I64]:
    """eq. 3: put Cartesian points (m, 2) back into the n bins of a scanner whose beam l points at
    ``angle_min + l·angle_increment`` (the increment may be negative). Returns ``r`` (n,), the range of the
    nearest candidate of each bin (NaN: none), and ``source`` (n,), the index of the point it came from
    (-1: none). Ranges beyond ``max_range_m`` are clipped to it (free space up to the range limit).

    With ``connect_m > 0`` consecutive points (i, i+1) closer than ``connect_m`` are one surface: each bin
    whose beam passes between them also gets a range interpolated between theirs (linear in bearing; at
    most ``max_fill_bins`` bins per pair; source: the nearer end).
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    x, y = pts[:, 0], pts[:, 1]
    r = np.hypot(x, y)
    f = _fractional_bin(x, y, angle_min, angle_increment, n)
    cand_bin = np.rint(f).astype(np.int64)
    cand_r = r
    cand_src = np.arange(pts.shape[0], dtype=np.int64)
    if connect_m > 0.0 and pts.shape[0] > 1:
        dx, dy = x[1:] - x[:-1], y[1:] - y[:-1]  # np.diff's subtractions
        fa, fb = f[:-1], f[1:]
        lo = np.ceil(np.minimum(fa, fb))
        span = np.floor(np.maximum(fa, fb)) - lo + 1.0
        pair = ((span >= 1.0) & (span <= max_fill_bins)
                & (dx * dx + dy * dy < connect_m * connect_m)).nonzero()[0]
        if pair.size:
            width = span[pair].astype(np.int64)  # bins of each pair, ≥ 1
            if int(width.max()) == 1:  # at most one bin between neighbours
                rep, bins = pair, lo[pair]
            else:  # pair p fills bins lo_p, lo_p + 1, …, lo_p + width_p − 1, the pairs in order
                rep = np.repeat(pair, width)
                first = np.cumsum(width) - width  # where each pair's bins start in rep
                bins = lo[rep] + (np.arange(rep.size) - np.repeat(first, width))
            r_a, r_b = r[rep], r[rep + 1]
            t = (bins - fa[rep]) / (fb[rep] - fa[rep])  # span >= 1 means fa != fb
            cand_bin = np.concatenate([cand_bin, bins.astype(np.int64)])
            cand_r = np.concatenate([cand_r, r_a + t * (r_b - r_a)])
            cand_src = np.concatenate([cand_src, np.where(r_a <= r_b, rep, rep + 1)])
    ok = (cand_bin >= 0) & (cand_bin < n)
    cb, cr, cs = cand_bin[ok], cand_r[ok], cand_src[ok]
    best = np.full(n, np.inf)
    np.minimum.at(best, cb, cr)
    source = np.full(n, -1, dtype=np.int64)
    win = cr == best[cb]
    source[cb[win]] = cs[win]
    out = np.minimum(best, max_range_m)
    out[source < 0] = np.nan
    return out, source


def observed_free(ranges: F64, bearings: F64, delta: F64, r_back_prev: F64, angle_min: float,
                  angle_increment: float, margin_m: float, sigma_prev: F64 | None = None,
                  stable_sigma_m: float = math.inf, trig: tuple[F64, F64] | None = None,
                  margin_bins: int = 0) -> B:
    """Which current readings lie where frame k-1 saw free space: the point of beam l, moved into the laser
    frame of k-1 (``delta`` = pose of laser k in laser k-1), is more than ``margin_m`` nearer than the
    background of k-1 on both beams whose bearings bracket it there. Points outside the field of view of k-1
    were not observed (False). With ``sigma_prev`` (σ per bin of k-1), a place counts as not seen free only
    where the surface there was stable (σ ≤ ``stable_sigma_m`` on one of the two beams); a changing surface
    (a moving object in the background) does not hide motion. With ``margin_bins`` > 0 the place must have
    been seen free on every beam within that many bins beside the two: the bearing of a point moved into k-1
    is only as good as the motion estimate, and at a depth edge (a wall end, a door frame, a chair leg) one
    bin too far is the far wall, "seen free", so the edge itself would read as occupation of free space."""
    n = r_back_prev.shape[0]
    cos_b, sin_b = trig if trig is not None else (np.cos(bearings), np.sin(bearings))
    c, s, dx, dy = _motion_terms(delta)
    x, y = ranges * cos_b, ranges * sin_b
    px, py = c * x - s * y + dx, s * x + c * y + dy
    f = _fractional_bin(px, py, angle_min, angle_increment, n)
    near = np.rint(f)
    f = np.where(np.abs(f - near) < 1e-6, near, f)  # on a beam (up to rounding): that beam alone
    lo, hi = np.floor(f).astype(np.int64), np.ceil(f).astype(np.int64)
    inside = (lo >= 0) & (hi <= n - 1)
    lo, hi = np.minimum(np.maximum(lo, 0), n - 1), np.minimum(np.maximum(hi, 0), n - 1)
    prev = r_back_prev
    if margin_bins > 0:  # the nearest background within margin_bins of each bin (NaN: unknown, not a surface)
        prev = running_minimum(np.where(np.isfinite(prev), prev, np.inf), margin_bins)
    reach = np.minimum(prev[lo], prev[hi])
    free = inside & (np.hypot(px, py) < reach - margin_m)
    if sigma_prev is not None:
        free |= inside & (np.minimum(sigma_prev[lo], sigma_prev[hi]) > stable_sigma_m)
    return free


def running_minimum(values: F64, half: int) -> F64:
    """The minimum of ``values`` (n,) over the bins i − half … i + half of each bin i, the end values repeated
    beyond both ends (scipy.ndimage's ``minimum_filter1d(values, 2·half + 1, mode="nearest")``, without
    importing scipy.ndimage into the background)."""
    v = np.asarray(values, dtype=np.float64)
    if half <= 0 or v.size == 0:
        return v.copy()
    padded = np.concatenate([np.full(half, v[0]), v, np.full(half, v[-1])])
    return np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1).min(axis=1)


def bearing_margin_bins(config: FreeSpaceParams, rotation: float, angle_increment: float) -> int:
    """Bins of bearing error allowed when asking whether frame k-1 saw a place free (:func:`observed_free`):
    ``bearing_margin_deg`` plus ``bearing_margin_turn`` of this frame's rotation (rad), in beams."""
    margin = math.radians(config.bearing_margin_deg) + config.bearing_margin_turn * abs(rotation)
    return int(math.ceil(margin / abs(angle_increment) - 1e-9)) if margin > 0.0 else 0


# --------------------------------------------------------------------------- eq. 4, 6


def update_background(r_prior: F64, w_prior: I32, ranges: F64, no_return: B, sigma: F64, frozen: B,
                      config: BackgroundParams, max_range_m: float, unobserved: B | None = None,
                      prior_free: B | None = None, kept: B | None = None) -> tuple[F64, I32, B, NDArray[np.int8], B]:
    """eq. 4 (background ranges) and eq. 6 (weights) for one frame.

    ``r_prior`` r*(k|k-1) (NaN = unknown bin), ``w_prior`` the propagated weights, ``ranges`` r(k) cleaned by
    :func:`clean_ranges` (no return = ``max_range_m``), ``no_return`` the beams without a return, ``sigma``
    σ per bin, ``frozen`` bins occluded by verified targets (their weights keep their value). Returns
    ``(r_back, weight, moving, case, refreshed)``:

    - case 1, r* - δ - σ ≤ r < r* + δ + σ (consistent): r_back = r if r ≥ r*, else
      r* + ``follow_nearer`` (r - r*) (module docstring, "Slow approach"); w = min(w + 1, w_max);
    - case 2, r ≥ r* + δ + σ (space now free): r_back = r, w = w_max;
    - case 3, r < r* - δ - σ (something in front: moving, eq. 5): r_back = r*, w = max(w - 1, w_min); a bin
      whose weight is then w_min takes the current reading (the refresh of section I.C);
    - unknown bins take r with weight ``w_init`` (``w_no_return`` if r is a no return).

    Weak evidence, handled like case 3 for the weight but never moving (r_back = r*, w - 1, refresh at
    w_min): a no return where case 2 would apply (a dropout behind a surface), and a return within δ + σ of
    the range limit in a bin that was free (something coming into range is not yet a surface).

    ``unobserved`` (optional, see :func:`observed_free`) marks readings where frame k-1 had not seen free
    space; a case 3 reading there is case 4 (revealed): the bin takes r with weight ``w_init``, not moving.
    ``prior_free`` (optional) marks bins whose background is a no return (for the range-limit rule).
    ``kept`` (optional) marks bins that keep their last free range (module docstring): their weights are held
    as in frozen bins (no refresh), and nothing else of the freeze applies to them.
    """
    # verified targets (eq. 6 freeze): σ capped, so a target the background history had once absorbed (σ
    # grown by its own past ranges) is still nearer than the surface behind it
    sigma = np.where(frozen, np.minimum(sigma, config.verified.frozen_sigma_max_m), sigma)
    tol = config.attenuation.delta_m + sigma
    known = np.isfinite(r_prior)  # comparisons with NaN are False: unknown bins fall in no case
    nearer = ranges < r_prior - tol
    farther = ranges >= r_prior + tol
    consistent = known & ~nearer & ~farther
    if unobserved is not None:
        unobserved = unobserved & ~frozen  # behind a verified target the reading is the target, not structure
        revealed = nearer & unobserved
        nearer &= ~unobserved
    else:
        revealed = np.zeros_like(nearer)
    # weak evidence: a dropout behind a surface; a first return at the range limit where all was free
    weak = farther & no_return
    if prior_free is not None:
        weak |= consistent & ~no_return & prior_free
    w_prev = w_prior.astype(np.int32)
    w = np.where(farther, config.attenuation.w_max, np.minimum(w_prev + 1, config.attenuation.w_max))  # case 2, case 1
    w = np.where(nearer | weak, np.maximum(w_prev - 1, config.attenuation.w_min), w)  # case 3
    fresh = ~known | revealed
    w = np.where(fresh, np.where(no_return, config.attenuation.w_no_return, config.attenuation.w_init), w)
    hold_w = frozen if kept is None else frozen | kept
    w = np.where(hold_w & ~fresh, w_prev, w).astype(np.int32)
    held = (nearer | weak) & ~(~hold_w & (w == config.attenuation.w_min))
    refreshed = (nearer | weak) & ~held
    r_back = np.where(held, r_prior, ranges)
    # a verified target in a bin the background knows nothing of (a hole of eq. 3, often a far wall seen at a
    # grazing angle behind it) is not learned either: the bin is free to the range limit, as behind a no return
    fresh_target = frozen & ~known & ~no_return
    r_back = np.where(fresh_target, max_range_m, r_back)
    w = np.where(fresh_target, config.attenuation.w_no_return, w).astype(np.int32)
    # a verified target nearer than the background is not followed either (case 1 nearer, frozen: r* held)
    r_back = np.where(frozen & consistent & (ranges < r_prior), r_prior, r_back)
    if config.slow_approach.follow_nearer < 1.0:  # case 1, nearer than the background: follow it slowly
        slow = consistent & ~held & (ranges < r_prior) & ~no_return & ~frozen
        r_back = np.where(slow, r_prior + config.slow_approach.follow_nearer * (ranges - r_prior), r_back)
    case = (consistent.astype(np.int8) * CASE_CONSISTENT + farther * np.int8(CASE_FARTHER)
            + nearer * np.int8(CASE_NEARER) + revealed * np.int8(CASE_REVEALED)).astype(np.int8)
    return r_back, w, nearer, case, refreshed


def remembered_places(bg: BackgroundMap, delta: F64, r: F64, no_return: B,
                      config: BackgroundParams) -> tuple[B, F64 | None, I32 | None, F64 | None]:
    """The last free range (module docstring, "Verified targets"), before eq. 4 of frame k: the remembered
    places of verified targets of frame k-1 moved into frame k (eq. 2 and eq. 3, as the background's own
    points; ``free_range`` the range of the target in each bin, NaN none), one scan older, and the bins whose
    reading ``r`` is still the target there (within ``free_range_tolerance_m``): they keep their weights.
    With ``free_range_moving`` also the gap behind each place (carried with its point), and a bin is kept
    only where its reading is still δ nearer than the free range behind the place (the place's range plus
    its gap): what stood behind the target (a box, a wall) is never the target."""
    hold = config.verified.free_range_frames
    n = bg.n
    if hold <= 0:
        return np.zeros(n, dtype=bool), None, None, None
    r_held = np.full(n, np.nan)
    age = np.full(n, FORGOTTEN, dtype=np.int32)
    gap = np.full(n, np.nan) if config.verified.free_range_moving else None
    if bg.free_range is not None and bg.free_age is not None and bg.trig is not None:
        idx = np.flatnonzero(np.isfinite(bg.free_range))
        if idx.size:
            bearings, cos_b, sin_b = bg.trig
            pts = propagate_background(bg.free_range[idx], bearings[idx], delta, (cos_b[idx], sin_b[idx]))
            # with free_range_moving a place lands only in the bins of its own points: a place interpolated
            # between two of them would make what stands between them (a table leg) the target
            connect = 0.0 if config.verified.free_range_moving else config.attenuation.rebin_connect_m
            r_held, src = rebin_by_bearing(pts, n, bg.angle_min, bg.angle_increment, bg.max_range_m,
                                           connect, config.attenuation.rebin_max_fill_bins)
            age = np.where(src >= 0, bg.free_age[idx][np.maximum(src, 0)] + 1, FORGOTTEN).astype(np.int32)
            r_held = np.where(age <= hold, r_held, np.nan)
            if gap is not None and bg.free_gap is not None:
                gap = np.where(src >= 0, bg.free_gap[idx][np.maximum(src, 0)], np.nan)
    with np.errstate(invalid="ignore"):
        kept = np.isfinite(r_held) & ~no_return & (np.abs(r - r_held) < config.verified.free_range_tolerance_m)
        if gap is not None:
            kept &= r < r_held + gap - config.attenuation.delta_m
    return kept, r_held, age, gap


def update_places(r_held: F64 | None, age: I32 | None, r: F64, no_return: B, frozen: B, proved: B,
                  case: NDArray[np.int8], config: BackgroundParams, kept: B | None = None,
                  gap: F64 | None = None, r_prior: F64 | None = None) -> tuple[F64 | None, I32 | None, F64 | None]:
    """The remembered places after eq. 4 of frame k: taken (age 0) where a proved verified target is nearer
    than the background (case 3 in a frozen bin), forgotten where the reading is farther than the place (the
    target left: what is behind it is seen); with ``free_range_moving``, renewed (age 0) where a proved
    verified target still reads its place (``kept``, from :func:`remembered_places`), at the range it reads
    now, the free range behind it (``gap``, taken from r*(k|k-1) ``r_prior``) unchanged."""
    if r_held is None or age is None:
        return None, None, None
    with np.errstate(invalid="ignore"):
        seen = no_return | (r >= r_held + config.verified.free_range_tolerance_m)
    r_held = np.where(seen, np.nan, r_held)
    place = frozen & proved & (case == CASE_NEARER)
    if gap is not None and kept is not None and r_prior is not None:
        # a proved target that is verified again where it still stands renews its places (held moving, below),
        # at the range it reads now (the place does not drift with the odometry), behind it the same free range
        renew = frozen & proved & kept & np.isfinite(r_held)
        age = np.where(renew, 0, age).astype(np.int32)
        gap = np.where(renew, r_held + gap - r, gap)
        r_held = np.where(renew, r, r_held)
        gap = np.where(place, r_prior - r, np.where(np.isfinite(r_held), gap, np.nan))
    r_held = np.where(place, r, r_held)
    age = np.where(place, 0, np.where(np.isfinite(r_held), age, FORGOTTEN)).astype(np.int32)
    return r_held, age, gap


# --------------------------------------------------------------------------- the map


def initialise_background(ranges: NDArray[np.floating], angle_min: float, angle_increment: float,
                          max_range_m: float, config: BackgroundParams) -> BackgroundMap:
    """A new map from the first scan: every bin takes its reading with weight w_init (w_no_return where
    the beam has no return); readings at or beyond ``max_range_m`` are no return."""
    raw = np.asarray(ranges, dtype=np.float64)
    r = clean_ranges(raw, max_range_m)
    n = r.shape[0]
    history = np.zeros((config.attenuation.sigma_window, n))
    history[0] = r
    has_return = returns_mask(raw, max_range_m)
    weight = np.where(has_return, config.attenuation.w_init, config.attenuation.w_no_return)
    return BackgroundMap(angle_min=float(angle_min), angle_increment=float(angle_increment),
                         max_range_m=float(max_range_m), r_back=r, weight=weight.astype(np.int32),
                         history=history, is_free=~has_return, sums=(r.copy(), r * r),
                         head=1 % config.attenuation.sigma_window, frames=1)


def attenuate_background(bg: BackgroundMap, ranges: NDArray[np.floating], delta: F64,
                         config: BackgroundParams, frozen: B | None = None,
                         veil: B | None = None, proved: B | None = None,
                         bin_delta: F64 | None = None) -> tuple[BackgroundMap, FrameResult]:
    """One frame of section I.B–C on map ``bg`` (frame k-1) with the scan ``ranges`` of frame k (raw: NaN,
    inf, ≤ 0 or beyond ``max_range_m`` are no return), taken after the laser moved by ``delta`` (pose of
    laser k in laser k-1). ``frozen`` (n,) marks bins occluded by verified targets. ``veil`` (n,) marks
    veiling points (scan_filters.py), never moving: where such a reading is nearer than the background, the
    bin keeps its range and weight. ``proved`` (n,) the frozen bins whose place is remembered (module
    docstring, "The last free range"; None: all frozen bins). ``bin_delta`` (n, 3): eq. 2's motion per bin
    where the beams of a scan are measured over its sweep (deskew.py; None: ``delta`` for every bin). Returns
    the map of frame k and what the frame found."""
    n = bg.n
    raw = np.asarray(ranges, dtype=np.float64)
    if raw.shape != (n,):
        raise ValueError(f"scan has shape {raw.shape}, the map {n} bins")
    max_range_m = bg.max_range_m
    has_return = returns_mask(raw, max_range_m)
    r = np.where(has_return, raw, max_range_m)
    no_return = ~has_return
    if bg.trig is None:
        bg.trig = beam_trig(n, bg.angle_min, bg.angle_increment)
    bearings, cos_b, sin_b = bg.trig
    trig = (cos_b, sin_b)
    # eq. 2 then eq. 3; weights travel with the background point they belong to
    per_bin = delta if bin_delta is None else bin_delta
    moved = propagate_background(bg.r_back, bearings, per_bin, trig)
    r_prior, source = rebin_by_bearing(moved, n, bg.angle_min, bg.angle_increment, max_range_m,
                                       config.attenuation.rebin_connect_m, config.attenuation.rebin_max_fill_bins)
    w_prior = np.where(source >= 0, bg.weight[source], config.attenuation.w_init).astype(np.int32)
    prior_free = None if bg.is_free is None else (source >= 0) & bg.is_free[source]
    count = min(bg.frames, config.attenuation.sigma_window)
    if bg.sums is None:
        filled = bg.history[:count]
        bg.sums = (filled.sum(axis=0), (filled * filled).sum(axis=0))
    s1, s2 = bg.sums
    if count >= 2:  # the same as background_sigma(bg.history, bg.frames), from running sums
        mean = s1 / count
        sigma = np.sqrt(np.maximum(s2 / count - mean * mean, 0.0))
        if math.isfinite(config.attenuation.sigma_max_m):
            sigma = np.minimum(sigma, config.attenuation.sigma_max_m)
    else:
        sigma = np.zeros(n)
    frozen_mask = np.zeros(n, dtype=bool) if frozen is None else np.asarray(frozen, dtype=bool)
    unobserved = None
    if config.free_space.enabled:
        # σ holds the bin's own history, and a turning laser sweeps each bin over other surfaces (at a depth
        # edge, the near and the far one): then it says nothing of whether the surface there was stable
        turning = abs(float(delta[2])) > math.radians(config.free_space.stable_sigma_max_turn_deg)
        unobserved = ~observed_free(r, bearings, per_bin, bg.r_back, bg.angle_min, bg.angle_increment,
                                    config.attenuation.delta_m, None if turning else sigma,
                                    config.free_space.reveal_stable_sigma_m, trig,
                                    bearing_margin_bins(config.free_space, float(delta[2]), bg.angle_increment))
        if config.free_space.near_surface_m > 0.0:
            surface = ~no_return & np.isfinite(r_prior)
            candidates = surface & (r < r_prior - config.attenuation.delta_m)
            if np.count_nonzero(candidates):
                unobserved |= near_background_surface(r, cos_b, sin_b, moved, bg, candidates,
                                                      config.free_space.near_surface_m,
                                                      config.free_space.near_surface_min_weight)
    remembered, free_range, free_age, free_gap = remembered_places(bg, delta, r, no_return, config)
    r_back, weight, moving, case, refreshed = update_background(r_prior, w_prior, r, no_return, sigma,
                                                                frozen_mask, config, max_range_m, unobserved,
                                                                prior_free, remembered)
    free_range, free_age, free_gap = update_places(free_range, free_age, r, no_return, frozen_mask,
                                                   frozen_mask if proved is None else proved & frozen_mask, case,
                                                   config, remembered, free_gap, r_prior)
    if config.verified.free_range_moving:  # the target still stands in front of the range it freed: moving
        moving = moving | remembered
    receding = np.zeros(n, dtype=bool)
    recession = None
    if math.isfinite(config.recession.threshold_m):
        prior_rec = np.zeros(n) if bg.recession is None else np.where(source >= 0, bg.recession[source], 0.0)
        receding, recession = receding_surfaces(r, r_prior, no_return, case == CASE_CONSISTENT, prior_rec, bearings,
                                                bg.angle_increment, config, veil, trig)
        moving = moving | receding
    if veil is not None and np.count_nonzero(veil):
        # a veiling point nearer than the background is on no surface; one farther than it still shows that
        # the space in front is free (a surface revealed behind a depth edge), and is taken as it reads
        keep = veil & np.isfinite(r_prior) & (r < r_prior)
        r_back = np.where(keep, r_prior, r_back)
        weight = np.where(keep, w_prior, weight).astype(np.int32)
        moving = moving & ~veil
        receding = receding & ~veil
        refreshed = refreshed & ~veil
    held = np.isfinite(r_prior) & (r_back == r_prior) & (r_back != r)
    is_free = np.where(held, False if prior_free is None else prior_free, no_return)
    is_free |= frozen_mask & ~np.isfinite(r_prior) & ~no_return  # a verified target's hole: free (eq. 4 above)
    history = bg.history.copy()
    old = history[bg.head] if bg.frames >= config.attenuation.sigma_window else 0.0  # the value leaving the window
    sums = (s1 + (r_back - old), s2 + (r_back * r_back - old * old))
    history[bg.head] = r_back
    nxt = BackgroundMap(angle_min=bg.angle_min, angle_increment=bg.angle_increment, max_range_m=max_range_m,
                        r_back=r_back, weight=weight, history=history, is_free=is_free, trig=bg.trig, sums=sums,
                        recession=recession, free_range=free_range, free_age=free_age, free_gap=free_gap,
                        head=(bg.head + 1) % config.attenuation.sigma_window,
                        frames=bg.frames + 1)
    counts = np.bincount(case, minlength=5)
    held = frozen_mask & np.isfinite(r_prior)
    result = FrameResult(
        moving=moving, case=case, sigma=sigma, r_prior=r_prior, w_prior=w_prior, refreshed=refreshed,
        frozen=held,
        counts={"unknown": int(counts[0]), "consistent": int(counts[1]), "farther": int(counts[2]),
                "nearer": int(counts[3]), "revealed": int(counts[4]), "refreshed": int(np.count_nonzero(refreshed)),
                "frozen": int(np.count_nonzero(held)), "receding": int(np.count_nonzero(receding)),
                "remembered": int(np.count_nonzero(remembered & ~frozen_mask))},
    )
    return nxt, result


# --------------------------------------------------------------------------- eq. 5


def moving_points(ranges: F64, bearings: F64, moving: B, pose: F64,
                  beam_pose: F64 | None = None) -> tuple[F64, I32]:
    """eq. 5: the points of the moving beams in absolute coordinates, for the laser pose (x_R, y_R, θ_R);
    with ``beam_pose`` (n, 3), each beam from the laser's pose at its own time, in the frame of ``pose``
    (deskew.py). Returns points (s, 2) and their beam indices (s,)."""
    beams = moving.nonzero()[0].astype(np.int32)
    r = np.asarray(ranges, dtype=np.float64)[beams]
    if beam_pose is None:
        a = bearings[beams] + float(pose[2])
        pts = column_pairs(r * np.cos(a) + float(pose[0]), r * np.sin(a) + float(pose[1]))
        return pts.reshape(-1, 2), beams
    q = np.asarray(beam_pose, dtype=np.float64)[beams]
    c, s = math.cos(float(pose[2])), math.sin(float(pose[2]))
    ox, oy = float(pose[0]) + c * q[:, 0] - s * q[:, 1], float(pose[1]) + s * q[:, 0] + c * q[:, 1]
    a = bearings[beams] + float(pose[2]) + q[:, 2]
    pts = column_pairs(r * np.cos(a) + ox, r * np.sin(a) + oy)
    return pts.reshape(-1, 2), beams
