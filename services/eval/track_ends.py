"""Why the tracks of standing targets ended (docs/evaluation.md, "Targets that stand").

`python -m services.eval.track_ends SOURCE_OR_SUITE [--set K=V ...] [--json FILE]` runs each scenario as the
funnel does (services/eval/funnel.py) and, for every missed visible target-frame that the funnel calls
*absorbed, standing/slow* or *tentative, standing/slow* of a target tracked before, asks why the target's
last matched track ended. The tracker's deletions are watched (which rule deleted each track: its misses, the
merge with another confirmed track, its covariance) and, for the frames between the target's last match and
that deletion, what the funnel says of the target (why the track got no hit while it coasted). End causes:

- ``deleted coasting: <funnel cause>``: the track was deleted for its misses; the cause is the funnel's most
  frequent one in the frames it coasted (``absorbed, frozen``: the freeze held the weights but the bins had
  the target already; ``absorbed, standing/slow``: the freeze expired and the bins took it; ``occluded``;
  ``cluster rejected`` …; ``tracked by another``: a different track held it);
- ``deleted, merged`` / ``deleted, covariance``: the other deletion rules;
- each ``deleted coasting`` split by what the target did at the track's last hit: ``standing`` (slower than
  ``funnel.SLOW_MPS``), ``stopping`` (slower than that ``STOPPING_S`` later), ``moving`` (it stood later);
- ``track alive, off target``: the last matched track still exists (it drifted off or the target left it).

Diagnostic only: it wraps the tracker stage's ``delete`` to see what it deletes, and changes nothing.
"""

from __future__ import annotations

import contextlib
import json
import sys
from collections import Counter
from collections.abc import Iterator
from typing import Any

import numpy as np

from services.eval import funnel
from services.eval.scoring import clear_mot
from services.tracker import management, models

#: a target slower than funnel.SLOW_MPS this long after its track's last hit was stopping when it was lost (s)
STOPPING_S = 1.0
STANDING = ("absorbed, standing/slow", "tentative, standing/slow")


@contextlib.contextmanager
def watching_deletions(ends: dict[int, list[dict[str, Any]]], clock: list[float]) -> Iterator[None]:
    """Record, per deleted track id, the rule that deleted it and when (``clock``: the stamps of the frames so far)."""
    from services.tracker.pipeline import TrackerStage

    orig = TrackerStage.delete

    def wrapped(self: TrackerStage, delete: Any, xbar: Any, Pbar: Any) -> Any:
        t, mc = self.tracks, self.config.management
        if delete.any():
            speed = np.hypot(xbar[:, models.IVX], xbar[:, models.IVY])
            travel = management.travelled(t)
            standing = (speed < mc.standing_speed) & (travel >= mc.standing_min_travel_m)
            limit = np.where(t.confirmed, np.where(standing, mc.standing_max_misses, mc.confirmed_max_misses),
                             mc.tentative_max_misses)
            for k in np.flatnonzero(delete):
                m = int(t.misses[k])
                if m >= limit[k]:
                    rule = "misses"
                elif np.isfinite(xbar[k]).all() and Pbar[k, 0, 0] <= mc.max_position_std**2:
                    rule = "merged"
                else:
                    rule = "covariance"
                resumed = int(t.ids[k]) in ends  # its id was deleted before: a resumed track (re-acquisition)
                ends.setdefault(int(t.ids[k]), []).append({
                    "resumed": resumed, "stamp": clock[-1], "last_hit": clock[max(len(clock) - 1 - m, 0)],
                    "rule": rule, "confirmed": bool(t.confirmed[k]), "misses": m, "travelled": float(travel[k]),
                    "speed": float(speed[k])})
        return orig(self, delete, xbar, Pbar)

    TrackerStage.delete = wrapped  # type: ignore[method-assign]
    try:
        yield
    finally:
        TrackerStage.delete = orig  # type: ignore[method-assign]


