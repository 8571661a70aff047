"""The tracker stage (paper section IV): clusters of one scan in, tracks and verified clusters out.

One frame, in the order of the paper, once the frame is taken: a duplicated or late frame (by its
``scan_seq``: common/scan_order.py) is dropped before anything, counted in ``dropped_duplicate`` /
``dropped_late``, and gives no output (``on_clusters`` returns None), so the tracks are untouched:

1. drop clusters whose centre of gravity is not finite, or absurdly far (counted);
2. IMM mixing and mode-matched prediction to this scan's stamp (dt from stamp differences; a dt ≤ 0 or
   > ``max_dt`` resets prediction: velocities and ω to zero, covariances and μ to their initial values,
   positions kept, no motion applied);
3. chi-square gating, independent groups, exact JPDA marginals on the centres of gravity (:mod:`jpda`),
   with the IMM mode-combined likelihood;
4. the IMM-JPDA coupling: mode probabilities and mode-conditioned β from the common marginals, mode-matched
   PDA updates, combination (:mod:`imm`);
5. live RMS (eq. 9) and time-averaged NIS (eq. 10–11) over confirmed tracks (:mod:`metrics`);
6. track management: hits, confirmation with M-of-N, speed limits and dominant categories, deletion,
   initiation of tentative tracks from unassociated clusters (:mod:`management`);
7. ``Verified``: per confirmed track with a hit, its most probable cluster (each cluster given to its most
   probable track) and that cluster's beam span widened by ``occlusion_margin_beams`` on both sides
   (the bearings the target occludes, for the background and the classifier; clipped at beam 0, the
   upper end may pass the last beam).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common import schema
from common.config import Params
from common.scan_order import DROPPED, ScanOrder
from common.scan_rate import ScanRate
from services.tracker import imm, jpda, management, measurement, metrics, models

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
B1 = NDArray[np.bool_]


@dataclass
class Measurements:
    """The usable clusters of one scan: centres of gravity z (M, 2), their index in the message, category
    and what the classifier's votes say of them (``schema.Clusters.evidence``)."""

    z: F64
    index: I64
    category: I64
    evidence: NDArray[np.int8]
    n_message: int  # clusters in the message, usable or not
    laser: F64  # (3,) the laser pose of the scan (absolute frame)
    var: F64  # (M,) σ² per axis of each centre of gravity (measurement.cog_variance)
    pose_sigma: F64  # (2,) σ of the scan's motion estimate (m, rad); zeros when unknown
    extent: F64  # (M,) extent of each cluster (measurement.cluster_geometry; NaN when R is constant)
    on_structure: B1  # (M,) on remembered static structure (Clusters.on_structure): starts and confirms no track


@dataclass
class FrameAssociation:
    """JPDA-IMM of one frame: β (T, M+1), the best cluster of each track, hits, and what eq. 9–11 need."""

    beta: F64
    best: I64  # (T,) most probable cluster of each track
    best_beta: F64  # (T,) its β
    hit: B1  # (T,) 1 − β_0 ≥ hit_beta
    gated: B1  # (T,) some cluster inside the gate
    mu: F64  # (T, r) mode probabilities after the update
    beta_mode: F64  # (T, r, M+1) mode-conditioned β
    v: F64  # (T, r, M, 2) innovations
    S: F64  # (T, r, 2, 2) innovation covariances
    d2_best: F64  # (T,) squared Mahalanobis distance of the best cluster (the mode it fits best)
    var_best: F64  # (T,) σ² of the best cluster for the track (σ²_tm of measurement.py)


