"""The report of one evaluation: the paper's figures as PNG (matplotlib, Agg) and a report.html that ties
them to the metrics.

- ``topview.png``: trajectories of the confirmed tracks against the true targets (frame of the truth);
- ``rms_tracks.png``: RMS prediction error (eq. 9) and the number of active tracks over time (Fig. 5);
- ``nis.png``: time-averaged NIS (eq. 10–11) with its 95 % band (Fig. 6);
- ``votes.png``: the final voting vector (Fig. 4);
- ``categories.png``: per-class category profiles (Fig. 3): the per-track histograms of the categories
  of their verified clusters, added per class of the true target each track matched, normalised to one.
"""

from __future__ import annotations

import html
import json
from pathlib import Path
from typing import Any

import numpy as np

from services.eval.scoring import RunLog, ScoringConfig, category_profiles, track_kinds
from services.tracker.metrics import nis_upper_one_sided, terms_of_band


def _plt():  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path: Path) -> None:  # type: ignore[no-untyped-def]
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _elapsed(log: RunLog) -> np.ndarray:
    """Seconds since the first logged frame, per frame (the time axis of Fig. 5 and 6)."""
    t = np.array([s.stamp for s in log.stats])
    return t - t[0] if len(t) else t


def figure_topview(log: RunLog, path: Path, title: str) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 7))
    true_tracks: dict[int, list[tuple[float, float]]] = {}
    for ft in log.truth:
        for i, p in zip(ft.ids, ft.xy, strict=True):
            true_tracks.setdefault(int(i), []).append((float(p[0]), float(p[1])))
    for n, (_, pts) in enumerate(sorted(true_tracks.items())):
        a = np.asarray(pts)
        ax.plot(a[:, 0], a[:, 1], ".", color="k", ms=1.5, zorder=3, label="truth" if n == 0 else None)
    # with labels: the frame of the truth; without: the tracker's absolute frame (a recording's laser
    # frame changes from scan to scan when the robot moves)
    frames = log.tracks if log.truth else log.absolute
    if log.observer:
        o = np.asarray(log.observer)
        ax.plot(o[:, 0], o[:, 1], "k--", lw=1.0, label="observer (true)")
    elif not log.truth and log.est_poses:
        o = np.asarray(log.est_poses)
        ax.plot(o[:, 0], o[:, 1], "k--", lw=1.0, label="laser (estimated)")
    est: dict[int, list[tuple[float, float]]] = {}
    for fr in sorted(frames):
        t = frames[fr]
        for i, p in zip(t.ids[t.confirmed], t.xy[t.confirmed], strict=True):
            est.setdefault(int(i), []).append((float(p[0]), float(p[1])))
    cmap = plt.get_cmap("tab20")
    for n, (tid, pts) in enumerate(sorted(est.items())):
        a = np.asarray(pts)
        ax.plot(a[:, 0], a[:, 1], "-", lw=1.2, color=cmap(n % 20), label=f"track {tid}" if n < 12 else None)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{title}: confirmed tracks against truth" if log.truth
                 else f"{title}: confirmed tracks (tracker's absolute frame)")
    ax.grid(alpha=0.3)
    if true_tracks or est:
        ax.legend(fontsize=7, loc="best")
    _save(plt, fig, path)


def figure_rms_tracks(log: RunLog, path: Path) -> None:
    plt = _plt()
    t = _elapsed(log)
    rms = np.array([s.rms for s in log.stats])
    active = np.array([s.active_tracks for s in log.stats])
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    a1.plot(t, rms, "-", lw=0.8)
    if np.isfinite(rms).any():
        a1.axhline(float(np.nanmean(rms)), color="r", ls="--", lw=0.8, label=f"mean {np.nanmean(rms):.3f} m")
        a1.legend()
    a1.set_ylabel("RMS prediction error (m)")
    a1.set_title("(A) predicted RMS error (eq. 9)")
    a2.step(t, active, where="post")
    a2.set_ylabel("active tracks")
    a2.set_xlabel("time (s)")
    a2.set_title("(B) number of active (confirmed) tracks")
    for a in (a1, a2):
        a.grid(alpha=0.3)
    _save(plt, fig, path)


