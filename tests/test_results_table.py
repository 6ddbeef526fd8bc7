"""bench/results_table.py: the README's tables from `m23d eval --out` files."""

from __future__ import annotations

import math
import os
import shlex
from pathlib import Path

import pytest

from m23d.bench.results_table import load_results, main, mean_table, model_steps, per_scene_table
from m23d_infer.errors import DataError
from m23d_infer.evaluate import EvalReport
from m23d_infer.metrics import MetricConfig, SummaryRow

REPO = Path(__file__).resolve().parents[1]


def _write(path, mean, per_scene, model=None, pairs=True):
    EvalReport(
        metadata="x/test.pkl",
        use_depth=False,
        metric_config=MetricConfig(),
        pairs=[],
        per_scene=per_scene,
        mean=mean,
        model=model or {},
    ).write_json(path, pairs=pairs)
    return path


@pytest.fixture
def two_results(tmp_path):
    a = _write(
        tmp_path / "a.json",
        SummaryRow(30, 0.0361, 0.0864, 0.0288, 4.7621, 0.12318),
        {
            "s0": SummaryRow(10, 0.02, 0.038, 0.038, 6.57, 0.094),
            "s1": SummaryRow(20, 0.0522, 0.1348, 0.0196, 2.95, 0.15),
        },
        model={"file": "a.onnx", "provenance": {"steps": 5000, "total_steps": 24000}},
    )
    # no pair registered: RRE / RTE are NaN, written as null; no model recorded; summary only
    b = _write(
        tmp_path / "b.json",
        SummaryRow(30, 0.011, 0.004, 0.0, math.nan, math.nan),
        {"s0": SummaryRow(30, 0.011, 0.004, 0.0, math.nan, math.nan)},
        pairs=False,
    )
    return a, b


def test_mean_rows_carry_the_numbers_and_steps(two_results):
    a, b = two_results
    lines = mean_table([("M23D", load_results(a)), ("baseline", load_results(b))]).splitlines()
    assert (
        lines[0]
        == "|  | steps | Inlier Ratio (%) | Feature Matching Recall (%) | Registration Recall (%) | RRE (°) | RTE (m) |"
    )
    assert lines[2] == "| M23D | 24,000 | 3.6 | 8.6 | 2.9 | 4.76 | 0.123 |"
    assert lines[3] == "| baseline | – | 1.1 | 0.4 | 0.0 | - | - |"


def test_per_scene_table_has_a_column_per_scene_and_the_mean(two_results):
    lines = per_scene_table(load_results(two_results[0])).splitlines()
    assert lines[0] == "|  | s0 | s1 | Mean |"
    assert "| Pairs | 10 | 20 | 30 |" in lines and "| Inlier Ratio (%) | 2.0 | 5.2 | 3.6 |" in lines


def test_model_steps_of_a_run_from_scratch_and_of_a_fine_tune():
    assert model_steps({"provenance": {"steps": 4000}}) == 4000
    assert model_steps({"provenance": {"steps": 5000, "total_steps": 24000}}) == 24000
    assert model_steps({}) is None


def test_command_line(two_results, tmp_path, capsys):
    a, b = two_results
    assert main([f"srlm=x={a}", f"none={b}"]) == 0  # the label may itself hold '='
    out = capsys.readouterr().out
    assert "| srlm=x | 24,000 |" in out and "| none | – |" in out
    assert main([f"srlm={a}", "--per-scene"]) == 0
    assert "| RTE (m) | 0.094 | 0.150 | 0.123 |" in capsys.readouterr().out


@pytest.mark.parametrize(
    "content, match",
    [
        (None, "no such results file"),
        ("{not json", "not a JSON file"),
        ('{"mean": {"ir": 0.1}, "per_scene": {}}', "not an `m23d eval --out` summary row"),
        ("[1, 2]", "no 'mean' / 'per_scene'"),
    ],
)
def test_bad_results_files(tmp_path, capsys, content, match):
    path = tmp_path / "r.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(DataError, match=match):
        load_results(path)
    assert main([f"x={path}"]) == 2 and match in capsys.readouterr().err


def test_a_row_without_a_label(capsys):
    assert main(["results.json"]) == 2 and "LABEL=RESULTS.json" in capsys.readouterr().err


def _readme_results_commands(readme: str) -> list[list[str]]:
    """The `results_table` command lines of the README's code block that follows '**Results**'."""
    block = readme[readme.index("**Results**") :]
    block = block[block.index("```bash") + len("```bash") :]
    block = block[: block.index("```")]
    commands = [shlex.split(c) for c in block.replace("\\\n", " ").splitlines() if c.strip()]
    assert commands and all(c[:3] == ["python", "-m", "m23d.bench.results_table"] for c in commands)
    return [c[3:] for c in commands]


@pytest.mark.parametrize("document", ["README.md", "docs/BENCHMARKS.md"])
def test_the_readme_tables_are_what_the_documented_commands_print(capsys, document):
    """The result tables of the README and of docs/BENCHMARKS.md hold exactly what their documented command
    (the code block after '**Results**') prints from the committed files."""
    readme = (REPO / document).read_text()
    for args in _readme_results_commands(readme):
        cwd = os.getcwd()
        os.chdir(REPO)  # the rows name files relative to the repository
        try:
            assert main(args) == 0
        finally:
            os.chdir(cwd)
        tables = [t for t in capsys.readouterr().out.split("\n\n") if t.startswith("|")]
        assert tables and all(t.strip() in readme for t in tables), (
            f"the table in {document} differs from `results_table {' '.join(args)}`"
        )


REALDATA = """6463 points; model m.onnx
transform | success | corr | inliers |    IR | RMSE (m) | RRE (deg) | RTE (m) | reason
        0 | True    |  355 |     133 | 0.144 |    0.117 |      1.36 |   0.108 |
        1 | True    |  389 |      88 | 0.087 |    0.092 |      1.78 |   0.080 |
        2 | False   |  361 |      67 | 0.078 |    0.068 |      7.34 |   0.345 | inliers cover 0.625 of the image
"""


def test_real_frame_column_counts_accepted_and_right_transforms(two_results, tmp_path, capsys):
    from m23d.bench.results_table import load_realdata

    real = tmp_path / "realdata.txt"
    real.write_text(REALDATA)
    assert load_realdata(real) == [(True, 0.117), (True, 0.092), (False, 0.068)]  # a rejected right pose is not counted
    a, b = two_results
    assert main([f"srlm={a}", f"none={b}", "--real-frame", f"srlm={real}"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].endswith("| real TUM frame: accepted (right) |")
    assert lines[2].endswith("| 2 (1) of 3 |") and lines[3].endswith("| – |")
    assert main([f"srlm={a}", "--real-frame", f"other={real}"]) == 2
    assert "name no row" in capsys.readouterr().err
    (tmp_path / "bad.txt").write_text("nothing here\n")
    assert main([f"srlm={a}", "--real-frame", f"srlm={tmp_path / 'bad.txt'}"]) == 2
