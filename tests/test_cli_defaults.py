"""CLI defaults that match the model card and never destroy data (through typer's CliRunner):
`m23d export` writes beside the checkpoint and replaces nothing without --force, a checkpoint carries its
calibrated acceptance rule into its exports, `m23d info` summarises the bundled model, `m23d --version`,
every --help fits 80 columns, closed choices are enums."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import sys
from importlib.metadata import version
from pathlib import Path

import click
import pytest
import typer
from stubs import acceptance_record
from typer.testing import CliRunner

from m23d.cli import choices
from m23d.cli.app import app

ROOT = Path(__file__).resolve().parents[1]
WIDTH = {"terminal_width": 80, "env": {"COLUMNS": "80"}}


def _runner() -> CliRunner:
    try:
        return CliRunner(mix_stderr=False)  # click < 8.2
    except TypeError:
        return CliRunner()


def _calibration_script():
    path = ROOT / "bench" / "calibrate_acceptance.py"
    spec = importlib.util.spec_from_file_location("calibrate_acceptance_cli", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


# --------------------------------------------------------------------------- export: where it writes, --force
@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A run folder holding a random-initialised tiny checkpoint (no rule stored) and its default export."""
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import torch

    from m23d.models import build_matcher, save_checkpoint
    from m23d_infer.config import tiny_config

    torch.manual_seed(0)
    run = tmp_path_factory.mktemp("run")
    ckpt = save_checkpoint(run / "last.pt", build_matcher(tiny_config()), (16, 20, 24, 28), {"train_data": "toy"})
    cwd, here = tmp_path_factory.mktemp("cwd"), os.getcwd()
    os.chdir(cwd)  # where the old default (./model.onnx) would have gone
    try:
        res = _runner().invoke(app, ["export", str(ckpt), "--no-verify"])
    finally:
        os.chdir(here)
    return ckpt, res, sorted(p.name for p in cwd.iterdir())


