"""End to end: the bundled model registers the bundled sample (README's main job) with the right pose.

Runs the README's command through the CLI (no --model: the bundled one) and checks the pose against
the sample's ground truth with the published RR criterion (RMSE < 0.1 m), and that the overlay is written.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from m23d.cli.app import app
from m23d_infer.graph import DEFAULT_MODEL_PATH
from m23d_infer.io.readers import read_cloud, read_pose
from m23d_infer.metrics import MetricConfig, rmse

SAMPLE = Path(__file__).resolve().parents[1] / "examples" / "synth-sample"


@pytest.mark.skipif(not DEFAULT_MODEL_PATH.is_file(), reason=f"no bundled model at {DEFAULT_MODEL_PATH} yet")
def test_bundled_model_registers_the_bundled_sample(tmp_path):
    overlay = tmp_path / "overlay.png"
    res = CliRunner().invoke(
        app,
        [
            "register",
            str(SAMPLE / "image.png"),
            str(SAMPLE / "cloud.ply"),
            "--intrinsics",
            str(SAMPLE / "K.txt"),
            "--overlay",
            str(overlay),
        ],
    )
    assert res.exit_code == 0, res.output
    result = json.loads(res.stdout)
    assert result["success"], result["reason"]
    T = np.asarray(result["T_cam_from_cloud"])
    error = rmse(read_cloud(SAMPLE / "cloud.ply"), T, read_pose(SAMPLE / "gt_pose.txt"))
    assert error < MetricConfig.rmse_threshold, f"RMSE {error:.3f} m"
    picture = cv2.imread(str(overlay))
    assert picture is not None and picture.shape[:2] == cv2.imread(str(SAMPLE / "image.png")).shape[:2]
