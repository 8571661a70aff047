"""Where visible targets are lost: the cause of every missed visible target-frame of a scenario
(docs/evaluation.md, "Where visible targets are lost (the funnel)").

`python -m services.eval.funnel SOURCE_OR_SUITE [--set K=V ...] [--json FILE]` runs each scenario through the
in-process chain (services/eval/chain.py) and, besides the scoring of metrics.json, keeps what each stage
decided about the beams that hit each true target (the scenario's per-beam truth). A visible target-frame
(``mota_visible``'s: a beam hit the target within the last second) that CLEAR-MOT counts as a miss is given
the first stage that lost it, and why:

- ``occluded``: no beam hits it in this frame (it counts as visible for a second after its last hit); split
  by whether it was tracked when last hit (``occluded, track not held``) or not (``occluded, not tracked``);
- background (none of its beams is moving): ``veil filter`` (all its returns are veiling points),
  ``absorbed, frozen`` (eq. 4 case 1 although the bins are occluded by a verified target: the freeze did not
  hold the target out of the background), ``absorbed, standing/slow`` (case 1, the target slower than
  ``SLOW_MPS``), ``within delta of background`` (case 1 and less than δ in front of the background it is
  compared with: along a wall), ``within delta+sigma`` (case 1, σ widened the tolerance), ``revealed
  (free-space rule)`` (case 4), ``unknown bin (eq. 3 hole)`` and ``farther than background``;
- clustering: ``cluster rejected`` (moving beams on it, no kept cluster holds them: eq. 7, min points),
  ``merged`` (its cluster holds other objects' moving beams and its centre is off the target),
  ``centre off target, partly moving`` (fewer than half of its beams moving), ``centre off target`` (all
  beams moving, the centre of gravity of the seen surface beyond the gate: a cart's side);
- tracker: ``tentative, standing/slow`` and ``tentative`` (a tentative track within the gate, not yet
  confirmed), ``confirmed track off target`` (a confirmed track within twice the gate), ``track lost`` (no
  track, it was tracked within ``RECENT_S``), ``no track`` (none, not tracked recently);
- ``assignment``: a confirmed track within the gate, but CLEAR-MOT gave it to another target.

Each miss is also flagged ``after_track`` when the target had been matched before (at any earlier frame):
a target that was tracked and lost, not one never tracked yet. Diagnostic only: it wraps the background's
eq. 2–6 call to see its cases, and changes nothing the pipeline does.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.config import Params, add_params_arguments, load_params
from services.background import attenuation
from services.eval.scoring import RunLog, ScoringConfig, clear_mot

#: a target slower than this (m/s, over the last half second) is standing or slow
SLOW_MPS = 0.2
#: a target matched within this many seconds was "tracked recently" (``track lost`` rather than ``no track``)
RECENT_S = 2.0
SPEED_WINDOW_S = 0.5
#: the *absorbed, standing/slow* misses by the time since the target was last tracked (s)
SINCE_BINS = (("< 1 s", 1.0), ("1-5 s", 5.0), ("5-15 s", 15.0), ("> 15 s", np.inf), ("never", np.nan))

CAUSES = ("occluded, track not held", "occluded, not tracked", "veil filter", "absorbed, frozen",
          "absorbed, standing/slow", "within delta of background", "within delta+sigma",
          "revealed (free-space rule)", "unknown bin (eq. 3 hole)", "farther than background", "cluster rejected",
          "merged", "centre off target, partly moving", "centre off target", "tentative, standing/slow",
          "tentative", "confirmed track off target", "track lost", "no track", "assignment")
STAGE = {c: s for s, cs in (("occlusion", CAUSES[:2]), ("background", CAUSES[2:10]), ("clustering", CAUSES[10:14]),
                            ("tracker", CAUSES[14:19]), ("assignment", CAUSES[19:]))
         for c in cs}


@dataclass
class BeamFrame:
    """What the background decided about each beam of one frame."""

    case: NDArray[np.int8]
    frozen: NDArray[np.bool_]
    veil: NDArray[np.bool_]
    gap: NDArray[np.float64]  # r*(k|k-1) − r: how far in front of the background it was compared with
    tol: NDArray[np.float64]  # δ + σ
    delta: float  # δ


@dataclass
class Recorder:
    frames: list[BeamFrame] = field(default_factory=list)

    @contextlib.contextmanager
    def watching(self) -> Iterator[None]:
        """Wrap the background stage's call of :func:`attenuation.attenuate_background` (diagnostic only)."""
        import services.background.pipeline as bp

        orig = bp.attenuate_background

        def wrapped(bg: Any, ranges: Any, delta: Any, config: Any, frozen: Any = None, veil: Any = None,
                    proved: Any = None, bin_delta: Any = None) -> Any:
            nxt, res = orig(bg, ranges, delta, config, frozen, veil, proved, bin_delta)
            n = res.case.shape[0]
            r = attenuation.clean_ranges(np.asarray(ranges, float), bg.max_range_m)
            sigma = res.sigma
            if frozen is not None:
                sigma = np.where(frozen, np.minimum(sigma, config.verified.frozen_sigma_max_m), sigma)
            self.frames.append(BeamFrame(res.case.copy(), np.zeros(n, bool) if frozen is None else frozen.copy(),
                                         np.zeros(n, bool) if veil is None else veil.copy(),
                                         res.r_prior - r, config.attenuation.delta_m + sigma,
                                         config.attenuation.delta_m))
            return nxt, res

        bp.attenuate_background = wrapped
        try:
            yield
        finally:
            bp.attenuate_background = orig


