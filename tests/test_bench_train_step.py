"""bench/bench_train_step.py on the toy split: it runs steps and reports what it timed."""

import json

import pytest

pytest.importorskip("torch")

from m23d.bench.bench_train_step import main
from m23d.train.toy_data import write_box_room_split


def test_times_forward_backward_and_optimiser(tmp_path, capsys):
    data = write_box_room_split(tmp_path / "toy", num_train=2, num_val=1, num_points=1500, seed=0)
    out = tmp_path / "steps.json"
    assert (
        main(
            [
                "--data",
                str(data),
                "--config",
                "tiny",
                "--steps",
                "2",
                "--warmup",
                "1",
                "--threads",
                "1",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    result = json.loads(out.read_text())
    assert result["config"] == "tiny" and result["steps"] == 2 and result["load_ms"] > 0
    (row,) = result["rows"]
    assert row["threads"] == 1
    assert row["step_ms"] == pytest.approx(row["forward_ms"] + row["backward_ms"] + row["optimizer_ms"])
    assert min(row["forward_ms"], row["backward_ms"], row["optimizer_ms"]) > 0
    assert "threads 1: step" in capsys.readouterr().out


def test_refuses_no_steps(tmp_path):
    with pytest.raises(SystemExit):
        main(["--data", str(tmp_path), "--steps", "0"])
