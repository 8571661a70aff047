"""`python -m services.eval.spread` (services/eval/spread.py): one source run as given and under four
negligible nudges, each run as `artrack eval` writes it, the nudge applied to the value the source really runs
with (a --set included), and each figure's median / min / max over the runs."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest

from services.eval.run import evaluate
from services.eval.spread import FIGURES, NUDGES, main, summarise, with_rates
from services.sim.generate import generate_scenario


@pytest.fixture(scope="module")
def spread(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict[str, Any]]:
    root = tmp_path_factory.mktemp("spread")
    scene = root / "scene.toml"
    scene.write_text(re.sub(r"^duration_s = .*$", "duration_s = 3.0", generate_scenario(2), flags=re.M))
    out = root / "out"
    assert main([str(scene), "--out", str(out), "--jobs", "2", "--set", "tracker.imm.sigma_z=0.07"]) == 0
    return scene, out, json.loads((out / "spread.json").read_text())


def test_each_run_nudges_the_value_the_source_runs_with(spread: tuple[Path, Path, dict[str, Any]]) -> None:
    _, out, result = spread
    assert list(result["runs"]) == [name for name, _, _ in NUDGES]
    for name, key, factor in NUDGES:
        params = json.loads((out / name / "metrics.json").read_text())["params"]
        sigma_z = params["tracker"]["imm"]["sigma_z"]
        delta = params["background"]["attenuation"]["delta_m"]
        expect_sigma = 0.07 * (factor if key == "tracker.imm.sigma_z" else 1.0)  # over the --set, not the default
        expect_delta = 0.4 * (factor if key == "background.attenuation.delta_m" else 1.0)
        assert sigma_z == pytest.approx(expect_sigma, rel=1e-12) and delta == pytest.approx(expect_delta, rel=1e-12)
        assert result["runs"][name]["ok"]


def test_the_run_as_given_is_artrack_eval_and_the_summary_spans_the_runs(
        spread: tuple[Path, Path, dict[str, Any]], tmp_path: Path) -> None:
    scene, out, result = spread
    evaluate(str(scene), tmp_path, figures=False, sets=("tracker.imm.sigma_z=0.07",), show_progress=False)
    assert (out / "as_given" / "tracks.jsonl").read_bytes() == (tmp_path / "tracks.jsonl").read_bytes()
    for key, _ in FIGURES:
        values = [r[key] for r in result["runs"].values() if r[key] is not None]
        s = result["summary"][key]
        assert s["n"] == len(values)
        if values:
            assert s["min"] == min(values) and s["max"] == max(values) and s["min"] <= s["median"] <= s["max"]


def test_recall_and_rates_come_from_the_visible_counts() -> None:
    row = with_rates({"ok": True, "mot_counts_visible": {"objects": 200, "matches": 150}, "duration_s": 30.0,
                      "tracks_confirmed": 4, "mota_visible": 0.5, "false_tracks_per_min": 2.0})
    assert row["recall"] == 0.75 and row["tracks_confirmed_per_min"] == 8.0
    empty = with_rates({"ok": True, "mot_counts_visible": {"objects": 0, "matches": 0}, "duration_s": 0.0,
                        "tracks_confirmed": 0})
    assert empty["recall"] is None and empty["tracks_confirmed_per_min"] is None
    s = summarise({"a": row, "b": {**row, "recall": 0.25}, "c": {"ok": False, "recall": 1.0}})
    assert s["recall"] == {"median": 0.5, "min": 0.25, "max": 0.75, "n": 2}  # a failed run counts for nothing
