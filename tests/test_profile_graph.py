"""bench/profile_graph.py: ONNX Runtime's per-node profile of the matcher, grouped by operator and module."""

from pathlib import Path

import numpy as np
import pytest

from m23d.bench.profile_graph import format_tables, module_of, profile

ROOT = Path(__file__).resolve().parents[1]


def test_module_of_takes_the_exporting_modules_scope():
    assert module_of("/point_backbone/stem/conv/Clip", 2) == "point_backbone/stem"
    assert module_of("/point_backbone/stem/conv/Clip", 1) == "point_backbone"
    assert module_of("/ReduceL2", 2) == "(root)"
    assert module_of("Conv_12", 2) == "(root)"


@pytest.fixture(scope="module")
def sample_feeds(tmp_path_factory):
    from m23d.bench.bench_ort_options import graph_feeds
    from m23d.bench.runtime import make_real_inputs

    path = tmp_path_factory.mktemp("profile") / "inputs.npz"
    make_real_inputs(path, frame=str(ROOT / "examples" / "synth-sample"))
    return graph_feeds(None, path)


@pytest.mark.slow
def test_profile_sums_the_kernel_times_of_every_node(sample_feeds):
    res = profile(sample_feeds["model"], sample_feeds["feeds"], threads=1, runs=2, warmup=1, depth=2)
    assert res["nodes"] > 100 and res["runs"] == 2
    assert 0 < res["kernel_ms"] <= res["wall_ms"] * 1.05
    for key in ("by_op", "by_module", "by_node"):
        rows = res[key]
        assert [r["ms"] for r in rows] == sorted((r["ms"] for r in rows), reverse=True)
        # medians of per-run sums: their total is close to (not exactly) the median total
        assert sum(r["ms"] for r in rows) == pytest.approx(res["kernel_ms"], rel=0.25)
    assert len(res["by_node"]) == res["nodes"]
    assert {r["op"] for r in res["by_node"]} == {r["name"] for r in res["by_op"]}
    assert any(r["name"].startswith("point_backbone") for r in res["by_module"])
    table = format_tables(res, top=3)
    assert "| operator | ms | share |" in table and np.isfinite(res["wall_ms"])
