"""Heuristics added to the paper's background attenuation for real scenes (attenuation.py holds eq. 2–6):
the surfaces of the scan, the completion of a verified target's surface, the receding-target cue and the
near-surface veto.

- Verified targets (attenuation.py, "Verified targets"). eq. 4 may find only the few beams of a verified
  target where it is in front of the wall, at one edge, and lose the rest as it moves.
  :func:`complete_verified` therefore marks, inside the frozen bins only, the whole scan segment of a
  verified target as moving (the beams joined to an eq. 4 moving beam by a continuous surface, within
  ``completion_radius_m`` of one): the target's cluster is its whole visible surface, its centre of
  gravity is not pulled to one edge, and its span, and so the freeze, follows the whole target.
  Only free-standing segments are completed (:func:`free_standing`), so a target against a wall does not
  take the wall with it. It only extends eq. 4 moving beams; a verified span in which eq. 4 finds nothing
  stays empty, so a track cannot keep itself alive on static structure.
- Receding targets. A surface that moves away along the beams reads a little farther each scan (the
  paper's robot at 0.4 m/s: 3.2 cm), which eq. 4 takes as consistent background: a target that is in the
  background (in the first scan, or learned while it stood or while its track was lost) is never "nearer"
  while it drives away. Each bin therefore carries how far consistent farther readings have pushed its
  background, decayed by ``recession_decay`` a scan (it travels with the bin's point like the weight, and
  a case 2, 3, 4 or unknown reading clears it). A static surface only jitters (range noise, rebinning), a
  receding one accumulates: above ``recession_threshold_m`` the reading is moving, where the surface is
  not seen at a grazing angle (its incidence, from the neighbouring beams, within
  ``recession_max_incidence_deg``) and lies on a compact
  free-standing segment (:func:`free_standing`: at most ``target_max_extent_m`` long, the beams beside it
  at least ``target_jump_m`` farther) of which at least ``recession_min_fraction`` of the beams have been
  pushed back by half the threshold (the surface moved away as a whole), so that a stretch of wall, a
  surface beside a box corner or a few beams of a chair leg, whose background drifts with pose errors while
  the observer turns, are not. On a real robot it still marks some static structure as moving (what it
  costs: docs/evaluation.md). ``recession_threshold_m = inf`` switches it off (eq. 4 alone).
- Near-surface veto (``free_space.near_surface_m``, off by default): a nearer reading close to a background
  surface point of any bin is that surface, not occupation of free space (:func:`near_background_surface`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from common.blocks import row_blocks
from common.config import BackgroundParams

if TYPE_CHECKING:
    from services.background.attenuation import BackgroundMap

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
B = NDArray[np.bool_]


def scan_segments(ranges: F64, bearings: F64, gap_m: float) -> I64:
    """Segment index of every beam (n,): consecutive returns closer than ``gap_m`` share one; a no return
    (NaN) starts a new one."""
    r = np.asarray(ranges, dtype=np.float64)
    return _segments_of(r * np.cos(bearings), r * np.sin(bearings), gap_m)


def _segments_of(x: F64, y: F64, gap_m: float) -> I64:
    """:func:`scan_segments` of the beams' points (x, y): labels 0, 1, … in beam order, +1 at each gap."""
    out = np.zeros(x.shape[0], dtype=np.int64)
    if x.shape[0] > 1:
        np.cumsum(~(np.hypot(x[1:] - x[:-1], y[1:] - y[:-1]) < gap_m), out=out[1:])  # np.diff's subtractions
    return out


def free_standing(ranges: F64, bearings: F64, gap_m: float, max_extent_m: float, jump_m: float,
                  segment: I64 | None = None) -> B:
    """Beams on a compact free-standing surface: their scan segment (consecutive returns closer than
    ``gap_m``) spans at most ``max_extent_m`` end to end, and the beam beyond each end reads at least
    ``jump_m`` farther or has no return (an object in front of what is behind it, not a stretch of wall or a
    surface meeting a nearer one). ``ranges`` NaN for no return; ``segment`` (:func:`scan_segments`) if known."""
    r = np.asarray(ranges, dtype=np.float64)
    x, y = r * np.cos(bearings), r * np.sin(bearings)
    return _free_standing(r, x, y, _segments_of(x, y, gap_m) if segment is None else segment, max_extent_m,
                          jump_m)


def _free_standing(r: F64, x: F64, y: F64, segment: I64, max_extent_m: float, jump_m: float) -> B:
    """:func:`free_standing` of the beams' ranges r and points (x, y) with their segments (labels 0, 1, … in
    beam order, as :func:`scan_segments` gives them)."""
    n = r.shape[0]
    # the first beam of each segment (what np.unique(segment, return_index=True) gives for such labels)
    first = (segment[1:] != segment[:-1]).nonzero()[0] + 1 if n > 1 else np.zeros(0, np.int64)
    first = np.concatenate([np.zeros(min(n, 1), np.int64), first])
    last = np.concatenate([first[1:] - 1, [n - 1]])
    extent = np.hypot(x[last] - x[first], y[last] - y[first])
    before = np.where(first > 0, r[np.maximum(first - 1, 0)], np.nan)
    after = np.where(last < n - 1, r[np.minimum(last + 1, n - 1)], np.nan)
    # a segment at the edge of the scan cannot show its other side: not free-standing
    left_ok = (first > 0) & (np.isnan(before) | (before >= r[first] + jump_m))
    right_ok = (last < n - 1) & (np.isnan(after) | (after >= r[last] + jump_m))
    ok = np.isfinite(r[first]) & (extent <= max_extent_m) & left_ok & right_ok
    return np.asarray(ok[segment] & np.isfinite(r))


