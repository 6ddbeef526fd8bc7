"""The benchmark harness runs end to end (tiny config, one run) and reports every stage."""

import argparse

import pytest

from m23d.bench.runtime import STAGES, format_table, run_grid


@pytest.mark.slow
def test_bench_grid_on_tiny(tmp_path):
    args = argparse.Namespace(
        configs=["tiny"],
        sizes=[(160, 160)],
        points=[1500],
        threads=[1],
        runs=2,
        warmup=0,
        model=None,
        no_eager=False,
        cache=str(tmp_path),
        spin=["off", "on"],
    )
    results = run_grid(args)
    off, on = results["cases"]
    assert (off["spin"], on["spin"]) == (False, True)
    case = off
    assert set(case["runtime"]["stages"]) == set(STAGES)
    assert case["gflops"] > 0 and case["compare"]["eager_over_ort"] > 0
    assert case["runtime"]["peak_rss_mib"] > 0 and results["ceiling"]["1"]["gflops_per_s"] > 0
    table = format_table(results)
    assert "tiny" in table and "160x160" in table
