"""`artrack eval --suite DIR_OR_LIST --out DIR`: many sources, each with its own report folder as
`artrack eval` writes it (DIR/<name>/metrics.json, tracks.jsonl, …), run by a pool of processes (both
cores), plus DIR/suite.json and DIR/suite.md: a row per source and the suite's distribution.

The sources: a folder (every file in it that `artrack eval` takes: ``.toml``, ``.npz``, CARMEN logs,
``.mcap``; sorted by name), a text file of sources (one per line; blank lines and ``#`` comments skipped;
relative paths from the list's folder), or a comma-separated list; any source kind `artrack eval` takes,
bundled scenario names too. Each source runs exactly as `artrack eval SOURCE` would run it alone (the
same function, a fresh process state per source), so its results do not depend on the pool. A source
that fails is reported with its error and does not stop the others.

Per source (from its metrics.json, by name; "—" where a figure is absent, so older and newer metrics
both work): ``mota_visible``, ``false_tracks_per_min``, ``static_tracks_per_min``, ``motp_m``,
``id_switches``, ``tracks_confirmed``, and from ``time_to_track_s``: the median delay from first seen to
tracked over the targets that were tracked, the largest such delay over the targets that are not people
(robots, carts, discs: the new shapes), and how many targets were never tracked; ``nis.inside_fraction``
(two-sided band) and ``static_false_moving_rate``. Over the suite: the median and the 10th percentile of
MOTA (visible) and of the NIS figure, the median, 90th percentile and worst of the per-minute figures and
rates, MOTA (visible) pooled over all the suite's visible target-frames, and the confirmed tracks of the
static worlds (scenarios without targets).
"""

from __future__ import annotations

import math
import subprocess
import time
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from common import jsonio
from services.eval.sources import RECORDING_SUFFIXES, source_kind

ROOT = Path(__file__).resolve().parents[2]
SOURCE_SUFFIXES = (".toml", *RECORDING_SUFFIXES, ".mcap")
#: Processes of the pool: the machine's two cores.
DEFAULT_JOBS = 2
#: Kinds whose time to track counts as that of a new shape (the classifier's people are learned early).
NEW_SHAPE_KINDS = ("robot", "cart", "disc")


class SuiteError(ValueError):
    """A suite that cannot be run (no sources, an unreadable list)."""


# --------------------------------------------------------------------------- which sources


def _is_source(path: Path) -> bool:
    return path.is_file() and path.name.lower().endswith(SOURCE_SUFFIXES)


def suite_sources(spec: str) -> list[str]:
    """The sources of a suite: a folder, a list file or a comma-separated list (see the module docs)."""
    p = Path(spec)
    if p.is_dir():
        found = sorted(str(q) for q in p.iterdir() if _is_source(q))
        if not found:
            raise SuiteError(f"{spec}: no sources in this folder (want {', '.join(SOURCE_SUFFIXES)})")
        return found
    if "," in spec:
        out = [s.strip() for s in spec.split(",") if s.strip()]
    elif p.is_file() and not p.name.lower().endswith(SOURCE_SUFFIXES):
        try:
            lines = p.read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as exc:
            raise SuiteError(f"{spec}: cannot read the list of sources: {exc}") from None
        out = []
        for line in lines:
            s = line.split("#", 1)[0].strip()
            if s:
                q = Path(s)
                out.append(str(q if q.is_absolute() or "/" not in s and "." not in s else p.parent / q))
    else:
        out = [spec]
    if not out:
        raise SuiteError(f"{spec}: the list names no source")
    return out


def source_names(sources: list[str]) -> list[str]:
    """A report folder name per source: its file name without the source suffix (bundled scenarios:
    their name), made unique with -2, -3, …"""
    names: list[str] = []
    for s in sources:
        base = Path(s).name
        for suffix in sorted(SOURCE_SUFFIXES, key=len, reverse=True):
            if base.lower().endswith(suffix):
                base = base[: -len(suffix)]
                break
        name, k = base or "source", 2
        while name in names:
            name, k = f"{base}-{k}", k + 1
        names.append(name)
    return names


# --------------------------------------------------------------------------- one source


