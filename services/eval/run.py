"""`artrack eval SOURCE --out DIR`: run the whole pipeline on a scenario, a recording or an own recording,
score it and write DIR/metrics.json, DIR/tracks.jsonl, DIR/truth.jsonl, the figures and report.html
(DESIGN §4, §6). With --distributed the same input goes through the real Zenoh processes instead.

`artrack eval --suite DIR_OR_LIST --out DIR`: every source of a folder or list, each in DIR/<name>/ as
above, on a pool of processes, plus DIR/suite.json and DIR/suite.md (``services/eval/suite.py``)."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from common import jsonio
from common.config import Params, add_params_arguments, load_params
from common.errors import InputError
from services.eval.scoring import RunLog, ScoringConfig, recall_within
from services.eval.sources import Source, open_source

#: Runs with at least this many frames show a progress bar on stderr.
PROGRESS_MIN_FRAMES = 200


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("source", nargs="?", help="scenario .toml (or a bundled name: paper, static, crowded_lab, "
                                             "new_shape), "
                                             "recording .npz, CARMEN .clf/.log (.gz), or an own recording .mcap")
    p.add_argument("--suite", metavar="DIR_OR_LIST", default=None,
                   help="run many sources instead: a folder of sources, a text file listing them (one per line) "
                        "or a comma-separated list; writes DIR/<name>/… and DIR/suite.json, DIR/suite.md")
    p.add_argument("--jobs", type=int, default=2, metavar="N", help="--suite: processes in the pool (2)")
    p.add_argument("--out", required=True, type=Path, help="folder for metrics.json, jsonl files and figures")
    p.add_argument("--distributed", action="store_true",
                   help="run through the Zenoh processes (router, driver/sim, background, classifier, "
                        "tracker)")
    p.add_argument("--gate", type=float, default=0.5, metavar="M", help="matching gate in metres (0.5)")
    p.add_argument("--robot", default="eval", help="robot name in messages and key expressions (eval)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures and report.html")
    p.add_argument("--score-recorded", action="store_true",
                   help="(.mcap) score the recorded tracks against the recorded truth instead of re-running")
    p.add_argument("--max-frames", type=int, default=None, metavar="N", help="only the first N frames")
    p.add_argument("--timeout", type=float, default=None, metavar="S",
                   help="--distributed: give up after S seconds without progress (default 30)")
    add_params_arguments(p)


@contextmanager
def progress_bar(total: int, label: str) -> Iterator[Callable[[int], None]]:
    """A rich progress bar with frames/s on stderr for long runs; a no-op for short ones."""
    if total < PROGRESS_MIN_FRAMES:
        yield lambda _n: None
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    class Fps(TextColumn):
        def __init__(self) -> None:
            super().__init__("")

        def render(self, task: Any) -> Any:
            from rich.text import Text

            speed = task.finished_speed or task.speed
            return Text(f"{speed:6.1f} frames/s" if speed else "   ... frames/s")

    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), Fps(),
                  TimeRemainingColumn(), console=Console(stderr=True), transient=False) as prog:
        task = prog.add_task(label, total=total)
        yield lambda n: prog.advance(task, n)


def write_outputs(log: RunLog, metrics: dict[str, Any], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with jsonio.atomic_text(out / "metrics.json") as fh:
        fh.write(jsonio.dumps(metrics, indent=2) + "\n")
    with jsonio.atomic_text(out / "tracks.jsonl") as fh:
        for s in log.stats:
            t = log.tracks.get(s.frame)
            rows = t.rows() if t is not None else []
            fh.write(jsonio.dumps({"frame": s.frame, "stamp": s.stamp, "tracks": rows}) + "\n")
    if log.truth:
        with jsonio.atomic_text(out / "truth.jsonl") as fh:
            for ft in log.truth:
                fh.write(jsonio.dumps({"frame": ft.frame, "stamp": ft.stamp, "targets": ft.rows()}) + "\n")


def source_params(src: Source, *, preset: str | None = None, files: tuple[str, ...] = (),
                  sets: tuple[str, ...] = ()) -> Params:
    """The tree a run of ``src`` uses: defaults < preset < what the source says of its scanner (a scenario's
    [scanner]) < parameter files < environment < ``--set`` (common/config.py)."""
    return load_params(preset=preset, files=files, sets=sets, base=src.params_base)


def score(log: RunLog, src: Source, cfg: ScoringConfig) -> dict[str, Any]:
    """metrics.json: every field of DESIGN §6, and what the source adds."""
    m = log.metrics(cfg, scenario=src.has_static_truth, rate_hz=src.rate_hz)
    m["source"] = str(src.path)
    m["source_kind"] = src.kind
    m["gate_m"] = cfg.gate_m
    if src.labels == "legs":
        confirmed = {f: t.xy[t.confirmed] for f, t in log.tracks.items()}
        m["leg_recall"] = recall_within(log.truth, confirmed, cfg.gate_m)
        m["leg_recall_clusters"] = recall_within(log.truth, log.cogs, cfg.gate_m)
    if src.static_world is not None:  # recordings and augmented scenarios: tracks on static structure
        m.update(log.static_track_metrics(src.static_world))
        m["offline_world"] = src.extra.get("offline_world")
    if "gt_unique_people" in src.extra:
        m["gt_unique_people"] = src.extra["gt_unique_people"]
        m["distinct_confirmed_tracks"] = m["tracks_confirmed"]
    return m


def evaluate(source: str, out: Path, *, distributed: bool = False, gate: float = 0.5, robot: str = "eval",
             figures: bool = True, score_recorded: bool = False, max_frames: int | None = None,
             timeout: float | None = None, preset: str | None = None, params_files: tuple[str, ...] = (),
             sets: tuple[str, ...] = (), show_progress: bool = True) -> dict[str, Any]:
    from services.eval.chain import log_recorded, run_chain

    cfg = ScoringConfig(gate_m=gate)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a folder")
    limits = load_params(preset=preset, files=params_files, sets=sets).limits  # the files are read within them
    src = open_source(source, robot=robot, max_frames=max_frames, recorded=score_recorded, limits=limits)
    params = source_params(src, preset=preset, files=params_files, sets=sets)
    log = RunLog(funnel_gate_m=gate)
    t0 = time.perf_counter()
    with progress_bar(src.n_frames if show_progress else 0,
                      f"eval {src.name}" + (" (distributed)" if distributed else "")) as tick:
        if score_recorded:
            log_recorded(src.frames, log)
            log.processing_s = time.perf_counter() - t0
        elif distributed:
            from services.eval.distributed import run_distributed

            run_distributed(src, source, robot, log, params, progress=tick, timeout=timeout)
        else:
            run_chain(src.frames, robot, log, params, progress=tick)
    metrics = score(log, src, cfg)
    metrics["distributed"] = distributed
    metrics["params"] = params.as_dict()
    metrics["params_hash"] = params.hash
    write_outputs(log, metrics, out)
    if figures:
        from services.eval.report import write_report

        write_report(log, metrics, out, cfg, src.name)
    return metrics


def run_suite_command(args: argparse.Namespace) -> int:
    """`artrack eval --suite`: the sources on a pool of processes, with a progress bar over sources."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from services.eval.suite import SuiteError, SuiteOptions, run_suite, suite_sources

    if args.source is not None:
        print("artrack eval: give either SOURCE or --suite, not both", file=sys.stderr)
        return 2
    if args.score_recorded:
        print("artrack eval: --score-recorded does not apply to --suite", file=sys.stderr)
        return 2
    options = SuiteOptions(gate=args.gate, figures=not args.no_figures, distributed=args.distributed,
                           max_frames=args.max_frames, timeout=args.timeout, robot=args.robot, preset=args.preset,
                           params_files=tuple(args.params or ()), sets=tuple(args.set_params or ()))
    try:
        load_params(preset=options.preset, files=options.params_files, sets=options.sets)  # fail before starting
        n = len(suite_sources(args.suite))
    except InputError as exc:
        print(f"artrack eval: {exc}", file=sys.stderr)
        return 2
    except SuiteError as exc:
        print(f"artrack eval: {exc}", file=sys.stderr)
        return 1
    failed: list[str] = []
    with Progress(TextColumn("[bold]suite"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TextColumn("{task.description}"), console=Console(stderr=True)) as prog:
        task = prog.add_task("", total=n)

        def done(name: str, row: dict[str, Any]) -> None:
            if not row["ok"]:
                failed.append(name)
                prog.console.print(f"[red]{name}: {row['error']}")
            prog.update(task, advance=1, description=f"{name}" + (f"  ({len(failed)} failed)" if failed else ""))

        try:
            result = run_suite(args.suite, args.out, options, jobs=args.jobs, progress=done)
        except SuiteError as exc:
            print(f"artrack eval: {exc}", file=sys.stderr)
            return 1
    s = result["summary"]
    print(jsonio.dumps({"out": str(args.out), "sources": s["sources"], "failed": s["failed"],
                        "mota_visible": s["mota_visible"], "false_tracks_per_min": s["false_tracks_per_min"],
                        "static_worlds": s["static_worlds"]}))
    return 0 if not failed else 1


def run(args: argparse.Namespace) -> int:
    if args.suite is not None:
        return run_suite_command(args)
    if args.source is None:
        print("artrack eval: give a SOURCE (or --suite DIR_OR_LIST)", file=sys.stderr)
        return 2
    try:
        metrics = evaluate(args.source, args.out, distributed=args.distributed, gate=args.gate,
                           robot=args.robot, figures=not args.no_figures, score_recorded=args.score_recorded,
                           max_frames=args.max_frames, timeout=args.timeout, preset=args.preset,
                           params_files=tuple(args.params or ()), sets=tuple(args.set_params or ()))
    except InputError as exc:  # a bad source, --out or parameter (ParamsError is one): one line
        print(f"artrack eval: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError, RuntimeError, TimeoutError) as exc:
        print(f"artrack eval: {exc}", file=sys.stderr)
        return 1
    shown = ("frames", "tracks_confirmed", "mota", "false_tracks", "missed_targets")
    summary = {k: metrics.get(k) for k in shown if k in metrics}
    print(jsonio.dumps({"out": str(args.out), **summary, "rms_mean": metrics["rms_pred_error_m"]["mean"],
                        "nis_inside": metrics["nis"]["inside_fraction"]}))
    return 0