def test_export_writes_beside_the_checkpoint_and_says_which_rule_it_gets(tiny_run):
    ckpt, res, cwd_files = tiny_run
    assert res.exit_code == 0, res.output
    assert ckpt.with_suffix(".onnx").is_file() and cwd_files == []  # no ./model.onnx
    warnings = [line for line in res.stderr.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1, res.stderr
    assert "no calibrated acceptance rule" in warnings[0]
    assert "'tiny' preset's default rule" in warnings[0]
    from m23d_infer.config import tiny_config

    m = tiny_config().matching
    assert f"min_inliers={m.min_inliers}" in warnings[0] and f"min_inlier_ratio={m.min_inlier_ratio:g}" in warnings[0]


def test_export_never_replaces_an_existing_output_without_force(tiny_run, tmp_path):
    ckpt, _, _ = tiny_run
    model = ckpt.with_suffix(".onnx")
    before = model.read_bytes()
    res = _runner().invoke(app, ["export", str(ckpt), "--no-verify"])
    assert res.exit_code == 2, res.output
    assert "--force" in res.stderr and "-o" in res.stderr and "Traceback" not in res.output
    assert model.read_bytes() == before
    # an ONNX model copied with new settings: -o is needed, an existing one is kept without --force
    res = _runner().invoke(app, ["export", str(model), "--set", "fine_topk=2"])
    assert res.exit_code == 2 and "-o" in res.stderr, res.output
    taken = tmp_path / "taken.onnx"
    taken.write_bytes(b"keep me")
    res = _runner().invoke(app, ["export", str(model), "-o", str(taken), "--set", "fine_topk=2"])
    assert res.exit_code == 2 and "--force" in res.stderr and taken.read_bytes() == b"keep me", res.output
    res = _runner().invoke(app, ["export", str(model), "-o", str(taken), "--set", "fine_topk=2", "--force"])
    assert res.exit_code == 0, res.output
    from m23d_infer.graph import read_model_info

    assert read_model_info(taken).config.matching.fine_topk == 2


def test_export_force_replaces_and_pnp_method_is_stored(tiny_run):
    ckpt, _, _ = tiny_run
    res = _runner().invoke(app, ["export", str(ckpt), "--no-verify", "--force", "--pnp-method", "sqpnp"])
    assert res.exit_code == 0, res.output
    from m23d_infer.graph import read_model_info

    info = read_model_info(ckpt.with_suffix(".onnx"))
    assert info.config.matching.pnp_method == "sqpnp"
    assert info.provenance["matching_overrides"] == {"pnp_method": "sqpnp"}


def test_quantize_never_replaces_an_existing_output_without_force(tiny_model_path, tmp_path):
    pytest.importorskip("onnx")
    out = tmp_path / "q.onnx"
    out.write_bytes(b"keep me")
    res = _runner().invoke(app, ["quantize", str(tiny_model_path), "-o", str(out)])
    assert res.exit_code == 2 and "--force" in res.stderr and out.read_bytes() == b"keep me", res.output
    res = _runner().invoke(app, ["quantize", str(tiny_model_path), "-o", str(out), "--force", "--ops", "matmul"])
    assert res.exit_code == 0, res.output
    assert out.read_bytes() != b"keep me"


# --------------------------------------------------------------------------- the calibrated rule in a checkpoint
def _records():
    real = [acceptance_record("matched", s, 120, 240, 0.75, 0.02) for s in "abab"]
    mismatched = [acceptance_record("mismatched", s, 9, 200, 0.125) for s in "abab"]
    return real + mismatched


def test_calibration_stores_its_rule_in_the_checkpoint_and_export_uses_it(tiny_run, tmp_path):
    from m23d_infer.graph import read_model_info

    src, _, _ = tiny_run
    ckpt = tmp_path / "run" / "last.pt"
    ckpt.parent.mkdir()
    shutil.copy(src, ckpt)
    records = tmp_path / "records.json"
    records.write_text(json.dumps(_records()))
    cal = _calibration_script()
    model = src.with_suffix(".onnx")
    matching = read_model_info(model).config.matching
    chosen, _, feasible = cal.choose_rule(_records(), coverage_grid=matching.coverage_grid)
    rule = cal.Rule(**chosen["rule"])
    assert feasible and rule != cal.Rule(matching.min_inliers, matching.min_inlier_ratio, matching.min_inlier_coverage)
    assert cal.main(["--from-records", str(records), "--model", str(model), "--write-checkpoint", str(ckpt)]) == 0

    from m23d.models.checkpoint import load_checkpoint

    stored = load_checkpoint(ckpt)
    entry = stored.provenance["acceptance_rule"]
    assert cal.Rule(entry["min_inliers"], entry["min_inlier_ratio"], entry["min_inlier_coverage"]) == rule
    assert entry["calibration"]["by"] == "bench/calibrate_acceptance.py" and entry["calibration"]["feasible"]
    assert stored.provenance["train_data"] == "toy"  # the rest of the provenance is kept
    assert stored.neighbor_limits == (16, 20, 24, 28)

    res = _runner().invoke(app, ["export", str(ckpt), "--no-verify"])
    assert res.exit_code == 0, res.output
    assert "warning" not in res.stderr
    m = read_model_info(ckpt.with_suffix(".onnx")).config.matching
    assert cal.Rule(m.min_inliers, m.min_inlier_ratio, m.min_inlier_coverage) == rule
    summary = _runner().invoke(app, ["info", str(ckpt.with_suffix(".onnx"))])
    assert summary.exit_code == 0 and "calibrated, carried by the checkpoint" in summary.stdout, summary.output
    assert f"min_inliers={rule.min_inliers}" in summary.stdout

    # --set still wins over the stored rule
    res = _runner().invoke(
        app, ["export", str(ckpt), "-o", str(tmp_path / "set.onnx"), "--no-verify", "--set", "min_inliers=7"]
    )
    assert res.exit_code == 0, res.output
    m = read_model_info(tmp_path / "set.onnx").config.matching
    assert (m.min_inliers, m.min_inlier_coverage) == (7, rule.min_inlier_coverage)


def test_calibration_refuses_a_checkpoint_of_another_model(tiny_run, tmp_path):
    from m23d.models import build_matcher, save_checkpoint
    from m23d_infer.config import tiny_config

    src, _, _ = tiny_run
    other = save_checkpoint(tmp_path / "other.pt", build_matcher(tiny_config()), (9, 9, 9, 9))
    before = other.read_bytes()
    records = tmp_path / "records.json"
    records.write_text(json.dumps(_records()))
    cal = _calibration_script()
    code = cal.main(
        ["--from-records", str(records), "--model", str(src.with_suffix(".onnx")), "--write-checkpoint", str(other)]
    )
    assert code == 2 and other.read_bytes() == before


# --------------------------------------------------------------------------- info, --version
def test_info_defaults_to_the_bundled_model_with_a_short_summary():
    from m23d_infer.graph import DEFAULT_MODEL_PATH, read_model_info

    if not DEFAULT_MODEL_PATH.is_file():
        pytest.skip("no bundled model")
    meta = read_model_info(DEFAULT_MODEL_PATH)
    res = _runner().invoke(app, ["info"], **WIDTH)
    assert res.exit_code == 0, res.output
    text = res.stdout
    h, w = meta.config.image_size()
    for part in (
        meta.config.name,
        f"{h}x{w}",
        "MiB",
        "acceptance",
        f"min_inliers={meta.config.matching.min_inliers}",
        "training",
        "m23d info --json",
    ):
        assert part in text, (part, text)
    lines = text.splitlines()
    assert len(lines) <= 12 and max(len(line) for line in lines[1:]) <= 80, text  # [0]: the model's path
    dump = json.loads(_runner().invoke(app, ["info", "--json"]).stdout)
    assert dump["config"] == json.loads(json.dumps(meta.config.to_dict())) and dump["provenance"] == meta.provenance
    assert set(dump) == {"path", "format_version", "config", "neighbor_limits", "provenance", "metadata_keys"}


def test_info_of_a_missing_model_is_one_line(tmp_path):
    res = _runner().invoke(app, ["info", str(tmp_path / "nope.onnx")])
    assert res.exit_code == 2 and "does not exist" in res.stderr and "Traceback" not in res.output


def test_version():
    res = _runner().invoke(app, ["--version"])
    assert res.exit_code == 0 and res.stdout.strip() == f"m23d {version('m23d')}"


# --------------------------------------------------------------------------- --help at 80 columns
def _commands(group: click.Command, path=()):
    yield path, group
    for name, sub in getattr(group, "commands", {}).items():
        yield from _commands(sub, (*path, name))


def test_every_help_fits_80_columns_with_whole_option_names():
    root = typer.main.get_command(app)
    seen = 0
    for path, command in _commands(root):
        res = _runner().invoke(app, [*path, "--help"], **WIDTH)
        assert res.exit_code == 0, (path, res.output)
        lines = res.stdout.splitlines()
        assert "…" not in res.stdout, (path, res.stdout)
        assert max(map(len, lines)) <= 80, (path, [line for line in lines if len(line) > 80])
        words = set(res.stdout.replace(",", " ").replace("/", " ").split())
        for param in command.params:
            for opt in (*param.opts, *param.secondary_opts):
                if opt.startswith("-"):
                    assert opt in words, (path, opt, res.stdout)
        if isinstance(command, click.Group):  # the command list is not cut short either
            listing = res.stdout.split("Commands:", 1)[1].splitlines()
            assert not [line for line in listing if line.rstrip().endswith("...")], (path, res.stdout)
        seen += 1
    assert seen >= 13


def test_overlay_help_says_what_the_colours_mean():
    text = " ".join(_runner().invoke(app, ["register", "--help"], **WIDTH).stdout.split())
    for part in ("red near", "blue far", "green dots", "inlier", "dimmed", "failure reason"):
        assert part in text, (part, text)


# --------------------------------------------------------------------------- closed choices are enums
def test_choices_are_the_librarys_names():
    from m23d.data.benchmark import RECIPES
    from m23d.export.onnx_export import EXPORTERS
    from m23d.export.quantize import OP_SETS
    from m23d.train.config import MASK_STRATEGIES
    from m23d_infer.config import PNP_METHOD_NAMES, PRESETS

    def values(enum):
        return [m.value for m in enum]

    assert values(choices.Exporter) == list(EXPORTERS)
    assert values(choices.QuantOps) == list(OP_SETS)
    assert values(choices.MaskStrategy) == list(MASK_STRATEGIES)
    assert values(choices.Recipe) == list(RECIPES)
    assert values(choices.Preset) == list(PRESETS)
    assert values(choices.PnPMethod) == list(PNP_METHOD_NAMES)


@pytest.mark.parametrize(
    "command, option, enum",
    [
        (["export", "x.pt"], "--exporter", choices.Exporter),
        (["export", "x.pt"], "--pnp-method", choices.PnPMethod),
        (["quantize", "x.onnx", "-o", "y.onnx"], "--ops", choices.QuantOps),
        (["train", "-d", "d", "-o", "o"], "--config", choices.Preset),
        (["train", "-d", "d", "-o", "o"], "--mask-strategy", choices.MaskStrategy),
        (["bench"], "--config", choices.Preset),
        (["bench"], "--spin", choices.Spin),
        (["data", "synth-v1", "out"], "--recipe", choices.Recipe),
    ],
)
def test_closed_choices_are_listed_and_others_refused(command, option, enum, tmp_path):
    text = _runner().invoke(app, [*command[: 1 + (command[0] == "data")], "--help"], **WIDTH).stdout
    flat = "".join(text.split())
    for member in enum:
        assert member.value in flat, (option, member.value, text)
    res = _runner().invoke(app, [*command, option, "no-such-choice"])
    assert res.exit_code == 2 and "is not one of" in res.output and "Traceback" not in res.output, res.output


def test_enum_choices_reach_the_code_as_plain_strings(monkeypatch, tmp_path):
    import m23d.bench.runtime as bench_runtime
    import m23d.train.trainer as trainer

    seen = {}
    monkeypatch.setattr(bench_runtime, "main", lambda argv: seen.setdefault("bench", argv))
    res = _runner().invoke(
        app,
        ["bench", "--config", "tiny", "--spin", "off", "--spin", "on", "--no-eager", "--out", str(tmp_path / "b.json")],
    )
    assert res.exit_code == 0, res.output
    argv = seen["bench"]
    assert argv[argv.index("--configs") + 1] == "tiny" and type(argv[argv.index("--configs") + 1]) is str
    assert argv[argv.index("--spin") + 1 : argv.index("--spin") + 3] == ["off", "on"]

    def fake_train(data, out, config, train_cfg, **kwargs):
        seen["train"] = (config, train_cfg.mask_strategy)
        raise RuntimeError("stop here")

    monkeypatch.setattr(trainer, "train", fake_train)
    res = _runner().invoke(
        app,
        [
            "train",
            "-d",
            str(tmp_path),
            "-o",
            str(tmp_path / "run"),
            "-c",
            "tiny",
            "--mask-strategy",
            "random",
            "--no-progress",
        ],
    )
    assert isinstance(res.exception, RuntimeError), res.output
    assert seen["train"] == ("tiny", "random") and all(type(v) is str for v in seen["train"])