@dataclass(frozen=True)
class SuiteOptions:
    gate: float = 0.5
    figures: bool = True
    distributed: bool = False
    max_frames: int | None = None
    timeout: float | None = None
    robot: str = "eval"
    #: the parameter tree of every source (``--preset``, ``--params``, ``--set``), over what each source
    #: says of its own scanner (services/eval/run.py: source_params)
    preset: str | None = None
    params_files: tuple[str, ...] = ()
    sets: tuple[str, ...] = ()


def run_one(source: str, out: str, options: SuiteOptions) -> dict[str, Any]:
    """Evaluate one source as `artrack eval` does; its row of the suite (never raises)."""
    from services.eval.run import evaluate

    t0 = time.perf_counter()
    try:
        source_kind(source)
        metrics = evaluate(source, Path(out), distributed=options.distributed, gate=options.gate,
                           robot=options.robot, figures=options.figures, max_frames=options.max_frames,
                           timeout=options.timeout, preset=options.preset, params_files=options.params_files,
                           sets=options.sets, show_progress=False)  # the suite has its own bar
    except Exception as exc:  # reported in the suite; the other sources go on
        text = str(exc).strip().splitlines()
        return {"ok": False, "error": f"{type(exc).__name__}: {text[0] if text else ''}",
                "seconds": time.perf_counter() - t0}
    return {"ok": True, **source_row(metrics), "seconds": time.perf_counter() - t0}


def _number(v: Any) -> float | None:
    """A figure of metrics.json as a float: numbers as they are; a table by its main entry."""
    if isinstance(v, bool) or v is None:
        return None
    if isinstance(v, int | float):
        return float(v) if math.isfinite(float(v)) else None
    if isinstance(v, dict):
        for key in ("per_min", "value", "total", "either", "any"):
            if key in v:
                return _number(v[key])
    return None


def source_row(m: dict[str, Any]) -> dict[str, Any]:
    """The suite's figures of one source, from its metrics.json (absent figures are None)."""
    ttt = m.get("time_to_track_s") or {}
    delays = [(t.get("kind", ""), _number(t.get("delay_s"))) for t in ttt.values() if isinstance(t, dict)]
    tracked = [d for _, d in delays if d is not None]
    new_shape = [d for k, d in delays if k in NEW_SHAPE_KINDS and d is not None]
    true_targets = m.get("true_targets")
    return {
        "frames": m.get("frames"),
        "duration_s": _number(m.get("duration_s")),
        "mota_visible": _number(m.get("mota_visible")),
        "mota": _number(m.get("mota")),
        "false_tracks_per_min": _number(m.get("false_tracks_per_min")),
        "static_tracks_per_min": _number(m.get("static_tracks_per_min")),
        "motp_m": _number(m.get("motp_m")),
        "nis_inside_fraction": _number((m.get("nis") or {}).get("inside_fraction")),
        "static_false_moving_rate": _number(m.get("static_false_moving_rate")),
        "id_switches": m.get("id_switches"),
        "false_tracks": m.get("false_tracks"),
        "tracks_confirmed": m.get("tracks_confirmed"),
        "true_targets": true_targets,
        "static_world": true_targets == 0,
        "mot_counts_visible": m.get("mot_counts_visible"),
        "time_to_track_median_s": float(np.median(tracked)) if tracked else None,
        "new_shape_time_to_track_max_s": max(new_shape) if new_shape else None,
        "new_shape_targets": sum(1 for k, _ in delays if k in NEW_SHAPE_KINDS),
        "never_tracked": sum(1 for _, d in delays if d is None),
    }


# --------------------------------------------------------------------------- the suite


def _spread(values: list[float | None], *, low: bool) -> dict[str, Any]:
    """Median and the bad tail of a figure over the sources that have it: the 10th percentile when low
    values are bad (MOTA), else the 90th percentile and the worst."""
    x = np.array([v for v in values if v is not None], dtype=float)
    out: dict[str, Any] = {"n": int(len(x))}
    if not len(x):
        return {**out, "median": None, **({"p10": None} if low else {"p90": None, "worst": None})}
    out["median"] = float(np.median(x))
    if low:
        out["p10"] = float(np.percentile(x, 10))
        out["worst"] = float(x.min())
    else:
        out["p90"] = float(np.percentile(x, 90))
        out["worst"] = float(x.max())
    return out


