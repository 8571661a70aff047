"""The growth figure of `artrack bench --figure PNG`: CPU milliseconds per frame against the scanner's beams
(the whole in-process pipeline and each stage) and against the number of targets (the tracker), the median of
the runs with their min–max as error bars. A dashed line beside the tracker's shows linear growth from its
10-target figure, so that "grows gently" can be read off the plot."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any


def _series(rows: dict[str, dict[str, float]]) -> tuple[list[float], list[float], list[list[float]]]:
    xs, ys, err = [], [], [[], []]
    for x, v in sorted(rows.items(), key=lambda kv: float(kv[0])):
        if not math.isfinite(v["median"]):
            continue
        xs.append(float(x))
        ys.append(v["median"])
        err[0].append(v["median"] - v["min"])
        err[1].append(v["max"] - v["median"])
    return xs, ys, err


def growth_figure(out: dict[str, Any], path: Path) -> None:
    """Write the figure of ``out["growth"]`` (services.eval.bench.growth) to ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = out["growth"]
    fig, (ax_b, ax_t) = plt.subplots(1, 2, figsize=(11, 4.2))
    beams = g["beams"]
    for key, label, style in (("pipeline_ms", "whole pipeline (with encoding)", "o-"),
                              ("background_ms", "background", "s--"), ("classifier_ms", "classifier", "^--"),
                              ("tracker_ms", "tracker", "v--")):
        xs, ys, err = _series({b: v[key] for b, v in beams.items()})
        ax_b.errorbar(xs, ys, yerr=err, fmt=style, capsize=3, label=label)
    rates = g.get("rates_hz", {})
    ax_b.set_xticks([float(b) for b in beams], [f"{b}\n({rates.get(b, '?')} Hz)" for b in beams])
    ax_b.set_xlabel("beams per scan (scan rate)")
    ax_b.set_ylabel("CPU ms per frame")
    ax_b.set_title(f"against beams ({out['scenario']} scenario)")
    ax_b.set_ylim(bottom=0)
    ax_b.grid(alpha=0.3)
    ax_b.legend(fontsize=8)
    xs, ys, err = _series(g["targets"])
    ax_t.errorbar(xs, ys, yerr=err, fmt="o-", capsize=3, label="tracker (JPDA-IMM, clutter)")
    if "10" in g["targets"] and math.isfinite(g["targets"]["10"]["median"]) and xs:
        ref = g["targets"]["10"]["median"] / 10.0
        ax_t.plot(xs, [ref * x for x in xs], "k:", alpha=0.6, label="linear from 10 targets")
    ax_t.set_xscale("log")
    ax_t.set_yscale("log")
    ax_t.set_xlabel("targets (each 16 m², P_D 0.9, clutter 0.02/m²)")
    ax_t.set_ylabel("CPU ms per frame")
    ax_t.set_title("tracker against targets")
    ax_t.grid(alpha=0.3, which="both")
    ax_t.legend(fontsize=8)
    m = out["machine"]
    fig.suptitle(f"artrack bench, commit {m.get('commit')}, median of {out['runs']} runs (bars: min–max), "
                 f"load {m.get('load_avg_start')}", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
