"""A benchmark built on top of another one's scenes (synth-v1w from synth-v1) equals a build from nothing."""

from __future__ import annotations

import filecmp
import json

import numpy as np
import pytest

from m23d.data.benchmark import (
    RECIPES,
    SYNTH_V1,
    SYNTH_V1_600,
    SYNTH_V1_720,
    SYNTH_V1W,
    SYNTH_V1X,
    SYNTH_V1Y,
    SYNTH_V1Z,
    BenchmarkRecipe,
    build_benchmark,
    describe_recipes,
)
from m23d_infer.dataset import read_metadata
from m23d_infer.errors import DataError

TINY = dict(frames_per_sequence=50, height=24, width=32)


def _same_tree(a, b) -> bool:
    cmp = filecmp.dircmp(a, b)
    if cmp.left_only or cmp.right_only or cmp.diff_files or cmp.funny_files:
        return False
    return all(_same_tree(a / d, b / d) for d in cmp.common_dirs)


def _same_rows(x: list[dict], y: list[dict]) -> bool:
    return len(x) == len(y) and all(
        r.keys() == s.keys() and all(np.array_equal(r[k], s[k]) for k in r) for r, s in zip(x, y)
    )


@pytest.mark.parametrize(
    "wide, factor",
    [(SYNTH_V1W, 3), (SYNTH_V1X, 6), (SYNTH_V1Y, 9), (SYNTH_V1Z, 12), (SYNTH_V1_600, 15), (SYNTH_V1_720, 18)],
)
def test_wider_recipes_share_synth_v1s_scenes(wide, factor):
    a, b = SYNTH_V1.scene_list(), wide.scene_list()
    assert RECIPES == {
        "synth-v1": SYNTH_V1,
        "synth-v1w": SYNTH_V1W,
        "synth-v1x": SYNTH_V1X,
        "synth-v1y": SYNTH_V1Y,
        "synth-v1z": SYNTH_V1Z,
        "synth-v1-600": SYNTH_V1_600,
        "synth-v1-720": SYNTH_V1_720,
    }
    assert wide.scenes == (factor * SYNTH_V1.scenes[0],) + SYNTH_V1.scenes[1:]
    assert set(a) <= set(b)  # same names, seeds and splits: val/test identical, train extended
    assert [s for s in b if s[0] != "train"] == [s for s in a if s[0] != "train"]


def test_each_recipe_extends_the_one_before_it():
    # so each build can reuse the one before; scripts/continue_training.sh reuses the widest earlier build in this order
    recipes = list(RECIPES.values())
    for narrow, wide in zip(recipes, recipes[1:]):
        assert set(narrow.scene_list()) < set(wide.scene_list())


def test_cli_recipe_help_lists_every_recipe():  # typed out in the CLI: importing the recipes costs 0.8 s per start
    import inspect

    from m23d.cli.data_cmds import synth_v1

    help_text = inspect.signature(synth_v1).parameters["recipe"].default.help
    assert describe_recipes() in help_text


def test_reuse_build_equals_a_fresh_build(tmp_path):
    small = BenchmarkRecipe(name="small-b", scenes=(1, 1, 0), **TINY)
    wide = BenchmarkRecipe(name="wide-b", scenes=(2, 1, 0), **TINY)
    build_benchmark(tmp_path / "small", small, progress=False)
    reused = build_benchmark(tmp_path / "reused", wide, progress=False, reuse=tmp_path / "small")
    fresh = build_benchmark(tmp_path / "fresh", wide, progress=False)
    assert reused["reused_scenes"] == ["train-000", "val-000"] and fresh["reused_scenes"] == []
    assert reused["pairs"] == fresh["pairs"] and reused["pairs"]["train"] > 0
    for split in ("train", "val"):
        r = read_metadata(tmp_path / "reused" / "metadata" / f"{split}.pkl")
        f = read_metadata(tmp_path / "fresh" / "metadata" / f"{split}.pkl")
        assert _same_rows(r, f)
    for scene in ("train-000", "train-001", "val-000"):
        assert _same_tree(tmp_path / "reused" / scene, tmp_path / "fresh" / scene)
    assert json.loads((tmp_path / "reused" / "wide-b.json").read_text())["reused_from"] == str(tmp_path / "small")


def test_reuse_refuses_other_settings_and_non_builds(tmp_path):
    build_benchmark(tmp_path / "small", BenchmarkRecipe(name="s", scenes=(1, 0, 0), **TINY), progress=False)
    other = BenchmarkRecipe(name="o", scenes=(2, 0, 0), **{**TINY, "height": 32})
    with pytest.raises(DataError, match="other settings.*height"):
        build_benchmark(tmp_path / "o", other, progress=False, reuse=tmp_path / "small")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="not a benchmark build"):
        build_benchmark(tmp_path / "x", other, progress=False, reuse=tmp_path / "empty")
    with pytest.raises(DataError, match="another folder"):
        build_benchmark(tmp_path / "small", other, progress=False, reuse=tmp_path / "small", overwrite=True)


def test_cli_names_the_recipes(tmp_path):
    from typer.testing import CliRunner

    from m23d.cli.app import app

    res = CliRunner().invoke(app, ["data", "synth-v1", str(tmp_path / "b"), "--recipe", "synth-v9", "--quiet"])
    assert res.exit_code == 2
    assert "'synth-v9' is not one of" in res.output and "synth-v1w" in res.output
    res = CliRunner().invoke(
        app, ["data", "synth-v1", str(tmp_path / "b"), "--recipe", "synth-v1w", "--reuse", str(tmp_path), "--quiet"]
    )
    assert res.exit_code == 2 and "not a benchmark build" in res.output
