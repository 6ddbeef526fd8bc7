"""scripts/evaluate_run.sh end to end on a random tiny checkpoint and a toy split: every record the docs
cite is written under the checkpoint's step, and the models it evaluates carry the settings it says."""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")

from m23d_infer import Registrar
from m23d_infer.config import tiny_config

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "evaluate_run.sh"
STEPS = 7


def _run(*args, env=None):
    path = os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])  # this venv's m23d
    return subprocess.run(
        ["bash", str(SCRIPT), *map(str, args)],
        capture_output=True,
        text=True,
        env={**os.environ, "PATH": path, **(env or {})},
    )


@pytest.fixture(scope="module")
def evaluated(make_tiny_checkpoint, tmp_path_factory):
    # the bundled sample is 240x320: the tiny widths at that size (a 4:3 model, sizes in multiples of 80)
    cfg = dataclasses.replace(tiny_config(), image_height=240, image_width=320)
    ckpt, meta = make_tiny_checkpoint(cfg, provenance={"steps": STEPS})
    shutil.copy(meta / "val.pkl", meta / "test.pkl")  # the script evaluates on test
    folder = tmp_path_factory.mktemp("evaluate_run")
    records, models = folder / "records", folder / "models"
    proc = _run(ckpt, records, meta, meta, env={"MODELS": str(models), "CAL_EVERY": "1", "GEN_PAIRS": "1"})
    return proc, records, models


@pytest.mark.slow
def test_writes_every_record_named_by_the_step(evaluated):
    proc, records, models = evaluated
    assert proc.returncode == 0, proc.stderr
    S = STEPS
    names = {
        f"calibrate_acceptance-{S}-every1.txt",
        f"test-{S}-refine.json",
        f"test-{S}.json",
        f"sample-{S}.json",
        f"generalisation-{S}.json",
        f"generalisation-{S}.txt",
        f"generalisation-{S}-toy.json",
        f"generalisation-{S}-toy.txt",
    }
    if "skipped the real TUM frame" not in proc.stdout:  # bench/eval_realdata.py found the frame
        names.add(f"realdata_tum-{S}-refine.txt")
    assert {p.name for p in records.iterdir()} == names
    assert "chosen:" in (records / f"calibrate_acceptance-{S}-every1.txt").read_text()
    for name in (f"test-{S}-refine.json", f"test-{S}.json"):
        mean = json.loads((records / name).read_text())["mean"]
        assert mean["pairs"] == 2 and 0.0 <= mean["ir"] <= 1.0
    sample = json.loads((records / f"sample-{S}.json").read_text())
    assert sample["wall_s"] > 0 and len(sample["T_cam_from_cloud"]) == 4
    assert (sample["rmse_m"] is None) == (not sample["pose_found"])
    assert (models / f"overlay-{S}.png").stat().st_size > 0


@pytest.mark.slow
def test_evaluated_models_carry_the_calibrated_rule_and_the_pnp_only_setting(evaluated):
    proc, records, models = evaluated
    assert proc.returncode == 0, proc.stderr
    exported = Registrar(models / f"m23d-{STEPS}-exported.onnx").config.matching
    calibrated = Registrar(models / f"m23d-{STEPS}.onnx").config.matching
    pnp_only = Registrar(models / f"m23d-{STEPS}-pnponly.onnx").config.matching
    # the rule the calibration chose, as it printed it, is the one the evaluated model carries
    chosen = next(
        line
        for line in (records / f"calibrate_acceptance-{STEPS}-every1.txt").read_text().splitlines()
        if line.startswith("chosen:")
    )
    c = calibrated
    assert f"inl>={c.min_inliers} ratio>={c.min_inlier_ratio:g} cov>={c.min_inlier_coverage:.3g}" in chosen
    assert calibrated.refine_radius_px == exported.refine_radius_px > 0
    assert pnp_only.refine_radius_px == 0
    assert dataclasses.replace(pnp_only, refine_radius_px=calibrated.refine_radius_px) == calibrated


def test_names_a_missing_split(tmp_path):
    proc = _run(tmp_path / "none.pt", tmp_path / "records", tmp_path)
    assert proc.returncode == 2 and f"{tmp_path}/val.pkl not found" in proc.stderr