def diagnose_source(source: str, sets: tuple[str, ...] = (), gate: float = 0.5) -> dict[str, Any]:
    """The end cause of the last track of every standing target missed after it was tracked."""
    ends: dict[int, list[dict[str, Any]]] = {}
    clock: list[float] = []
    src, log, per_frame = funnel.watched_run(source, sets, gate, watching_deletions(ends, clock), clock)
    vis = clear_mot(log.tracks, log.truth, gate, counting=log.visible)
    hyp = {(f, o): h for f, o, h in vis.matches}
    speeds = funnel.target_speeds(log)
    last: dict[int, tuple[float, int, float]] = {}  # target -> (stamp, track id, speed) of its last match
    history: dict[int, list[tuple[float, str]]] = {}  # target -> (stamp, funnel cause) of its missed frames
    last_hit_tracked: dict[int, bool] = {}
    pending: list[tuple[int, str, float, tuple[float, int, float]]] = []
    tspeed: dict[int, list[tuple[float, float]]] = {}  # target -> (stamp, speed) of every labelled frame
    for i, ft in enumerate(log.truth):
        pf = per_frame[i]
        bh = pf["beam_hit"]
        tr = log.tracks.get(ft.frame)
        cogs = log.cogs.get(ft.frame, np.zeros((0, 2)))
        for j, tid in enumerate(int(t) for t in ft.ids):
            hit_beams = np.flatnonzero(np.asarray(bh) == tid) if bh is not None else np.zeros(0, np.int64)
            h = hyp.get((ft.frame, tid))
            sp = speeds.get((i, tid), 0.0)
            tspeed.setdefault(tid, []).append((ft.stamp, sp))
            recently = tid in last and last[tid][0] >= ft.stamp - funnel.RECENT_S
            if h is not None:
                last[tid] = (ft.stamp, h, sp)
            if hit_beams.size:
                last_hit_tracked[tid] = h is not None
            if not log.visible[i][j] or h is not None:
                continue
            cause = funnel.classify(ft.xy[j], hit_beams, pf, tr, cogs, sp, gate, recently,
                                    last_hit_tracked.get(tid, False))
            history.setdefault(tid, []).append((ft.stamp, cause))
            if cause in STANDING and tid in last:
                pending.append((tid, cause, ft.stamp, last[tid]))
    totals: Counter[str] = Counter()
    by_miss: dict[str, Counter[str]] = {c: Counter() for c in STANDING}
    examples: dict[str, list[Any]] = {}

    def speed_at(tid: int, stamp: float) -> float:
        """The target's speed at the last labelled frame at or before ``stamp``."""
        seen = [v for s, v in tspeed.get(tid, []) if s <= stamp + 1e-6]
        return seen[-1] if seen else 0.0

    for tid, cause, stamp, (t_last, h, _) in pending:
        end = next((e for e in ends.get(h, []) if e["stamp"] >= t_last), None)  # the first end after its last match
        if end is None or end["stamp"] > stamp:
            kind = "track alive, off target"
        elif end["rule"] != "misses":
            kind = f"deleted, {end['rule']}"
        else:
            coast = Counter(c for s, c in history.get(tid, []) if end["last_hit"] < s <= end["stamp"])
            top = coast.most_common(1)[0][0] if coast else "tracked by another"
            if speed_at(tid, end["last_hit"]) < funnel.SLOW_MPS:
                moving = "standing"
            elif speed_at(tid, end["last_hit"] + STOPPING_S) < funnel.SLOW_MPS:
                moving = "stopping"
            else:
                moving = "moving"
            kind = f"deleted coasting, {moving}: " + ("occluded" if top.startswith("occluded") else top)
            if end["travelled"] < 1.0:
                kind += " (resumed, travelled < 1 m)" if end["resumed"] else " (travelled < 1 m)"
        totals[kind] += 1
        by_miss[cause][kind] += 1
        ex = examples.setdefault(kind, [])
        key = [tid, h, None if end is None else round(end["last_hit"], 2),
               None if end is None else round(end["stamp"], 2)]
        if key not in ex:
            ex.append(key)
    return {"source": source, "name": src.name, "ends": dict(totals),
            "by_miss": {k: dict(v) for k, v in by_miss.items()}, "examples": examples}


def main(argv: list[str] | None = None) -> int:
    from services.eval.suite import suite_sources

    a, sets = funnel.diagnostic_arguments("python -m services.eval.track_ends", __doc__ or "",
                                          "write the per-source rows and the totals here", argv)
    rows, total = [], Counter[str]()
    by_miss: dict[str, Counter[str]] = {c: Counter() for c in STANDING}
    for src in suite_sources(a.source):
        r = diagnose_source(src, sets, a.gate)
        rows.append(r)
        total.update(r["ends"])
        for c in STANDING:
            by_miss[c].update(r["by_miss"][c])
        print(f"{r['name']}: {r['ends']}", file=sys.stderr)
    n = max(sum(total.values()), 1)
    for k, v in total.most_common():
        print(f"  {k:60s} {v:6d} {100 * v / n:5.1f} %  "
              + " ".join(f"{by_miss[c].get(k, 0):6d}" for c in STANDING))
    if a.json:
        with open(a.json, "w", encoding="utf-8") as fh:
            json.dump({"total": dict(total), "by_miss": {k: dict(v) for k, v in by_miss.items()}, "rows": rows},
                      fh, indent=1, default=float)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