class TrackerStage:
    """JPDA-IMM tracker; ``on_clusters`` once per scan, in stamp order."""

    def __init__(self, params: Params | None = None) -> None:
        self.params = params or Params()
        self.config = self.params.tracker
        self.tracks = management.empty_table(imm.N_MODES, self.config.management.confirmation.window)
        self._next_id = 1
        self._lost = management.LostTracks.empty()  # confirmed tracks deleted recently (re-acquisition)
        self._resumed: set[int] = set()  # ids of held tracks that resumed a lost one (Verified.tracked_kind)
        #: ids below this may be issued (None: any; the service sets it to what its state file reserved)
        self.id_stop: int | None = None
        self._last_stamp: float | None = None
        self._scan_rate = ScanRate()  # for the time base (management.at_scan_rate)
        self._seq = 0
        self.order = ScanOrder(self.params.limits.max_late_frames)
        self._nis = metrics.NisWindow(self.config.nis_window, self.config.nis_confidence)
        self._gamma = jpda.gate_threshold(self.config.jpda.p_gate)
        self._mu0 = np.asarray(self.config.imm.mu0, dtype=float) / np.sum(self.config.imm.mu0)
        self._stats: dict[str, int] = dict.fromkeys(
            ("dropped_nan", "dropped_far", "resets", "groups", "largest_group", "tracks", "confirmed", "deleted",
             "initiated", "approximate_groups", "initiation_refused", "nonfinite_tracks", "ids_unreserved",
             "resumed", "category_out_of_range"), 0)

    @property
    def next_id(self) -> int:
        """The id the next new track gets."""
        return self._next_id

    def set_ids(self, next_id: int, stop: int | None) -> None:
        """Issue ids from ``next_id`` on, below ``stop`` (services/tracker/track_ids.py: the ids reserved in
        the state file); a track that would need an id at or beyond ``stop`` is not initiated (counted in
        ``ids_unreserved``)."""
        self._next_id, self.id_stop = int(next_id), stop

    @property
    def stats(self) -> dict[str, Any]:
        return self._stats | self.order.stats

    # ------------------------------------------------------------------ one frame

    def on_clusters(self, msg: schema.Clusters) -> tuple[schema.Tracks, schema.Verified] | None:
        """Predict → gate and associate (JPDA) → update (IMM) → verify → confirm, delete, initiate; None for a
        duplicated or late frame (dropped, counted)."""
        schema.check_bounds(msg, self.params.limits)  # LimitError before any work
        if self.order.admit(msg.scan_seq, msg.stamp) in DROPPED:
            return None
        meas = self.measurements(msg)
        stamp, dt = self.time_step(float(msg.stamp))
        self.follow_scan_rate(dt)
        pred = self.predict(dt)
        assoc, xbar, Pbar = self.associate_and_update(pred, meas)
        rms, nis, nis_lower, nis_upper = self.live_metrics(assoc)
        delete = self.confirm(assoc, meas, xbar, Pbar, stamp)
        verified = self.verify(assoc, meas, delete, np.asarray(msg.beam_span, dtype=np.int64).reshape(-1, 2))
        xbar, Pbar = self.delete(delete, xbar, Pbar)
        xbar, Pbar = self.initiate(assoc, meas, xbar, Pbar, stamp)
        return self._messages(msg, stamp, xbar, Pbar, rms, nis, nis_lower, nis_upper, verified)

    # ------------------------------------------------------------------ the steps

    def measurements(self, msg: schema.Clusters) -> Measurements:
        """Centres of gravity that are finite and not absurdly far (the others are dropped, counted), with
        their categories; a message whose category arrays do not fit has none."""
        cog = np.asarray(msg.cog, dtype=float).reshape(-1, 2)
        n = cog.shape[0]
        # |x| ≤ max is False for NaN: the usual message, every centre finite and near, in one test
        inside = np.abs(cog) <= self.config.max_coordinate
        if np.count_nonzero(inside) == inside.size:
            keep = np.arange(n)
        else:
            finite = np.isfinite(cog).all(axis=1)
            valid = finite & (np.abs(cog) <= self.config.max_coordinate).all(axis=1)
            self._stats["dropped_nan"] += int(np.count_nonzero(~finite))
            self._stats["dropped_far"] += int(np.count_nonzero(finite & ~valid))
            keep = valid.nonzero()[0]
        z = cog if keep.size == n else cog.take(keep, axis=0)
        cat_all = np.asarray(msg.category, dtype=np.int64).reshape(-1)
        cat = cat_all[keep] if cat_all.size == n else np.full(z.shape[0], -1, np.int64)
        # A category outside the fleet view's bound is no category (the track's category count is as wide as
        # the largest category: one corrupt 2^31 − 1 would ask for gigabytes)
        bad = (cat < -1) | (cat >= self.params.limits.max_categories)
        if np.count_nonzero(bad):
            self._stats["category_out_of_range"] += int(np.count_nonzero(bad))
            cat = np.where(bad, -1, cat)
        ev_all = np.asarray(msg.evidence if msg.evidence is not None else (), dtype=np.int8).reshape(-1)
        ev = ev_all[keep] if ev_all.size == n else np.full(z.shape[0], schema.UNFAMILIAR, np.int8)
        sigma = np.zeros(2) if msg.pose_sigma is None else np.asarray(msg.pose_sigma, dtype=float).reshape(2)
        laser = np.asarray(msg.pose, dtype=float).reshape(3)
        sigma = np.where(np.isfinite(sigma), sigma, 0.0)
        var, extent = self.cog_variance(msg, cog, laser, sigma)
        on_all = np.asarray(msg.on_structure if msg.on_structure is not None else (), dtype=bool).reshape(-1)
        on = on_all[keep] if on_all.size == n else np.zeros(z.shape[0], bool)
        if keep.size != n:
            var, extent = var[keep], extent[keep]
        return Measurements(z, keep, cat, ev, n, laser, var, sigma, extent, on)

    def cog_variance(self, msg: schema.Clusters, cog: F64, laser: F64, pose_sigma: F64) -> tuple[F64, F64]:
        """σ² per axis of each cluster's centre of gravity (services/tracker/measurement.py) and its extent,
        (q,) each; σ_z² and NaN for all when the model is constant or the message's offsets do not fit its
        clusters."""
        cfg, n = self.config.measurement, cog.shape[0]
        if not cfg.per_cluster and cfg.sigma_dextent == 0.0:
            return np.full(n, self.config.imm.sigma_z**2), np.full(n, np.nan)
        offsets = np.asarray(msg.offsets, dtype=np.int64).reshape(-1)
        points = np.asarray(msg.points, dtype=float).reshape(-1, 2)
        fits = offsets.size == n + 1 and (n == 0 or (offsets[0] == 0 and offsets[-1] == points.shape[0]
                                                     and not np.count_nonzero(offsets[1:] < offsets[:-1])))
        if not fits:
            return np.full(n, self.config.imm.sigma_z**2), np.full(n, np.nan)
        count, extent, rng = measurement.cluster_geometry(points, offsets, cog, laser[:2])
        if not cfg.per_cluster:
            return np.full(n, self.config.imm.sigma_z**2), extent
        var = measurement.cog_variance(count, extent, rng, cfg, pose_sigma)
        return np.where(np.isfinite(var), var, self.config.imm.sigma_z**2), extent

    def time_step(self, stamp: float) -> tuple[float, float | None]:
        """This scan's stamp (the last good one if it is not finite) and dt since the last scan (None on the
        first; NaN, which resets prediction, for a non-finite stamp)."""
        stamp_ok = math.isfinite(stamp)
        dt: float | None = None
        if self._last_stamp is not None:
            dt = stamp - self._last_stamp if stamp_ok else float("nan")
        if stamp_ok:
            self._last_stamp = stamp
        else:
            stamp = self._last_stamp if self._last_stamp is not None else 0.0
        return stamp, dt

    def follow_scan_rate(self, dt: float | None) -> None:
        """With a time base (``management.timebase_hz``), the management rules at the scan rate measured
        (common/scan_rate.py), and the track windows resized with them (management.py, "Time base")."""
        base = self.params.tracker.management
        if base.timebase_hz <= 0.0:
            return
        rate = self._scan_rate.update(dt)
        if rate is None:
            return
        mc = management.at_scan_rate(base, rate)
        self.config = self.config.model_copy(update={"management": mc})
        self.tracks = management.with_window(self.tracks, mc.confirmation.window)

    def predict(self, dt: float | None) -> imm.Prediction:
        """IMM mixing and mode-matched prediction by dt; a dt ≤ 0 or > ``max_dt`` resets prediction."""
        t = self.tracks
        if dt is not None and 0.0 < dt <= self.config.max_dt:
            return imm.predict(t.x, t.P, t.mu, dt, self.config.imm, self._track_var(t.meas_var))
        if dt is not None:  # a time fault, counted whether or not there are tracks to reset
            self._stats["resets"] += 1
        return self._reset_prediction()

    def _reset_prediction(self) -> imm.Prediction:
        t = self.tracks
        x = t.x.copy()
        x[:, :, [models.IVX, models.IVY, models.IW]] = 0.0
        P = management.initial_covariance(t.count, self.config.imm.sigma_z, self.config.management)
        P[:, [models.IX, models.IY], [models.IX, models.IY]] = np.maximum(
            P[:, [models.IX, models.IY], [models.IX, models.IY]],
            t.P[:, :, [models.IX, models.IY], [models.IX, models.IY]].max(axis=1))
        P = np.repeat(P[:, None], imm.N_MODES, axis=1)
        cbar = np.broadcast_to(self._mu0, t.mu.shape).copy()
        return imm.with_measurement_prediction(x, P, cbar, self.config.imm, self._track_var(t.meas_var))

    def _track_var(self, var: F64) -> F64 | None:
        """The tracks' σ² for :func:`imm.measurement_noise` (None: the constant σ_z², one cached R)."""
        return var if self.config.measurement.per_cluster else None

    def associate_and_update(self, pred: imm.Prediction, meas: Measurements
                             ) -> tuple[FrameAssociation, F64, F64]:
        """χ² gating, JPDA marginals over independent groups with the IMM mode-combined likelihood, then the
        IMM-JPDA coupling and mode-matched PDA updates; returns the association and the combined estimates."""
        cfg, table, z = self.config, self.tracks, meas.z
        T, M = table.count, z.shape[0]
        v, d2, lik = imm.innovations(pred, z)
        change = self._extent_change(meas)
        # σ²_tm (T, M) of every pair; with R = σ_z² I each cluster's own σ² (var_best reads it per track)
        var_tm = meas.var[None, :] + change if cfg.measurement.per_cluster else None
        if var_tm is not None and cfg.measurement.from_best and M and T:
            pred, (v, d2, lik) = self._noise_of_best(pred, z, var_tm)
        gated_pairs: B1 = np.asarray(np.asarray(d2 <= self._gamma).any(axis=1))  # (T, M): some mode gates it
        L = imm.combined_likelihood(pred.cbar, lik)  # Σ_j c̄_tj N_tjm
        jc = cfg.jpda
        ell = jc.p_detect * L / jc.clutter_density
        result = jpda.associate(ell, gated_pairs, 1.0 - jc.p_detect * jc.p_gate, jc, split=cfg.split_groups)
        beta = result.beta
        self._stats["groups"] = result.n_groups
        self._stats["largest_group"] = result.largest_group
        self._stats["approximate_groups"] += result.approximate_groups
        mu, beta_mode = imm.mode_association_probabilities(beta, pred.cbar, lik, L)
        x, P = imm.update_pda(pred, v, beta_mode)
        table.x, table.P, table.mu = x, P, mu
        xbar, Pbar = imm.combine(x, P, mu)
        rows = np.arange(T)
        best = beta[:, 1:].argmax(axis=1) if M else np.zeros(T, np.int64)
        best_beta = beta[rows, best + 1] if M else np.zeros(T)
        hit = (1.0 - beta[:, 0]) >= cfg.management.hit_beta
        gated = np.asarray(gated_pairs.any(axis=1))
        if cfg.measurement.swing_only and M and T:
            change = np.where(measurement.reverses(meas.extent, table.extent, table.extent_change), change, 0.0)
        d2_best = self._d2_confirmation(pred, v, d2, best, change) if M else np.full(T, np.nan)
        if not M:
            var_best = np.full(T, cfg.imm.sigma_z**2)
        else:
            var_best = meas.var[best] if var_tm is None else var_tm[rows, best]
        assoc = FrameAssociation(beta, best, best_beta, np.asarray(hit), gated, mu, beta_mode, v, pred.S, d2_best,
                                 var_best)
        return assoc, xbar, Pbar

    def _extent_change(self, meas: Measurements) -> F64:
        """The term of σ²_tm (T, M) that the change of extent gives every cluster for every track
        (measurement.extent_change_variance); zeros without it."""
        cfg = self.config.measurement
        if cfg.sigma_dextent > 0.0:
            return measurement.extent_change_variance(meas.extent, self.tracks.extent, cfg)
        return np.zeros((self.tracks.count, meas.z.shape[0]))

    def _d2_confirmation(self, pred: imm.Prediction, v: F64, d2: F64, best: I64, change: F64) -> F64:
        """d² of each track's best cluster (the mode it fits best) for confirmation's ``max_mean_d2``
        (measurement.py): with the R the filter used when ``confirm_in_model`` or when R is the constant σ_z²
        I, else with R = (σ_z² + the change term of that cluster for that track) I, whatever R the filter
        used."""
        T = v.shape[0]
        cfg = self.config.measurement
        if (not cfg.per_cluster and cfg.sigma_dextent == 0.0) or (cfg.per_cluster and cfg.confirm_in_model):
            return np.asarray(d2.min(axis=1)[np.arange(T), best])
        var = self.config.imm.sigma_z**2 + change[np.arange(T), best]
        _, S0 = imm.predict_measurement(pred.x, pred.P, imm.measurement_noise(self.config.imm, var)[:, None])
        Sinv, _ = imm.inv2(S0)
        vb = v[np.arange(T), :, best]  # (T, r, 2)
        return np.asarray(np.einsum("tja,tjab,tjb->tj", vb, Sinv, vb).min(axis=1))

    def _noise_of_best(self, pred: imm.Prediction, z: F64, var_tm: F64
                          ) -> tuple[imm.Prediction, tuple[F64, F64, F64]]:
        """The prediction with each track's R from this frame's cluster that fits it best (smallest d² over
        the modes, inside the gate, each pair with its own σ²_tm of ``var_tm`` (T, M); a track with none keeps
        the R of its latest hit), and its innovations."""
        xy = slice(models.IX, models.IY + 1, models.IY - models.IX)
        HPH = pred.P[..., xy, xy]  # (T, r, 2, 2)
        v = z[None, None, :, :] - pred.zhat[:, :, None, :]  # (T, r, M, 2)
        a = HPH[:, :, None, 0, 0] + var_tm[:, None, :]
        c = HPH[:, :, None, 1, 1] + var_tm[:, None, :]
        b = HPH[:, :, None, 0, 1]
        pair_d2 = (c * v[..., 0] ** 2 - 2.0 * b * v[..., 0] * v[..., 1] + a * v[..., 1] ** 2) / (a * c - b * b)
        d2_min = pair_d2.min(axis=1)  # (T, M)
        rows = np.arange(d2_min.shape[0])
        best = d2_min.argmin(axis=1)
        inside = d2_min[rows, best] <= self._gamma
        track_var = np.where(inside, var_tm[rows, best], self.tracks.meas_var)
        pred = imm.with_measurement_prediction(pred.x, pred.P, pred.cbar, self.config.imm, track_var)
        return pred, imm.innovations(pred, z)

    def live_metrics(self, assoc: FrameAssociation) -> tuple[float, float, float, float]:
        """RMS prediction error (eq. 9) and time-averaged NIS with its band (eq. 10–11) over the confirmed
        tracks with a gated measurement."""
        a = assoc
        est = (self.tracks.confirmed & a.gated).nonzero()[0]  # the rows once, for the four arrays
        rms, eps = metrics.frame_metrics(a.mu.take(est, axis=0), a.beta_mode.take(est, axis=0), a.v.take(est, axis=0),
                                         a.S.take(est, axis=0))
        self._nis.add(eps[np.isfinite(eps)])
        nis, lower, upper = self._nis.value()
        return rms, nis, lower, upper

    def confirm(self, assoc: FrameAssociation, meas: Measurements, xbar: F64, Pbar: F64, stamp: float) -> B1:
        """Record the frame's hits and clusters, confirm tentative tracks (M-of-N graded by the category
        evidence, speed) and return the tracks to delete (management.py)."""
        table, mc, M, T = self.tracks, self.config.management, meas.z.shape[0], self.tracks.count
        best = assoc.best
        off_structure = management.off_structure(best, meas.on_structure)  # (T,) its best cluster is not marked
        management.record_frame(table, assoc.hit, meas.category[best] if M else np.full(T, -1, np.int64),
                                meas.evidence[best] if M else np.full(T, schema.UNFAMILIAR, np.int8),
                                meas.z.take(best, axis=0) if M else np.zeros((T, 2)), meas.pose_sigma,
                                assoc.var_best if M else None, assoc.d2_best,
                                meas.extent[best] if M else None, ~off_structure)
        near = management.lost_track_nearby(table, self._lost, stamp, mc)
        near_lost = near >= 0
        unmoving = near_lost  # confirmed without the motion rules (management.py, "Re-acquisition")
        if mc.reacquire.predicted and not mc.reacquire.predicted_standing:
            unmoving = management.lost_track_nearby(table, self._lost, stamp, mc, predicted=False) >= 0
        new = management.confirmable(table, xbar, stamp, meas.laser[:2], mc, unmoving)
        new &= off_structure
        if mc.structure_fraction < 1.0:
            new &= ~management.mostly_on_structure(table, mc.structure_fraction)
        resumed = new & near_lost
        if np.count_nonzero(resumed):  # the same target again: the lost track's id and birth, and it is no longer lost
            idx = resumed.nonzero()[0]
            _, first = np.unique(near[idx], return_index=True)
            later = np.setdiff1d(idx, idx[first])  # one lost track resumes once: the others wait a frame
            new[later] = resumed[later] = False
            src = np.maximum(near, 0)
            table.ids = np.where(resumed, self._lost.ids[src], table.ids)
            if self.config.management.reacquire.keep_birth:
                table.birth = np.where(resumed[:, None], self._lost.birth[src], table.birth)
            gone = np.isin(np.arange(self._lost.ids.size), near[resumed])
            self._lost = self._lost.select(~gone)
            self._stats["resumed"] += int(np.count_nonzero(resumed))
            self._resumed |= set(table.ids[resumed].tolist())
        table.confirmed = table.confirmed | new
        delete = management.to_delete(table, xbar, Pbar, mc)
        if mc.reacquire.within_s > 0.0:
            self._lost = management.remember_lost(self._lost, table, delete, stamp, mc, xbar)
        if np.count_nonzero(delete):
            self._stats["nonfinite_tracks"] += int(np.count_nonzero(~np.isfinite(xbar).all(axis=1)))
        return delete

    def verify(self, assoc: FrameAssociation, meas: Measurements, delete: B1, span: I64
               ) -> tuple[NDArray[np.int32], NDArray[np.int32], I64, NDArray[np.float32]]:
        """``Verified``: the most probable cluster of each confirmed track with a hit (each cluster given to
        its most probable track), the beams it occludes, widened by ``occlusion_margin_beams``, and how far
        its track has travelled (management.travelled)."""
        cfg, table = self.config, self.tracks
        verifying = table.confirmed & assoc.hit & ~delete & (assoc.best_beta >= cfg.verify_beta_min)
        clusters, ids, occ = np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros((0, 2), np.int64)
        travel = np.zeros(0, np.float32)
        if np.count_nonzero(verifying):
            tracks = verifying.nonzero()[0]
            order = tracks[(-assoc.best_beta[tracks]).argsort(kind="stable")]
            first: dict[int, int] = {}  # cluster → its most probable track (the first in that order)
            for t, c in zip(order.tolist(), assoc.best[order].tolist(), strict=True):
                first.setdefault(c, t)
            chosen = np.array(sorted(first.values()), dtype=np.int64)
            clusters = meas.index[assoc.best[chosen]].astype(np.int32)
            ids = table.ids[chosen].astype(np.int32)
            travel = management.travelled(table)[chosen].astype(np.float32)
            if span.shape[0] == meas.n_message:
                occ = span.take(clusters, axis=0)
                occ[:, 0] = np.maximum(occ[:, 0] - cfg.occlusion_margin_beams, 0)
                occ[:, 1] = occ[:, 1] + cfg.occlusion_margin_beams
        return clusters, ids, occ, travel

    def delete(self, delete: B1, xbar: F64, Pbar: F64) -> tuple[F64, F64]:
        """Drop the tracks management marked (their estimates with them)."""
        if np.count_nonzero(delete):
            survivors = (~delete).nonzero()[0]  # the rows once, for the table and both estimates
            self._stats["deleted"] += int(np.count_nonzero(delete))
            self.tracks = self.tracks.select(survivors)
            xbar, Pbar = xbar.take(survivors, axis=0), Pbar.take(survivors, axis=0)
        return xbar, Pbar

    def initiate(self, assoc: FrameAssociation, meas: Measurements, xbar: F64, Pbar: F64, stamp: float
                 ) -> tuple[F64, F64]:
        """Tentative tracks from the clusters no track claims (management.initiation_candidates), at most up
        to ``max_tracks`` (a flood of clusters must not grow the table without bound)."""
        mc, z = self.config.management, meas.z
        assigned = assoc.beta[:, 1:].sum(axis=0) if assoc.beta.shape[0] else np.zeros(z.shape[0])
        new_idx = management.initiation_candidates(z, assigned, xbar[:, models.IX:models.IY + 1:models.IY - models.IX],
                                                   mc)
        new_idx = new_idx[management.off_structure(new_idx, meas.on_structure)]
        room = max(mc.max_tracks - self.tracks.count, 0)
        if new_idx.size > room:
            self._stats["initiation_refused"] += int(new_idx.size - room)
            new_idx = new_idx[:room]
        ids_left = new_idx.size if self.id_stop is None else max(self.id_stop - self._next_id, 0)
        if new_idx.size > ids_left:  # no id is issued before it is reserved (durable)
            self._stats["ids_unreserved"] += int(new_idx.size - ids_left)
            new_idx = new_idx[:ids_left]
        if new_idx.size:
            born = management.new_tracks(z.take(new_idx, axis=0), self._next_id, stamp, self._mu0,
                                         self.config.imm.sigma_z,
                                         meas.category[new_idx], meas.evidence[new_idx], mc, meas.var[new_idx],
                                         meas.extent[new_idx])
            self._next_id += int(new_idx.size)
            self._stats["initiated"] += int(new_idx.size)
            self.tracks = self.tracks.extend(born)
            xbar, Pbar = np.concatenate([xbar, born.x[:, 0]]), np.concatenate([Pbar, born.P[:, 0]])  # modes equal
        return xbar, Pbar

    def tracked(self, xbar: F64, stamp: float) -> tuple[F64, NDArray[np.int8], NDArray[np.float32]]:
        """``Verified.tracked``: the position of every track held after this frame, then of the confirmed
        tracks lost lately (as many as fit in ``limits.max_tracks``), and what is known of each
        (``Verified.tracked_kind``, ``.tracked_travelled``)."""
        table, mc, cap = self.tracks, self.config.management, self.params.limits.max_tracks
        ids = table.ids.tolist()
        self._resumed &= set(ids)
        travel = management.travelled(table)
        proved = travel >= mc.reacquire.min_travel_m
        if self._resumed:
            proved |= np.array([i in self._resumed for i in ids], dtype=bool)  # np.isin's answer, by the set
        resuming = management.lost_track_nearby(table, self._lost, stamp, mc) >= 0
        kind = np.where(table.confirmed, np.where(proved, schema.TRACK_PROVED, schema.TRACK_CONFIRMED),
                        np.where(resuming, schema.TRACK_RESUMING, schema.TRACK_TENTATIVE))[:cap]
        held = xbar[:cap, models.IX:models.IY + 1:models.IY - models.IX]
        room = max(cap - held.shape[0], 0)
        lost = self._lost.xy[-room:] if room else np.zeros((0, 2))
        # each concatenation casts as astype would (same-kind casts: the same values), into a new array
        xy = np.concatenate([held, lost], dtype=np.float64)
        return (xy, np.concatenate([kind, np.full(lost.shape[0], schema.TRACK_LOST)], dtype=np.int8),
                np.concatenate([travel[:cap], np.full(lost.shape[0], np.nan)], dtype=np.float32))

    def _messages(self, msg: schema.Clusters, stamp: float, xbar: F64, Pbar: F64, rms: float, nis: float,
                  nis_lower: float, nis_upper: float,
                  verified: tuple[NDArray[np.int32], NDArray[np.int32], I64, NDArray[np.float32]]
                  ) -> tuple[schema.Tracks, schema.Verified]:
        table = self.tracks
        self._stats["tracks"] = table.count
        self._stats["confirmed"] = int(np.count_nonzero(table.confirmed))
        seq = self._seq
        self._seq += 1
        clusters, ids, occ, travel = verified
        tracks_msg = schema.Tracks(
            robot=msg.robot, seq=seq, stamp=stamp, scan_seq=msg.scan_seq,
            pose=np.asarray(msg.pose, dtype=float), ids=table.ids.astype(np.int32), state=xbar, cov=Pbar,
            mu=table.mu.copy(), category=management.frequent_category(table.categories).astype(np.int32),
            confirmed=table.confirmed.copy(), rms=rms, nis=nis, nis_lower=nis_lower, nis_upper=nis_upper)
        tracked, kind, tracked_travel = self.tracked(xbar, stamp)
        verified_msg = schema.Verified(robot=msg.robot, seq=seq, stamp=stamp, scan_seq=msg.scan_seq,
                                       clusters=clusters, track_ids=ids, occluded=occ.astype(np.int32),
                                       travelled=travel, tracked=tracked, tracked_kind=kind,
                                       tracked_travelled=tracked_travel)
        return tracks_msg, verified_msg