def _pooled_mota(counts: list[Any]) -> dict[str, Any]:
    """MOTA over all the suite's visible target-frames at once, 1 − Σ(misses + false positives + switches) /
    Σ objects: a scene with few visible target-frames weighs by what it has, where its own MOTA can run to
    −15 on a few hundred false positives."""
    c = [x for x in counts if isinstance(x, dict) and x.get("objects")]
    total = {k: int(sum(x.get(k, 0) for x in c)) for k in ("objects", "misses", "false_positives", "switches")}
    errors = total["misses"] + total["false_positives"] + total["switches"]
    return {**total, "mota": 1.0 - errors / total["objects"] if total["objects"] else None}


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if r["ok"]]
    static = [r for r in ok if r.get("static_world")]
    col = {k: [r.get(k) for r in ok] for k in ("mota_visible", "mota", "false_tracks_per_min",
                                               "static_tracks_per_min", "motp_m", "nis_inside_fraction",
                                               "static_false_moving_rate", "time_to_track_median_s",
                                               "new_shape_time_to_track_max_s")}
    switches = [r["id_switches"] for r in ok if isinstance(r.get("id_switches"), int)]
    new_shape = [r["new_shape_time_to_track_max_s"] for r in ok if r.get("new_shape_time_to_track_max_s") is not None]
    return {
        "sources": len(rows), "ok": len(ok), "failed": len(rows) - len(ok),
        "mota_visible": _spread(col["mota_visible"], low=True),
        "mota_visible_pooled": _pooled_mota([r.get("mot_counts_visible") for r in ok]),
        "mota": _spread(col["mota"], low=True),
        "false_tracks_per_min": _spread(col["false_tracks_per_min"], low=False),
        "static_tracks_per_min": _spread(col["static_tracks_per_min"], low=False),
        "motp_m": _spread(col["motp_m"], low=False),
        "nis_inside_fraction": _spread(col["nis_inside_fraction"], low=True),
        "static_false_moving_rate": _spread(col["static_false_moving_rate"], low=False),
        "id_switches": {"total": int(sum(switches)), "median": float(np.median(switches)) if switches else None},
        "time_to_track_median_s": _spread(col["time_to_track_median_s"], low=False),
        "new_shape_time_to_track_max_s": _spread(col["new_shape_time_to_track_max_s"], low=False),
        "new_shape_sources_over_3s": sum(1 for d in new_shape if d > 3.0),
        "never_tracked": int(sum(r.get("never_tracked") or 0 for r in ok)),
        "static_worlds": {"n": len(static),
                          "with_confirmed_tracks": sum(1 for r in static if (r.get("tracks_confirmed") or 0) > 0),
                          "confirmed_tracks": int(sum(r.get("tracks_confirmed") or 0 for r in static))},
    }


def git_commit() -> str | None:
    """The commit the suite ran at (``+dirty`` when the work tree had changes); None outside git."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("+dirty" if dirty else "")


def run_suite(spec: str, out: Path, options: SuiteOptions = SuiteOptions(), jobs: int = DEFAULT_JOBS,
              progress: Callable[[str, dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Run every source of ``spec`` (``jobs`` processes) and write DIR/suite.json and DIR/suite.md."""
    sources = suite_sources(spec)
    names = source_names(sources)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows: dict[str, dict[str, Any]] = {}
    # fresh interpreters: no state (imports, seeds, caches) carried from this process or between pools
    with ProcessPoolExecutor(max_workers=max(1, jobs), mp_context=get_context("spawn")) as pool:
        futures: dict[Future[dict[str, Any]], tuple[str, str]] = {
            pool.submit(run_one, src, str(out / name), options): (name, src) for name, src in zip(names, sources,
                                                                                                  strict=True)}
        for fut in as_completed(futures):
            name, src = futures[fut]
            try:
                row = fut.result()
            except Exception as exc:  # the worker process died
                row = {"ok": False, "error": f"{type(exc).__name__}: {exc}", "seconds": None}
            rows[name] = {"name": name, "source": src, **row}
            if progress is not None:
                progress(name, rows[name])
    ordered = [rows[n] for n in names]
    result = {"suite": spec, "out": str(out), "commit": git_commit(), "jobs": jobs, "gate_m": options.gate,
              "distributed": options.distributed, "wall_s": time.perf_counter() - t0,
              "summary": summarise(ordered), "sources": ordered}
    (out / "suite.json").write_text(jsonio.dumps(result, indent=2) + "\n", encoding="utf-8")
    (out / "suite.md").write_text(suite_markdown(result), encoding="utf-8")
    return result