def target_speeds(log: RunLog) -> dict[tuple[int, int], float]:
    """(labelled-frame index, target id) -> speed over the last SPEED_WINDOW_S (m/s)."""
    hist: dict[int, list[tuple[float, NDArray[np.float64]]]] = {}
    out: dict[tuple[int, int], float] = {}
    for i, ft in enumerate(log.truth):
        for tid, xy in zip(ft.ids, ft.xy, strict=True):
            h = hist.setdefault(int(tid), [])
            h.append((ft.stamp, xy))
            while len(h) > 1 and h[0][0] < ft.stamp - SPEED_WINDOW_S:
                h.pop(0)
            dt = h[-1][0] - h[0][0]
            out[(i, int(tid))] = float(np.hypot(*(h[-1][1] - h[0][1])) / dt) if dt > 0 else 0.0
    return out


def watched_run(source: str, sets: tuple[str, ...], gate: float,
                watch: contextlib.AbstractContextManager[Any] | None = None,
                clock: list[float] | None = None) -> tuple[Any, RunLog, list[dict[str, Any]]]:
    """Run one scenario through the in-process chain with the background's eq. 2–6 call watched (and ``watch``
    around it too): the source, its RunLog and, per labelled frame (aligned with ``log.truth``), what the
    classification reads. ``clock`` gets each scan's stamp while its step runs (kept for the scans that gave
    an output)."""
    from services.eval.chain import Chain
    from services.eval.run import source_params
    from services.eval.sources import open_source

    src = open_source(source, robot="eval", limits=load_params(sets=sets).limits)
    params: Params = source_params(src, sets=sets)
    log = RunLog(funnel_gate_m=gate)
    rec = Recorder()
    chain = Chain("eval", params)
    per_frame: list[dict[str, Any]] = []
    with rec.watching(), watch if watch is not None else contextlib.nullcontext():
        for f in src.frames:
            n_before = len(rec.frames)
            if clock is not None:
                clock.append(float(f.stamp))
            out = chain.step(f.scan, f.odom)
            if out is None:
                if clock is not None:
                    clock.pop()
                continue
            log.add(f.frame, f.stamp, tracks=out.tracks, moving=out.moving, clusters=out.clusters,
                    verified=out.verified, targets=f.targets, true_pose=f.true_pose, beam_hit=f.beam_hit)
            if f.targets is not None:
                per_frame.append({"bf": rec.frames[-1] if len(rec.frames) > n_before else None,
                                  "moving": np.asarray(out.moving.moving, bool), "beam_hit": f.beam_hit,
                                  "spans": np.asarray(out.clusters.beam_span).reshape(-1, 2)})
    return src, log, per_frame