def figure_nis(log: RunLog, path: Path) -> None:
    plt = _plt()
    t = _elapsed(log)
    nis = np.array([s.nis for s in log.stats])
    lo = np.array([s.nis_lower for s in log.stats])
    hi = np.array([s.nis_upper for s in log.stats])
    fig, ax = plt.subplots(figsize=(9, 4))
    ax.plot(t, nis, "-", lw=0.8, color="k", label="time-averaged NIS (K = 20)")
    paper = np.array([nis_upper_one_sided(terms_of_band(u)) for u in hi])
    ax.plot(t, hi, "-", lw=0.8, color="b", label="two-sided 95 % band")
    ax.plot(t, lo, ":", lw=0.8, color="b")
    ax.plot(t, paper, "-", lw=0.8, color="r", label="one-sided 95 % upper bound (the paper's Fig. 6)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("NIS")
    ax.set_title("Time-averaged NIS test (eq. 10–11, Fig. 6)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _save(plt, fig, path)


def figure_votes(log: RunLog, path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    v = np.asarray(log.votes, dtype=float)
    ax.bar(np.arange(1, len(v) + 1), v, color="tab:blue")
    ax.axhline(50, color="r", ls="--", lw=0.8, label="b_max = 50")
    if len(v) and v.max() > 0:  # eq. 8: dominant when b_higher − 15 ≤ b ≤ b_higher
        ax.axhspan(max(v.max() - 15.0, 0.0), v.max(), color="tab:green", alpha=0.15, label="dominant (eq. 8)")
    ax.set_xlabel("category (number = index + 1)")
    ax.set_ylabel("belief")
    ax.set_xticks(np.arange(1, len(v) + 1))
    ax.set_title("Final voting vector (Fig. 4)")
    ax.legend(fontsize=8)
    _save(plt, fig, path)


def figure_categories(profiles: dict[str, list[float]], path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 4))
    width = 0.8 / max(len(profiles), 1)
    for n, (kind, prof) in enumerate(profiles.items()):
        x = np.arange(1, len(prof) + 1) + (n - (len(profiles) - 1) / 2) * width
        ax.bar(x, prof, width=width, label=kind)
    ax.set_xlabel("category (number = index + 1)")
    ax.set_ylabel("fraction of verified clusters")
    ax.set_title("Category profiles per class of target (Fig. 3)")
    if profiles:
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no matched tracks with categories", ha="center", transform=ax.transAxes)
    _save(plt, fig, path)


FIGURES = ("topview.png", "rms_tracks.png", "nis.png", "votes.png", "categories.png")


def profiles_of(log: RunLog, cfg: ScoringConfig) -> dict[str, list[float]]:
    if not log.truth:
        return {}
    kinds: dict[int, str] = {}
    for ft in log.truth:
        kinds.update({int(i): k for i, k in zip(ft.ids, ft.kinds, strict=True)})
    return category_profiles(log.histograms, track_kinds(log.mot(cfg).matches, kinds))


def write_report(log: RunLog, metrics: dict[str, Any], out: Path, cfg: ScoringConfig,
                 title: str) -> list[Path]:
    """Draw the figures and write ``report.html``; returns the files written."""
    profiles = profiles_of(log, cfg)
    figure_topview(log, out / "topview.png", title)
    figure_rms_tracks(log, out / "rms_tracks.png")
    figure_nis(log, out / "nis.png")
    figure_votes(log, out / "votes.png")
    figure_categories(profiles, out / "categories.png")
    rows = "\n".join(f"<tr><td>{html.escape(k)}</td><td><code>{html.escape(json.dumps(v))}</code></td></tr>"
                     for k, v in metrics.items())
    imgs = "\n".join(f'<figure><img src="{f}" alt="{f}"><figcaption>{f}</figcaption></figure>'
                     for f in FIGURES)
    page = f"""<!doctype html>
<html><head><meta charset="utf-8"><title>artrack eval: {html.escape(title)}</title>
<style>body{{font-family:sans-serif;max-width:1000px;margin:auto}} td{{padding:2px 8px}}
img{{max-width:100%}} figure{{margin:1em 0}}</style></head>
<body><h1>artrack eval: {html.escape(title)}</h1>
<h2>Metrics</h2><table>{rows}</table>
<h2>Figures</h2>{imgs}
<p>Category profiles per class: <code>{html.escape(json.dumps(profiles))}</code></p>
</body></html>
"""
    (out / "report.html").write_text(page, encoding="utf-8")
    return [out / f for f in FIGURES] + [out / "report.html"]
