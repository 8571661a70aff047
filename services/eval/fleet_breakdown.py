"""Where the fleet's model fails robot B (issue 18, docs/fleet.md "The breakdown"): for every pair of
``benefit --in-process``, robot B's confirmed tracks with A's model and alone, each with what the classifier
said of its hits when it was confirmed (the evidence, the categories, each category's origin, belief and
motion record in B's view), how far it travelled in its life, and for the first track of each kind, when its
target was first seen, when its track was born and when it was confirmed.

    python -m services.eval.fleet_breakdown --out DIR [--pairs A:B ...] [--params FILE] [--set K=V]

A false track here is a confirmed track never matched to a true target (``clear_mot``; it includes the few
that only ever stood on "unknown" targets, which the metric's ``false_tracks`` leaves out, so the counts can
be a little higher than ``benefit``'s).
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from common import jsonio, schema
from services.classifier.motion import seen_moving, seen_static
from services.eval.fleet import DEFAULT_PAIRS, FIRST_S, GATE_M, benefit_in_process

KIND = {schema.FAMILIAR: "familiar", schema.UNFAMILIAR: "unfamiliar", schema.OUTLIER: "outlier",
        schema.NOVEL: "novel", schema.STATIC: "static", schema.FLEET_MOVING: "fleet_moving",
        schema.FLEET_STATIC: "fleet_static", schema.FLEET_NOVEL: "fleet_novel"}


class TrackBook:
    """Every track of one run of B: birth, confirmation (with the classifier's word then), furthest travel."""

    def __init__(self, own: str) -> None:
        self.own = own
        self.tracks: dict[int, dict[str, Any]] = {}
        self.mot: Any = None

    def step(self, chain: Any, out: Any, frame: Any) -> None:
        from services.tracker import management

        table = chain.tracker.tracks
        if table.count == 0:
            return
        travel = management.travelled(table)
        mc = chain.params.tracker.management
        kinds = management.track_evidence(table, mc.confirmation.min_fraction)
        held = self._conditions(table, travel, kinds, mc, out)
        for i, tid in enumerate(table.ids.tolist()):
            t = self.tracks.setdefault(tid, {"birth_stamp": float(table.birth_stamp[i]), "max_travel_m": 0.0,
                                             "confirmed": None, "last_false": {}})
            t["max_travel_m"] = max(t["max_travel_m"], float(travel[i]))
            if t["confirmed"] is None:
                stamp = float(out.clusters.stamp)
                for name, ok in held.items():
                    if not ok[i]:
                        t["last_false"][name] = stamp
                t.setdefault("kinds", []).append((stamp, int(kinds[i])))
            if table.confirmed[i] and t["confirmed"] is None:
                conf = self._confirmation(chain, table, i, int(kinds[i]), float(travel[i]), frame)
                other = [st for st, k in t.pop("kinds", []) if k != int(kinds[i])]
                if other:
                    t["last_false"]["evidence"] = max(other)
                conf["bound_by"] = self._bound(t)
                t["confirmed"] = conf

    @staticmethod
    def _conditions(table: Any, travel: Any, kinds: Any, mc: Any, out: Any) -> dict[str, Any]:
        """Each confirmation condition of management.confirmable, per track, this frame: "hits" (the M of N of
        its kind's rule), "displacement" (that rule's min_displacement_m), "speed" (min_speed ≤ |v̂| ≤
        max_speed and d / age ≥ min_speed), "pose_error" (d ≥ pose_error_sigmas σ) and "d2" (max_mean_d2).
        (The evidence, in :meth:`step`: the track's kind is the one it is confirmed as.)"""
        from services.tracker import management, models

        conf = mc.confirmation
        rules = {schema.FAMILIAR: conf.familiar, schema.UNFAMILIAR: conf.unfamiliar, schema.NOVEL: conf.novel,
                 schema.OUTLIER: conf.outlier, schema.STATIC: conf.static, schema.FLEET_MOVING: conf.fleet_moving,
                 schema.FLEET_STATIC: conf.fleet_static, schema.FLEET_NOVEL: conf.fleet_novel}
        T = table.count
        m = np.array([rules[int(k)].m for k in kinds])
        n = np.array([rules[int(k)].n for k in kinds])
        disp = np.array([rules[int(k)].min_displacement_m for k in kinds])
        hits = np.array([table.hits[i, -n[i]:].sum() for i in range(T)])
        xbar = np.einsum("tr,trd->td", table.mu, table.x)
        speed = np.hypot(xbar[:, models.IVX], xbar[:, models.IVY])
        age = np.maximum(float(out.clusters.stamp) - table.birth_stamp, 1e-9)
        sigma = management.apparent_motion_sigma(table, np.asarray(out.clusters.pose, dtype=float)[:2])
        pose = travel >= mc.pose_error_sigmas * sigma if mc.pose_error_sigmas > 0 else np.ones(T, bool)
        seen = np.isfinite(table.d2)
        mean_d2 = np.where(seen, table.d2, 0.0).sum(axis=1) / np.maximum(seen.sum(axis=1), 1)
        return {"hits": hits >= m, "displacement": travel >= disp,
                "speed": (speed >= mc.min_speed) & (speed <= mc.max_speed) & (travel / age >= mc.min_speed),
                "pose_error": pose, "d2": mean_d2 <= mc.max_mean_d2}

    @staticmethod
    def _bound(t: dict[str, Any]) -> dict[str, Any]:
        """What held a track back longest: for each condition, the last time (s after its birth) it failed
        while tentative; the evidence counts as failing while the track's kind differed from the one it was
        confirmed as."""
        return {k: round(v - t["birth_stamp"], 3) for k, v in sorted(t["last_false"].items())}

    def _confirmation(self, chain: Any, table: Any, i: int, kind: int, travel: float, frame: Any) -> dict[str, Any]:
        view = chain.classifier.view()
        cfg = chain.params.classifier
        hit = table.hits[i]
        cats = table.categories[i][hit].tolist()
        ev = [KIND.get(int(e), str(int(e))) for e in table.evidence[i][hit]]
        votes = np.asarray(view.votes, dtype=float)
        motion = np.asarray(view.motion, dtype=float).reshape(-1, 2) if view.motion is not None else np.zeros((0, 2))
        moving = seen_moving(motion, cfg.motion) if len(motion) else np.zeros(0, bool)
        static = seen_static(motion, cfg.motion) if len(motion) else np.zeros(0, bool)
        top = Counter(c for c in cats if c >= 0).most_common(1)
        c = top[0][0] if top else -1
        info: dict[str, Any] = {"stamp": float(frame.stamp), "kind": KIND.get(kind, str(kind)), "hits": int(hit.sum()),
                                "travel_m": round(travel, 3), "categories": cats, "evidence": ev, "category": c}
        if 0 <= c < len(votes):
            info.update({"origin": "own" if view.origins[c] == self.own else "fleet", "vote": float(votes[c]),
                         "motion": motion[c].tolist() if c < len(motion) else None,
                         "unverified": float(view.unverified[c]) if c < len(view.unverified) else None,
                         "seen_moving": bool(moving[c]) if c < len(moving) else False,
                         "seen_static": bool(static[c]) if c < len(static) else False})
        else:
            info["origin"] = "none"
        return info

    def finish(self, log: Any) -> None:
        from services.eval.scoring import ScoringConfig

        self.mot = log.mot(ScoringConfig(gate_m=GATE_M))

    def split(self) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
        """Confirmed tracks: (false ones, true ones), each with its id."""
        matched = {h for _, _, h in self.mot.matches}
        false: list[dict[str, Any]] = []
        true: list[dict[str, Any]] = []
        for tid, t in sorted(self.tracks.items()):
            if t["confirmed"] is None:
                continue
            (true if tid in matched else false).append({"id": tid, **t})
        return false, true

    def first_tracks(self, targets: dict[str, Any], kinds: list[str]) -> dict[str, Any]:
        """For each kind, the target tracked soonest after it was first seen: first beam → track birth →
        confirmation (s), and the confirmation's hits and evidence."""
        first_match: dict[int, tuple[int, int]] = {}
        for f, oid, hid in self.mot.matches:
            if oid not in first_match or f < first_match[oid][0]:
                first_match[oid] = (f, hid)
        out: dict[str, Any] = {}
        for tid, t in targets.items():
            k = t["kind"]
            if k not in kinds or t["delay_s"] is None:
                continue
            if k in out and out[k]["delay_s"] <= t["delay_s"]:
                continue
            hid = first_match.get(int(tid), (0, -1))[1]
            tr = self.tracks.get(hid, {})
            conf = tr.get("confirmed") or {}
            seen = t["first_seen_s"]
            out[k] = {"target": tid, "delay_s": t["delay_s"],
                      "birth_after_s": round(tr["birth_stamp"] - seen, 3) if tr else None,
                      "confirm_after_birth_s": round(conf["stamp"] - tr["birth_stamp"], 3) if conf else None,
                      "hits": conf.get("hits"), "kind": conf.get("kind"), "origin": conf.get("origin"),
                      "bound_by": conf.get("bound_by"), "category": conf.get("category"),
                      "record": [conf.get("vote"), conf.get("motion"), conf.get("unverified")]}
        return out


    def report(self, result: dict[str, Any], kinds_a: list[str]) -> dict[str, Any]:
        """What goes into the run's ``breakdown`` (fleet.benefit_in_process)."""
        false, true = self.split()
        kinds = [k for k in kinds_a if k in result["first_tracked_delay_s"]]
        return {"false": false, "true": len(true), "false_by_kind": summarise(false),
                "false_max_travel_m": sorted(round(t["max_travel_m"], 2) for t in false),
                "true_max_travel_m": sorted(round(t["max_travel_m"], 2) for t in true),
                "false_verified_share": sorted(v for v in map(verified_share_at, false) if v is not None),
                "true_verified_share": sorted(v for v in map(verified_share_at, true) if v is not None),
                "first": self.first_tracks(result["targets"], kinds)}


def verified_share_at(track: dict[str, Any]) -> float | None:
    """The verified share (motion.py) of a confirmed track's most frequent category when it was confirmed, in
    the robot's view then (None: no category, or no record)."""
    c = track["confirmed"]
    m, u = c.get("motion"), c.get("unverified")
    if m is None or u is None or sum(m) + u <= 0:
        return None
    return round(sum(m) / (sum(m) + u), 3)


def summarise(false: list[dict[str, Any]]) -> dict[str, int]:
    """False tracks by (evidence of the track, origin of its most frequent category)."""
    return dict(sorted(Counter(f"{t['confirmed']['kind']}/{t['confirmed']['origin']}" for t in false).items()))


def breakdown(out: Path, pairs: list[str], sets: tuple[str, ...], params_files: tuple[str, ...],
              first_s: float = FIRST_S) -> dict[str, Any]:
    """``benefit_in_process`` with a :class:`TrackBook` on each of B's runs; the false tracks by kind, totalled."""
    result = benefit_in_process(out, pairs, sets, params_files, first_s, book=lambda: TrackBook("r2"))
    result["false_by_kind"] = {
        s: dict(sorted(sum((Counter(r[s]["breakdown"]["false_by_kind"]) for r in result["runs"]), Counter()).items()))
        for s in ("fleet", "alone")}
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.eval.fleet_breakdown", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--pairs", nargs="+", default=list(DEFAULT_PAIRS), metavar="A:B")
    p.add_argument("--first", type=float, default=FIRST_S)
    p.add_argument("--params", action="append", default=[], help="a parameter file (as benefit's)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args(argv)
    out: Path = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    result = breakdown(out, args.pairs, tuple(args.sets), tuple(args.params), args.first)
    (out / "breakdown.json").write_text(jsonio.dumps(result, indent=2) + "\n")
    print(jsonio.dumps({"summary": result["summary"], "false_by_kind": result["false_by_kind"]}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