def diagnose_source(source: str, sets: tuple[str, ...] = (), gate: float = 0.5) -> dict[str, Any]:
    """Run one scenario and classify each missed visible target-frame (module docstring)."""
    src, log, per_frame = watched_run(source, sets, gate)
    cfg = ScoringConfig(gate_m=gate)
    vis = clear_mot(log.tracks, log.truth, gate, counting=log.visible)
    matched = {(f, o) for f, o, _ in vis.matches}
    last_match: dict[int, float] = {}
    speeds = target_speeds(log)
    causes: dict[str, Counter[str]] = {}
    after: Counter[str] = Counter()
    last_hit_tracked: dict[int, bool] = {}
    ever_matched: set[int] = set()
    by_target: dict[str, Counter[str]] = {}
    absorbed_since: Counter[str] = Counter()
    for i, ft in enumerate(log.truth):
        pf = per_frame[i]
        bh = pf["beam_hit"]
        tr = log.tracks.get(ft.frame)
        cogs = log.cogs.get(ft.frame, np.zeros((0, 2)))
        for j, tid in enumerate(int(t) for t in ft.ids):
            kind = ft.kinds[j]
            hit_beams = np.flatnonzero(np.asarray(bh) == tid) if bh is not None else np.zeros(0, np.int64)
            is_matched = (ft.frame, tid) in matched
            recently = last_match.get(tid, -np.inf) >= ft.stamp - RECENT_S
            if is_matched:
                last_match[tid] = ft.stamp
                ever_matched.add(tid)
            if hit_beams.size:
                last_hit_tracked[tid] = is_matched
            if not log.visible[i][j] or is_matched:
                continue
            cause = classify(ft.xy[j], hit_beams, pf, tr, cogs, speeds.get((i, tid), 0.0), gate, recently,
                             last_hit_tracked.get(tid, False))
            causes.setdefault(kind, Counter())[cause] += 1
            by_target.setdefault(str(tid), Counter())[cause] += 1
            if tid in ever_matched:
                after[cause] += 1
            if cause == "absorbed, standing/slow":  # how long since the target was last tracked
                since = ft.stamp - last_match[tid] if tid in last_match else np.nan
                absorbed_since[next((k for k, hi in SINCE_BINS if since < hi), "never")] += 1
    metrics = log.metrics(cfg, scenario=src.has_static_truth, rate_hz=src.rate_hz)
    return {"source": source, "name": src.name, "mota_visible": metrics.get("mota_visible"),
            "counts": metrics.get("mot_counts_visible"), "causes": {k: dict(v) for k, v in causes.items()},
            "after_track": dict(after), "absorbed_since_tracked": dict(absorbed_since),
            "by_target": {k: dict(v) for k, v in by_target.items()},
            "false_tracks_per_min": metrics.get("false_tracks_per_min")}


def classify(xy: NDArray[np.float64], hit_beams: NDArray[np.int64], pf: dict[str, Any], tr: Any,
             cogs: NDArray[np.float64], speed: float, gate: float, recently: bool, tracked_at_last_hit: bool) -> str:
    """The first stage that lost one missed visible target-frame, and why (module docstring)."""
    if hit_beams.size == 0:
        return "occluded, track not held" if tracked_at_last_hit else "occluded, not tracked"
    moving = pf["moving"]
    bf: BeamFrame | None = pf["bf"]
    mv = hit_beams[moving[hit_beams]]
    if mv.size == 0:
        if bf is None:
            return "unknown bin (eq. 3 hole)"
        b = hit_beams[~bf.veil[hit_beams]]
        if b.size == 0:
            return "veil filter"
        case = np.bincount(bf.case[b], minlength=5)
        top = int(case.argmax())
        if top == attenuation.CASE_CONSISTENT:
            cb = b[bf.case[b] == attenuation.CASE_CONSISTENT]
            if bf.frozen[cb].mean() >= 0.5:
                return "absorbed, frozen"
            if speed < SLOW_MPS:
                return "absorbed, standing/slow"
            gap = np.nanmedian(bf.gap[cb])
            return "within delta of background" if gap < bf.delta else "within delta+sigma"
        return {attenuation.CASE_REVEALED: "revealed (free-space rule)", attenuation.CASE_UNKNOWN:
                "unknown bin (eq. 3 hole)", attenuation.CASE_FARTHER: "farther than background"}.get(
            top, "farther than background")
    near_cog = len(cogs) and bool((np.hypot(*(cogs - xy).T) < gate).any())
    if not near_cog:
        spans = pf["spans"]
        inside = ((mv[:, None] >= spans[None, :, 0]) & (mv[:, None] <= spans[None, :, 1])).any(axis=0) \
            if len(spans) else np.zeros(0, bool)
        if not inside.any():
            return "cluster rejected"
        bh = np.asarray(pf["beam_hit"])
        for s in spans[inside]:
            beams = np.arange(s[0], s[1] + 1)
            beams = beams[moving[beams]]
            if (bh[beams] != bh[mv[0]]).any():
                return "merged"
        return "centre off target, partly moving" if mv.size < 0.5 * hit_beams.size else "centre off target"
    if tr is not None and len(tr.ids):
        d = np.hypot(*(tr.xy - xy).T)
        if (d[~tr.confirmed] < gate).any():
            return "tentative, standing/slow" if speed < SLOW_MPS else "tentative"
        if (d[tr.confirmed] < gate).any():
            return "assignment"
        if (d[tr.confirmed] < 2 * gate).any():
            return "confirmed track off target"
    return "track lost" if recently else "no track"


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    total: Counter[str] = Counter()
    by_kind: dict[str, Counter[str]] = {}
    after: Counter[str] = Counter()
    counts: Counter[str] = Counter()
    since: Counter[str] = Counter()
    for r in rows:
        since.update(r.get("absorbed_since_tracked", {}))
        for kind, c in r["causes"].items():
            total.update(c)
            by_kind.setdefault(kind, Counter()).update(c)
        after.update(r["after_track"])
        counts.update(r["counts"] or {})
    misses = sum(total.values())
    stages: Counter[str] = Counter()
    for c, v in total.items():
        stages[STAGE[c]] += v
    return {"misses": misses, "visible_target_frames": counts.get("objects", 0), "mot_misses": counts.get("misses", 0),
            "causes": dict(total.most_common()), "stages": dict(stages.most_common()),
            "after_track": dict(after.most_common()),
            "absorbed_since_tracked": {k: since.get(k, 0) for k, _ in SINCE_BINS},
            "by_kind": {k: dict(v.most_common()) for k, v in by_kind.items()}}


