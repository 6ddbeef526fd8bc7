"""`m23d register` and `m23d info` end to end on a random-initialised model: well-formed output."""
import json

import cv2
import numpy as np
from typer.testing import CliRunner

from m23d.cli.app import app
from m23d_infer.io.readers import write_cloud_ply

KEYS = {"success", "reason", "T_cam_from_cloud", "num_correspondences", "num_inliers", "timings"}


def _write_inputs(tmp_path, scene):
    image, cloud, K = scene
    cv2.imwrite(str(tmp_path / "img.png"), image[:, :, ::-1])
    write_cloud_ply(tmp_path / "cloud.ply", cloud)
    np.savetxt(tmp_path / "K.txt", K)
    return tmp_path / "img.png", tmp_path / "cloud.ply", tmp_path / "K.txt"


def test_register_prints_well_formed_json_and_writes_files(tmp_path, tiny_model_path, tiny_scene):
    img, cloud, K = _write_inputs(tmp_path, tiny_scene)
    out_json, overlay = tmp_path / "r.json", tmp_path / "overlay.png"
    res = CliRunner().invoke(app, ["register", str(img), str(cloud), "--intrinsics", str(K), "--model",
                                   str(tiny_model_path), "--json", str(out_json), "--overlay", str(overlay)])
    assert res.exit_code in (0, 1), res.output  # 1 = no trustworthy pose (random weights)
    printed = json.loads(res.stdout)
    assert KEYS <= set(printed) and printed == json.loads(out_json.read_text())
    T = np.asarray(printed["T_cam_from_cloud"])
    assert T.shape == (4, 4) and np.isfinite(T).all()
    assert printed["success"] == (res.exit_code == 0)
    if not printed["success"]:
        assert printed["reason"]
    for stage in ("preprocess", "graph", "postprocess", "pnp", "total"):
        assert printed["timings"][stage] >= 0
    picture = cv2.imread(str(overlay))
    assert picture is not None and picture.shape == tiny_scene[0].shape


def test_info_prints_the_metadata(tiny_model_path):
    res = CliRunner().invoke(app, ["info", str(tiny_model_path)])
    assert res.exit_code == 0, res.output
    info = json.loads(res.stdout)
    assert info["config"]["name"] == "tiny" and len(info["neighbor_limits"]) == 4
