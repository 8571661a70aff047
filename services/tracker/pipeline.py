"""The tracker stage (paper section IV): clusters of one scan in, tracks and verified clusters out.

One frame, in the order of the paper:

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

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common import schema
from services.tracker import imm, jpda, management, metrics, models


@dataclass
class TrackerConfig:
    imm: imm.IMMConfig = field(default_factory=imm.IMMConfig)
    jpda: jpda.JPDAConfig = field(default_factory=jpda.JPDAConfig)
    management: management.ManagementConfig = field(default_factory=management.ManagementConfig)
    #: K of eq. 10 (frames)
    nis_window: int = metrics.NIS_WINDOW
    nis_confidence: float = 0.95
    #: s; a larger (or non-positive) time step resets prediction
    max_dt: float = 1.0
    #: beams added on each side of a verified cluster's span in ``Verified.occluded``
    occlusion_margin_beams: int = 2
    #: a confirmed track verifies its most probable cluster only if that β is at least this
    verify_beta_min: float = 0.5
    #: split tracks into independent groups before enumerating joint events (False only for comparisons)
    split_groups: bool = True
    #: m; clusters with a coordinate beyond this are dropped as corrupt (counted in ``dropped_far``)
    max_coordinate: float = 1e5


class TrackerStage:
    """JPDA-IMM tracker; ``on_clusters`` once per scan, in stamp order."""

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config or TrackerConfig()
        self.tracks = management.empty_table(imm.N_MODES, self.config.management.confirm_n)
        self._next_id = 1
        self._last_stamp: float | None = None
        self._seq = 0
        self._nis = metrics.NisWindow(self.config.nis_window, self.config.nis_confidence)
        self._gamma = jpda.gate_threshold(self.config.jpda.p_gate)
        self._mu0 = np.asarray(self.config.imm.mu0, dtype=float) / np.sum(self.config.imm.mu0)
        self._stats: dict[str, int] = dict.fromkeys(
            ("dropped_nan", "dropped_far", "resets", "groups", "largest_group", "tracks", "confirmed", "deleted",
             "initiated", "approximate_groups", "initiation_refused", "nonfinite_tracks"), 0)

    @property
    def stats(self) -> dict[str, Any]:
        return dict(self._stats)

    # ------------------------------------------------------------------ steps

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
        return imm.with_measurement_prediction(x, P, cbar, self.config.imm)

    def _predict(self, dt: float | None) -> imm.Prediction:
        t = self.tracks
        if dt is not None and 0.0 < dt <= self.config.max_dt:
            return imm.predict(t.x, t.P, t.mu, dt, self.config.imm)
        if dt is not None:  # a time fault, counted whether or not there are tracks to reset
            self._stats["resets"] += 1
        return self._reset_prediction()

    # ------------------------------------------------------------------ one frame

    def on_clusters(self, msg: schema.Clusters) -> tuple[schema.Tracks, schema.Verified]:
        cfg = self.config
        cog = np.asarray(msg.cog, dtype=float).reshape(-1, 2)
        finite = np.isfinite(cog).all(axis=1)
        valid = finite & (np.abs(cog) <= cfg.max_coordinate).all(axis=1)
        self._stats["dropped_nan"] += int((~finite).sum())
        self._stats["dropped_far"] += int((finite & ~valid).sum())
        keep_idx = np.flatnonzero(valid)
        z = cog if keep_idx.size == cog.shape[0] else cog[keep_idx]
        cat_all = np.asarray(msg.category, dtype=np.int64).reshape(-1)
        dom_all = np.asarray(msg.dominant, dtype=bool).reshape(-1)
        votes = np.asarray(msg.votes, dtype=float).reshape(-1)
        n_cl = cog.shape[0]
        cat = cat_all[keep_idx] if cat_all.size == n_cl else np.full(z.shape[0], -1, np.int64)
        dom = dom_all[keep_idx] if dom_all.size == n_cl else np.zeros(z.shape[0], bool)
        cat_ok = management.category_is_acceptable(cat, dom, votes)
        mature = management.votes_mature(votes, cfg.management)

        stamp = float(msg.stamp)
        stamp_ok = bool(np.isfinite(stamp))
        dt: float | None = None  # first frame: nothing to predict
        if self._last_stamp is not None:
            dt = stamp - self._last_stamp if stamp_ok else float("nan")  # NaN resets
        if stamp_ok:
            self._last_stamp = stamp
        else:
            stamp = self._last_stamp if self._last_stamp is not None else 0.0

        table = self.tracks
        T, M = table.count, z.shape[0]
        pred = self._predict(dt)
        v, d2, lik = imm.innovations(pred, z)
        gated: np.ndarray = np.asarray((d2 <= self._gamma).any(axis=1))
        L = (pred.cbar[:, None, :] @ lik)[:, 0, :]  # Σ_j c̄_tj N_tjm
        jc = cfg.jpda
        ell = jc.p_detect * L / jc.clutter_density
        assoc = jpda.associate(ell, gated, 1.0 - jc.p_detect * jc.p_gate, jc, split=cfg.split_groups)
        beta = assoc.beta
        self._stats["groups"] = assoc.n_groups
        self._stats["largest_group"] = assoc.largest_group
        self._stats["approximate_groups"] += assoc.approximate_groups
        mu, beta_mode = imm.mode_association_probabilities(beta, pred.cbar, lik)
        x, P = imm.update_pda(pred, v, beta_mode)
        table.x, table.P, table.mu = x, P, mu
        xbar, Pbar = imm.combine(x, P, mu)

        # live metrics over confirmed tracks with a gated measurement (eq. 9–11)
        est = table.confirmed & gated.any(axis=1)
        rms, eps = metrics.frame_metrics(mu[est], beta_mode[est], v[est], pred.S[est])
        self._nis.add(eps[np.isfinite(eps)])
        nis, nis_lower, nis_upper = self._nis.value()

        # management
        mc = cfg.management
        hit = (1.0 - beta[:, 0]) >= mc.hit_beta
        best = beta[:, 1:].argmax(axis=1) if M else np.zeros(T, np.int64)
        best_beta = beta[np.arange(T), best + 1] if M else np.zeros(T)
        management.record_frame(table, hit, cat[best] if M else np.full(T, -1, np.int64),
                                cat_ok[best] if M else np.zeros(T, bool), z[best] if M else np.zeros((T, 2)))
        newly = management.confirmable(table, xbar, stamp, mature, mc)
        table.confirmed = table.confirmed | newly
        delete = management.to_delete(table, xbar, Pbar, mc)
        if delete.any():
            self._stats["nonfinite_tracks"] += int((~np.isfinite(xbar).all(axis=1)).sum())

        # Verified: most probable cluster of each confirmed track with a hit, each cluster once
        verifying = table.confirmed & hit & ~delete & (best_beta >= cfg.verify_beta_min)
        v_clusters = np.zeros(0, np.int32)
        v_ids = np.zeros(0, np.int32)
        occ = np.zeros((0, 2), np.int64)
        if verifying.any():
            v_tracks = np.flatnonzero(verifying)
            order = v_tracks[np.argsort(-best_beta[v_tracks], kind="stable")]
            _, first = np.unique(best[order], return_index=True)
            chosen = np.sort(order[first])
            v_clusters = keep_idx[best[chosen]].astype(np.int32)
            v_ids = table.ids[chosen].astype(np.int32)
            span = np.asarray(msg.beam_span, dtype=np.int64).reshape(-1, 2)
            if span.shape[0] == n_cl:
                occ = span[v_clusters]
                occ[:, 0] = np.maximum(occ[:, 0] - cfg.occlusion_margin_beams, 0)
                occ[:, 1] = occ[:, 1] + cfg.occlusion_margin_beams

        # deletion, then initiation from clusters nobody claims
        if delete.any():
            survivors = ~delete
            self._stats["deleted"] += int(delete.sum())
            table = table.select(survivors)
            xbar, Pbar = xbar[survivors], Pbar[survivors]
        assigned = beta[:, 1:].sum(axis=0) if T else np.zeros(M)
        new_idx = management.initiation_candidates(z, assigned, xbar[:, [models.IX, models.IY]], mc)
        room = max(mc.max_tracks - table.count, 0)
        if new_idx.size > room:  # a flood of clusters must not grow the track table without bound
            self._stats["initiation_refused"] += int(new_idx.size - room)
            new_idx = new_idx[:room]
        if new_idx.size:
            born = management.new_tracks(z[new_idx], self._next_id, stamp,
                                         self._mu0, cfg.imm.sigma_z, cat[new_idx], cat_ok[new_idx], mc)
            self._next_id += int(new_idx.size)
            self._stats["initiated"] += int(new_idx.size)
            bx, bP = born.x[:, 0], born.P[:, 0]  # all modes start equal
            table = table.extend(born)
            xbar, Pbar = np.concatenate([xbar, bx]), np.concatenate([Pbar, bP])
        self.tracks = table
        self._stats["tracks"] = table.count
        self._stats["confirmed"] = int(table.confirmed.sum())

        seq = self._seq
        self._seq += 1
        tracks_msg = schema.Tracks(
            robot=msg.robot, seq=seq, stamp=msg.stamp, scan_seq=msg.scan_seq,
            pose=np.asarray(msg.pose, dtype=float), ids=table.ids.astype(np.int32), state=xbar, cov=Pbar,
            mu=table.mu.copy(), category=management.frequent_category(table.categories).astype(np.int32),
            confirmed=table.confirmed.copy(), rms=rms, nis=nis, nis_lower=nis_lower, nis_upper=nis_upper)
        verified_msg = schema.Verified(robot=msg.robot, seq=seq, stamp=msg.stamp, scan_seq=msg.scan_seq,
                                       clusters=v_clusters, track_ids=v_ids, occluded=occ.astype(np.int32))
        return tracks_msg, verified_msg