def complete_verified(moving: B, ranges: F64, bearings: F64, frozen: B | None, gap_m: float,
                      radius_m: float, max_extent_m: float = math.inf, jump_m: float = -math.inf,
                      trig: tuple[F64, F64] | None = None) -> B:
    """eq. 5's moving beams with the verified targets' surfaces completed (module docstring, "Verified
    targets"): a frozen beam becomes moving when its scan segment (consecutive returns closer than
    ``gap_m``) holds an eq. 4 moving frozen beam within ``radius_m`` of it and is free-standing
    (:func:`free_standing` with ``max_extent_m`` and ``jump_m``; the defaults accept any segment): a target
    against a wall or beside a nearer object is left as eq. 4 found it. ``ranges`` NaN for no return;
    ``trig`` = (cos φ, sin φ) of the bearings if already known."""
    if frozen is None or radius_m <= 0.0:
        return moving
    seeds = moving & frozen
    if not np.count_nonzero(seeds) or not np.count_nonzero(frozen & ~moving):
        return moving
    r = np.asarray(ranges, dtype=np.float64)
    cos_b, sin_b = trig if trig is not None else (np.cos(bearings), np.sin(bearings))
    x, y = r * cos_b, r * sin_b
    segment = _segments_of(x, y, gap_m)
    free = _free_standing(r, x, y, segment, max_extent_m, jump_m)
    cand = (frozen & ~moving & free).nonzero()[0]
    src = seeds.nonzero()[0]
    hit = np.zeros(cand.size, dtype=bool)
    for rows in row_blocks(cand.size, src.size):  # (candidates, seeds) in bounded blocks (common.blocks)
        c = cand[rows]
        same = segment[c][:, None] == segment[src][None, :]
        close = np.hypot(x[c][:, None] - x[src][None, :], y[c][:, None] - y[src][None, :]) < radius_m
        hit[rows] = (same & close).any(axis=1)
    out = moving.copy()
    out[cand[hit]] = True
    return out


def receding_surfaces(r: F64, r_prior: F64, no_return: B, consistent: B, prior_recession: F64, bearings: F64,
                      angle_increment: float, config: BackgroundParams, veil: B | None = None,
                      trig: tuple[F64, F64] | None = None) -> tuple[B, F64]:
    """The receding-target cue (module docstring) for one frame: which beams are moving because their surface
    has been pushed back consistently, and each bin's recession carried to the next frame. ``r`` the scan
    (no return = the range limit), ``r_prior`` r*(k|k-1), ``consistent`` the bins of eq. 4 case 1,
    ``prior_recession`` the recession propagated with the bins' points, ``veil`` the veiling points; ``trig`` =
    (cos φ, sin φ) of the bearings if already known."""
    rc = config.recession
    n = r.shape[0]
    # the surface's incidence from the neighbouring beams: |dr/dφ| / r = tan(angle to the surface normal)
    tan_incidence = np.full(n, np.inf)
    tan_incidence[1:-1] = np.abs(r[2:] - r[:-2]) / (2.0 * abs(angle_increment) * r[1:-1])
    facing = tan_incidence < math.tan(math.radians(rc.max_incidence_deg))
    pushed = consistent & ~no_return & (r > r_prior) & facing
    recession = np.where(consistent, rc.decay * prior_recession, 0.0)
    recession = recession + np.where(pushed, r - r_prior, 0.0)
    receding = pushed & (recession > rc.threshold_m)
    if np.count_nonzero(receding):
        clean = np.where(no_return, np.nan, r)
        if veil is not None:  # a veiling point does not cut its surface in two (it lies on an edge)
            clean = np.where(veil & np.isfinite(r_prior), r_prior, clean)
        cos_b, sin_b = trig if trig is not None else (np.cos(bearings), np.sin(bearings))
        x, y = clean * cos_b, clean * sin_b
        segment = _segments_of(x, y, config.surface.gap_m)
        receding &= _free_standing(clean, x, y, segment, config.surface.max_extent_m, config.surface.jump_m)
        # the surface moved away as a whole, not a few noisy beams of it: enough of its beams were pushed
        # back by at least half the threshold
        half = np.bincount(segment, recession > 0.5 * rc.threshold_m) / np.bincount(segment)
        receding &= half[segment] >= rc.min_fraction
    return receding, recession


def near_background_surface(r: F64, cos_b: F64, sin_b: F64, moved: F64, bg: BackgroundMap, candidates: B,
                            radius_m: float, min_weight: int = 1) -> B:
    """Readings (of ``candidates``) within ``radius_m`` of a propagated background surface point of any bin
    whose weight is at least ``min_weight``."""
    from common.kdtree import cKDTree

    surf = ~bg.is_free if bg.is_free is not None else np.ones(bg.n, dtype=bool)
    surf &= bg.weight >= min_weight
    pts = moved[surf & np.isfinite(moved).all(axis=1)]
    out = np.zeros(r.shape[0], dtype=bool)
    if pts.shape[0] == 0:
        return out
    idx = np.flatnonzero(candidates)
    q = np.stack([r[idx] * cos_b[idx], r[idx] * sin_b[idx]], axis=-1)
    d, _ = cKDTree(pts).query(q, k=1, distance_upper_bound=radius_m)
    out[idx] = np.isfinite(d)
    return out
