"""`artrack eval --suite` (issue 19 §5): a small suite of short generated scenes, a static world, a bundled
scenario and a broken file, on a pool of two processes. Each source gets its report folder as
`artrack eval` alone writes it (same tracks, byte for byte); suite.json and suite.md hold the per-source
figures read from those metrics.json files and their median / percentiles; the broken source is reported
with its error and stops nothing."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from services.cli import main
from services.eval.run import evaluate
from services.eval.suite import SuiteError, source_names, suite_sources
from services.sim.generate import generate_scenario

DURATION_S = 3.0


def short(seed: int) -> str:
    return re.sub(r"^duration_s = .*$", f"duration_s = {DURATION_S}", generate_scenario(seed), flags=re.M)


@pytest.fixture(scope="module")
def suite(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict[str, Any]]:
    """One suite run through the command line (a list file): two scenes with targets, one static world,
    the bundled paper scenario (by name) and a broken file; 30 frames each."""
    root = tmp_path_factory.mktemp("suite")
    src = root / "sources"
    src.mkdir()
    with_targets, static = [], []
    for seed in range(40):
        text = short(seed)
        n = int(re.search(r"targets: (\d+)", text).group(1))  # type: ignore[union-attr]
        (with_targets if n >= 2 else static if n == 0 else []).append((seed, text))
        if len(with_targets) >= 2 and static:
            break
    for seed, text in with_targets[:2] + static[:1]:
        (src / f"gen-{seed:05d}.toml").write_text(text)
    (src / "broken.toml").write_text("[scanner]\nmodel = \"lms200\"\n")
    listing = root / "suite.txt"
    listing.write_text("# the sources of the test suite\n" + "".join(f"sources/{p.name}\n"
                                                                    for p in sorted(src.iterdir())) + "paper\n")
    out = root / "out"
    code = main(["eval", "--suite", str(listing), "--out", str(out), "--no-figures", "--max-frames", "30"])
    assert code == 1  # one source failed
    return src, out, json.loads((out / "suite.json").read_text())


def test_every_source_has_its_report_folder_and_a_row(suite: tuple[Path, Path, dict[str, Any]]) -> None:
    src, out, result = suite
    names = [r["name"] for r in result["sources"]]
    assert names == ["broken", *sorted(p.stem for p in src.glob("gen-*.toml")), "paper"]
    for r in result["sources"]:
        if r["name"] == "broken":
            assert not r["ok"] and "[scanner] model: unknown model 'lms200'" in r["error"]
            assert not (out / "broken" / "metrics.json").exists()
            continue
        assert r["ok"], r
        m = json.loads((out / r["name"] / "metrics.json").read_text())
        assert (out / r["name"] / "tracks.jsonl").is_file() and m["frames"] == r["frames"] == 30
        for key in ("mota_visible", "false_tracks_per_min", "static_tracks_per_min", "motp_m", "id_switches",
                    "tracks_confirmed"):
            assert r[key] == m.get(key), key  # read by name; None where metrics.json has no such figure
    static = [r for r in result["sources"] if r["ok"] and r["static_world"]]
    assert len(static) == 1 and static[0]["true_targets"] == 0 and static[0]["mota_visible"] is None
    s = result["summary"]
    assert (s["sources"], s["ok"], s["failed"]) == (5, 4, 1)
    assert s["static_worlds"]["n"] == 1
    assert s["static_worlds"]["confirmed_tracks"] == static[0]["tracks_confirmed"]


def test_summary_numbers_are_the_distribution_of_the_rows(suite: tuple[Path, Path, dict[str, Any]]) -> None:
    _, out, result = suite
    ok = [r for r in result["sources"] if r["ok"]]
    mota = [r["mota_visible"] for r in ok if r["mota_visible"] is not None]
    assert len(mota) == 3  # the two generated scenes with targets and the bundled one
    s = result["summary"]["mota_visible"]
    assert s["n"] == 3 and s["median"] == pytest.approx(float(np.median(mota)))
    assert s["p10"] == pytest.approx(float(np.percentile(mota, 10))) and s["worst"] == pytest.approx(min(mota))
    motp = [r["motp_m"] for r in ok if r["motp_m"] is not None]
    assert result["summary"]["motp_m"]["p90"] == pytest.approx(float(np.percentile(motp, 90)))
    for key in ("false_tracks_per_min", "static_tracks_per_min"):
        vals = [r[key] for r in ok if r[key] is not None]
        got = result["summary"][key]
        assert got["n"] == len(vals)
        if vals:
            assert got["median"] == pytest.approx(float(np.median(vals))) and got["worst"] == max(vals)
    counts = [json.loads((out / r["name"] / "metrics.json").read_text()).get("mot_counts_visible") for r in ok]
    counts = [c for c in counts if c and c["objects"]]
    pooled = result["summary"]["mota_visible_pooled"]
    assert pooled["objects"] == sum(c["objects"] for c in counts)
    errors = sum(c["misses"] + c["false_positives"] + c["switches"] for c in counts)
    assert pooled["mota"] == pytest.approx(1.0 - errors / pooled["objects"])
    md = (out / "suite.md").read_text()
    med = s["median"]
    assert f"| MOTA (visible) | 3 | {med:.3f} | {s['p10']:.3f} |" in md
    for r in ok:
        row = next(line for line in md.splitlines() if line.startswith(f"| {r['name']} |"))
        cells = [c.strip() for c in row.strip("|").split("|")]
        want = "—" if r["mota_visible"] is None else f"{r['mota_visible']:.3f}"
        assert cells[1] == want
        if r["false_tracks_per_min"] is None:
            assert cells[2] == "—"
    assert "- `broken`" in md and "unknown model 'lms200'" in md
    assert result["commit"] is None or re.fullmatch(r"[0-9a-f]{4,}(\+dirty)?", result["commit"])


def test_a_source_in_the_suite_gives_what_it_gives_alone(suite: tuple[Path, Path, dict[str, Any]],
                                                         tmp_path: Path) -> None:
    src, out, _ = suite
    first = sorted(src.glob("gen-*.toml"))[0]
    alone = evaluate(str(first), tmp_path / "alone", figures=False, max_frames=30)
    assert (tmp_path / "alone" / "tracks.jsonl").read_bytes() == (out / first.stem / "tracks.jsonl").read_bytes()
    in_suite = json.loads((out / first.stem / "metrics.json").read_text())
    for k in ("mota", "mota_visible", "tracks_confirmed", "votes", "rms_pred_error_m", "nis"):
        a, b = alone.get(k), in_suite.get(k)
        assert json.dumps(a) == json.dumps(b) or (isinstance(a, float) and math.isnan(a) and b is None), k


def test_sources_from_a_folder_a_list_or_commas(tmp_path: Path) -> None:
    (tmp_path / "b.toml").write_text("duration_s = 1\n")
    (tmp_path / "a.npz").write_bytes(b"")
    (tmp_path / "notes.txt").write_text("x")
    assert suite_sources(str(tmp_path)) == [str(tmp_path / "a.npz"), str(tmp_path / "b.toml")]
    assert suite_sources("paper, static") == ["paper", "static"]
    assert suite_sources(str(tmp_path / "b.toml")) == [str(tmp_path / "b.toml")]
    assert source_names(["x/gen-1.toml", "y/gen-1.toml", "mit-csail.clf.gz", "paper"]) == \
        ["gen-1", "gen-1-2", "mit-csail", "paper"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(SuiteError, match="no sources in this folder"):
        suite_sources(str(tmp_path / "empty"))
    (tmp_path / "notes.txt").write_text("# nothing\n\n")
    with pytest.raises(SuiteError, match="names no source"):
        suite_sources(str(tmp_path / "notes.txt"))
    (tmp_path / "list.txt").write_text("b.toml  # a scenario\npaper\n/abs/x.npz\n")
    assert suite_sources(str(tmp_path / "list.txt")) == [str(tmp_path / "b.toml"), "paper", "/abs/x.npz"]