# --------------------------------------------------------------------------- suite.md


def _f(v: Any, fmt: str = "{:.3f}") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    if isinstance(v, bool):
        return "yes" if v else ""
    if isinstance(v, int):
        return str(v)
    return fmt.format(v)


COLUMNS = (("MOTA vis.", "mota_visible", "{:.3f}"), ("false tr./min", "false_tracks_per_min", "{:.2f}"),
           ("static tr./min", "static_tracks_per_min", "{:.2f}"), ("MOTP m", "motp_m", "{:.3f}"),
           ("ID sw.", "id_switches", "{}"), ("NIS in band", "nis_inside_fraction", "{:.2f}"),
           ("static fm", "static_false_moving_rate", "{:.4f}"), ("confirmed", "tracks_confirmed", "{}"),
           ("targets", "true_targets", "{}"), ("track delay median s", "time_to_track_median_s", "{:.2f}"),
           ("new shape delay max s", "new_shape_time_to_track_max_s", "{:.2f}"),
           ("never tracked", "never_tracked", "{}"))


def suite_markdown(result: dict[str, Any]) -> str:
    s = result["summary"]
    lines = [f"# Suite `{result['suite']}`", "",
             f"{s['sources']} sources ({s['ok']} ran, {s['failed']} failed) at commit {result['commit'] or '?'}, "
             f"gate {result['gate_m']:g} m, {'distributed' if result['distributed'] else 'in process'}, "
             f"{result['jobs']} processes, {result['wall_s']:.0f} s.", "", "## Over the suite", "",
             "| figure | n | median | 10th pct | 90th pct | worst |", "|---|---|---|---|---|---|"]
    for label, key, fmt in (("MOTA (visible)", "mota_visible", "{:.3f}"), ("MOTA (all targets)", "mota", "{:.3f}"),
                            ("false tracks / min", "false_tracks_per_min", "{:.2f}"),
                            ("static tracks / min", "static_tracks_per_min", "{:.2f}"),
                            ("MOTP (m)", "motp_m", "{:.3f}"),
                            ("NIS inside its two-sided 95 % band", "nis_inside_fraction", "{:.3f}"),
                            ("static false-moving beam rate", "static_false_moving_rate", "{:.4f}"),
                            ("time to track, median per source (s)", "time_to_track_median_s", "{:.2f}"),
                            ("new shape time to track, worst per source (s)", "new_shape_time_to_track_max_s",
                             "{:.2f}")):
        d = s[key]
        lines.append(f"| {label} | {d['n']} | {_f(d['median'], fmt)} | {_f(d.get('p10'), fmt)} | "
                     f"{_f(d.get('p90'), fmt)} | {_f(d.get('worst'), fmt)} |")
    sw = s["static_worlds"]
    pooled = s["mota_visible_pooled"]
    lines += ["", f"- MOTA (visible) pooled over all {pooled['objects']} visible target-frames of the suite: "
              f"{_f(pooled['mota'])} ({pooled['misses']} misses, {pooled['false_positives']} false positives, "
              f"{pooled['switches']} switches).",
              f"- Static worlds (no targets): {sw['n']}, of them {sw['with_confirmed_tracks']} with confirmed "
              f"tracks ({sw['confirmed_tracks']} confirmed tracks in all).",
              f"- ID switches: {s['id_switches']['total']} in all (median {_f(s['id_switches']['median'], '{:.1f}')} "
              "per source).",
              f"- New shapes (robots, carts, discs) tracked later than 3 s after first seen: in "
              f"{s['new_shape_sources_over_3s']} sources; targets never tracked: {s['never_tracked']}.",
              "", "## Per source", "",
              "| source | " + " | ".join(c[0] for c in COLUMNS) + " |",
              "|---|" + "---|" * len(COLUMNS)]
    failed = []
    for r in result["sources"]:
        if not r["ok"]:
            failed.append(r)
            lines.append(f"| {r['name']} | " + " | ".join("—" for _ in COLUMNS) + " |")
            continue
        lines.append(f"| {r['name']} | " + " | ".join(_f(r.get(k), fmt) for _, k, fmt in COLUMNS) + " |")
    if failed:
        lines += ["", "## Failed", ""] + [f"- `{r['name']}` ({r['source']}): {r['error']}" for r in failed]
    return "\n".join(lines) + "\n"
