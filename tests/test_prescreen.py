"""bench/prescreen.py: the same subsets for every model, a row per model, missing subsets skipped."""

from __future__ import annotations

import json

import pytest

from m23d.bench.prescreen import Subset, main, prescreen, table
from m23d.train.toy_data import write_box_room_split


@pytest.fixture(scope="module")
def meta(tmp_path_factory):
    return write_box_room_split(tmp_path_factory.mktemp("prescreen"), num_train=1, num_val=2, seed=5)


def test_subset_parse_and_errors():
    assert Subset.parse("real=a/b:c/val.pkl:6") == Subset("real", "a/b:c/val.pkl", 6)
    for bad in ("real", "real=val.pkl", "real=val.pkl:0", "=val.pkl:2", "real=:2"):
        with pytest.raises(ValueError, match="NAME=METADATA:EVERY"):
            Subset.parse(bad)


def test_prescreen_rows_per_model_and_skips_missing_subsets(meta, tiny_model_path, tmp_path, capsys):
    subsets = (Subset("toy", str(meta / "val.pkl"), 1), Subset("absent", str(tmp_path / "none.pkl"), 2))
    results = prescreen({"a": str(tiny_model_path), "b": str(tiny_model_path)}, subsets)
    assert set(results) == {"a", "b"} and "absent" not in results["a"]
    assert results["a"]["toy"]["acceptance"]["pairs"] == 2 and results["a"]["toy"]["every"] == 1
    same = [results[m]["toy"]["mean"][k] for m in "ab" for k in ("ir", "fmr", "rr", "pairs")]
    assert same[:4] == same[4:]  # the same model on the same pairs
    text = table(results, subsets)
    assert "toy, every 1 (2)" in text and "absent" not in text and text.count("\n") == 3  # head, rule, 2 rows

    out = tmp_path / "p.json"
    assert main(["--model", f"m={tiny_model_path}", "--subset", f"toy={meta / 'val.pkl'}:2", "--json", str(out)]) == 0
    record = json.loads(out.read_text())
    assert record["subsets"] == [{"name": "toy", "metadata": str(meta / "val.pkl"), "every": 2}]
    assert record["models"]["m"]["toy"]["acceptance"]["pairs"] == 1
    assert "| m |" in capsys.readouterr().out
