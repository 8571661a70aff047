"""How much a source's figures move under negligible changes: the spread of one run (diagnostic).

The pipeline is deterministic, but on a long real recording it is not stable: a confirmation one frame earlier
changes which clusters are verified, so what the background freezes (eq. 6), so the next scans' moving beams,
and a track that lived on in one run is absorbed in the other. A single run's figure then says little about a
change whose effect is smaller than that spread. This runs a source under its tree as given and under small
nudges of two parameters that act on every frame, ``tracker.imm.sigma_z`` (the measurement noise, ±0.2 %)
and ``background.attenuation.delta_m`` (eq. 4's δ, ±0.25 %), each far below any setting a user would tell
apart, and reports each figure's median, minimum and maximum over the runs:

    python -m services.eval.spread SOURCE --out DIR [--gate 0.75] [--jobs 2] [--preset/--params/--set …]

Two variants are told apart on such a source only when their ranges do not overlap. ``DIR/spread.json``
holds every run's row (services/eval/suite.py's ``source_row``) and the summary; each run's outputs are in
``DIR/<nudge>/`` as ``artrack eval`` writes them.
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from common import jsonio
from common.config import Params, add_params_arguments, load_params

#: (name, parameter, factor): the runs, the unchanged tree first
NUDGES: tuple[tuple[str, str, float], ...] = (
    ("as_given", "", 1.0),
    ("sigma_z_up", "tracker.imm.sigma_z", 1.002),
    ("sigma_z_down", "tracker.imm.sigma_z", 0.998),
    ("delta_up", "background.attenuation.delta_m", 1.0025),
    ("delta_down", "background.attenuation.delta_m", 0.9975),
)

#: the figures summarised: (row key, label)
FIGURES: tuple[tuple[str, str], ...] = (
    ("mota_visible", "MOTA (visible)"),
    ("recall", "recall"),
    ("tracks_confirmed_per_min", "confirmed a minute"),
    ("false_tracks_per_min", "false tracks a minute"),
)


def value_at(params: Params, key: str) -> float:
    """The value of a dotted key of the tree (``tracker.imm.sigma_z``)."""
    node: Any = params
    for part in key.split("."):
        node = getattr(node, part)
    return float(node)


def nudged_sets(params: Params, sets: tuple[str, ...]) -> dict[str, tuple[str, ...]]:
    """Per run of :data:`NUDGES`, the ``--set`` overrides: the given ones, then the nudge of the effective value
    (``params``: the tree the source runs with, so that a preset's or the source's own value is what is
    nudged)."""
    runs: dict[str, tuple[str, ...]] = {}
    for name, key, factor in NUDGES:
        runs[name] = sets if not key else (*sets, f"{key}={value_at(params, key) * factor!r}")
    return runs


def with_rates(row: dict[str, Any]) -> dict[str, Any]:
    """A run's row with the recall of the visible target-frames and the confirmed tracks a minute."""
    counts = row.get("mot_counts_visible") or {}
    objects = counts.get("objects") if isinstance(counts, dict) else None
    minutes = (row.get("duration_s") or 0.0) / 60.0
    return {**row,
            "recall": counts["matches"] / objects if objects else None,
            "tracks_confirmed_per_min": (row["tracks_confirmed"] / minutes
                                         if minutes > 0 and row.get("tracks_confirmed") is not None else None)}


def summarise(rows: dict[str, dict[str, Any]]) -> dict[str, dict[str, float | None]]:
    """Median, minimum and maximum of each figure of :data:`FIGURES` over the runs that have it."""
    out: dict[str, dict[str, float | None]] = {}
    for key, _ in FIGURES:
        x = np.array([r[key] for r in rows.values() if r.get("ok") and r.get(key) is not None], dtype=float)
        out[key] = ({"median": float(np.median(x)), "min": float(x.min()), "max": float(x.max()), "n": len(x)}
                    if len(x) else {"median": None, "min": None, "max": None, "n": 0})
    return out


def run_spread(source: str, out: Path, *, gate: float = 0.5, jobs: int = 2, preset: str | None = None,
               params_files: tuple[str, ...] = (), sets: tuple[str, ...] = ()) -> dict[str, Any]:
    """Run ``source`` once per nudge (``jobs`` fresh processes) and write ``out/spread.json``."""
    from services.eval.run import source_params
    from services.eval.sources import open_source
    from services.eval.suite import SuiteOptions, git_commit, run_one

    limits = load_params(preset=preset, files=params_files, sets=sets).limits
    first = open_source(source, robot="eval", max_frames=1, limits=limits)
    params = source_params(first, preset=preset, files=params_files, sets=sets)
    runs = nudged_sets(params, sets)
    out.mkdir(parents=True, exist_ok=True)
    with ProcessPoolExecutor(max_workers=max(1, jobs), mp_context=get_context("spawn")) as pool:
        futures = {name: pool.submit(run_one, source, str(out / name),
                                     SuiteOptions(gate=gate, figures=False, preset=preset, params_files=params_files,
                                                  sets=s))
                   for name, s in runs.items()}
        rows = {name: {"sets": list(runs[name]), **with_rates(f.result())} for name, f in futures.items()}
    result = {"source": source, "commit": git_commit(), "gate_m": gate, "runs": rows, "summary": summarise(rows)}
    (out / "spread.json").write_text(jsonio.dumps(result, indent=2) + "\n", encoding="utf-8")
    return result


def print_table(result: dict[str, Any]) -> None:
    runs, summary = result["runs"], result["summary"]

    def f(v: float | None) -> str:
        return "–" if v is None else f"{v:.3f}"

    print("| run | " + " | ".join(label for _, label in FIGURES) + " |")
    print("|---|" + "---|" * len(FIGURES))
    for name, row in runs.items():
        cells = [f(row.get(k)) if row.get("ok") else "failed" for k, _ in FIGURES]
        print(f"| {name} | " + " | ".join(cells) + " |")
    print("| **median (min – max)** | " + " | ".join(
        f"{f(summary[k]['median'])} ({f(summary[k]['min'])} – {f(summary[k]['max'])})" for k, _ in FIGURES) + " |")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.eval.spread", description=(__doc__ or "").split("\n")[0])
    p.add_argument("source", help="a scenario name or file, or a recording")
    p.add_argument("--out", required=True, help="folder for the runs and spread.json")
    p.add_argument("--gate", type=float, default=0.5)
    p.add_argument("--jobs", type=int, default=2)
    add_params_arguments(p)
    a = p.parse_args(argv)
    result = run_spread(a.source, Path(a.out), gate=a.gate, jobs=a.jobs, preset=a.preset,
                        params_files=tuple(a.params or ()), sets=tuple(a.set_params or ()))
    print_table(result)
    failed = [n for n, r in result["runs"].items() if not r.get("ok")]
    for n in failed:
        print(f"{n}: {result['runs'][n].get('error')}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
