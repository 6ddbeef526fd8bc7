"""bench/tune_matching.py: the graph runs once per pair, every grid point is scored, bad --set values are refused."""

import json

import pytest

from m23d.bench.tune_matching import format_table, main
from m23d.data.benchmark import BenchmarkRecipe, build_benchmark
from m23d_infer.config import parse_matching_settings
from m23d_infer.errors import ConfigError
from m23d_infer.graph import MatcherGraph


def test_parse_settings_types_values_and_refuses_unknown_fields():
    assert parse_matching_settings(["coarse_topk=2,3", "pnp_reprojection_px=4,8.5"]) == {
        "coarse_topk": [2, 3],
        "pnp_reprojection_px": [4.0, 8.5],
    }
    for bad in (["coarse_top=2"], ["coarse_topk"], ["coarse_topk=a"], ["coarse_topk="]):
        with pytest.raises(ConfigError):
            parse_matching_settings(bad)


def test_tune_grid_runs_the_graph_once_per_pair(tiny_model_path, tmp_path, monkeypatch):
    recipe = BenchmarkRecipe(name="tune-tiny", scenes=(0, 2, 0), frames_per_sequence=40, height=48, width=48)
    build_benchmark(tmp_path / "b", recipe, progress=False)
    val = tmp_path / "b" / "metadata" / "val.pkl"
    calls = []
    run = MatcherGraph.run
    monkeypatch.setattr(MatcherGraph, "run", lambda self, inputs: calls.append(1) or run(self, inputs))
    out = tmp_path / "t.json"
    main(
        [
            "--model",
            str(tiny_model_path),
            "--val",
            str(val),
            "--set",
            "coarse_topk=1,2",
            "--set",
            "fine_topk=1,2",
            "--threads",
            "1",
            "--out",
            str(out),
        ]
    )
    res = json.loads(out.read_text())
    assert len(res["results"]) == 4
    assert {tuple(r["setting"].values()) for r in res["results"]} == {(1, 1), (1, 2), (2, 1), (2, 2)}
    pairs = res["results"][0]["mean"]["pairs"]
    assert pairs >= 2 and 1 <= len(calls) <= pairs  # graph outputs are re-used across the grid
    rr = [r["mean"]["rr"] for r in res["results"]]
    assert rr == sorted(rr, reverse=True)
    assert "coarse_topk" in format_table(res)