def print_table(s: dict[str, Any], file: Any = sys.stdout) -> None:
    m = max(s["misses"], 1)
    print(f"missed visible target-frames: {s['misses']} of {s['visible_target_frames']} "
          f"(CLEAR-MOT misses {s['mot_misses']})", file=file)
    for st, v in s["stages"].items():
        print(f"  stage {st:12s} {v:7d}  {100 * v / m:5.1f} %", file=file)
    kinds = sorted(s["by_kind"])
    print(f"  {'cause':36s} {'all':>7s} {'share':>6s} {'tracked before':>14s} " + " ".join(f"{k:>7s}" for k in kinds),
          file=file)
    for c in CAUSES:
        v = s["causes"].get(c, 0)
        if not v:
            continue
        per = " ".join(f"{s['by_kind'][k].get(c, 0):7d}" for k in kinds)
        print(f"  {c:36s} {v:7d} {100 * v / m:5.1f}% {s['after_track'].get(c, 0):14d} {per}", file=file)
    print("  absorbed, standing/slow, by the time since last tracked: "
          + ", ".join(f"{k} {v}" for k, v in s["absorbed_since_tracked"].items()), file=file)


def diagnostic_arguments(prog: str, doc: str, json_help: str, argv: list[str] | None
                         ) -> tuple[argparse.Namespace, tuple[str, ...]]:
    """The command line of a suite diagnostic (this one, track_ends): SOURCE, --gate, --json and the parameter
    tree's options; the arguments and the ``--set`` overrides."""
    p = argparse.ArgumentParser(prog=prog, description=doc.split("\n")[0])
    p.add_argument("source", help="a scenario, a folder of them, a list file or a comma-separated list")
    p.add_argument("--gate", type=float, default=0.5)
    p.add_argument("--json", default=None, help=json_help)
    add_params_arguments(p)
    a = p.parse_args(argv)
    return a, tuple(a.set_params or ())


def main(argv: list[str] | None = None) -> int:
    from services.eval.suite import suite_sources

    a, sets = diagnostic_arguments("python -m services.eval.funnel", __doc__ or "",
                                   "write the per-source rows and the summary here", argv)
    rows = []
    for src in suite_sources(a.source):
        r = diagnose_source(src, sets, a.gate)
        rows.append(r)
        misses = sum(sum(c.values()) for c in r["causes"].values())
        print(f"{r['name']}: MOTA vis. {r['mota_visible']}, misses {misses}", file=sys.stderr)
    s = summarise(rows)
    print_table(s)
    if a.json:
        with open(a.json, "w", encoding="utf-8") as fh:
            json.dump({"summary": s, "rows": rows}, fh, indent=1, default=float)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
