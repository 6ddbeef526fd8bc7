"""bench/runtime.py's real-input mode: the inputs it builds and one run of it through the bundled model."""

import argparse
from pathlib import Path

import cv2
import numpy as np
import pytest

from m23d.bench.runtime import (
    K_TUM,
    SAMPLE,
    STAGES,
    TUM_DEPTH_SCALE,
    _shift_transform,
    format_real_table,
    make_real_inputs,
    run_real,
)


def _rgbd_folder(folder: Path, h=48, w=64) -> np.ndarray:
    rng = np.random.default_rng(0)
    depth = rng.uniform(1.0, 3.0, (h, w))
    depth[::5, ::7] = 0  # missing depth
    folder.mkdir()
    cv2.imwrite(str(folder / "color.png"), rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
    cv2.imwrite(str(folder / "depth.png"), np.round(depth * TUM_DEPTH_SCALE).astype(np.uint16))
    return depth


def test_a_frame_becomes_its_own_depth_moved_by_the_known_shift(tmp_path):
    depth = _rgbd_folder(tmp_path / "frame")
    desc = make_real_inputs(tmp_path / "in.npz", frame=str(tmp_path / "frame"), num_points=1000)
    data = np.load(tmp_path / "in.npz")
    assert data["cloud"].shape == (1000, 3) and desc["cloud_points"] == 1000 and desc["image_hw"] == [48, 64]
    assert np.allclose(data["T_gt"] @ _shift_transform(), np.eye(4)) and np.array_equal(data["K"], K_TUM)
    cam = data["cloud"] @ data["T_gt"][:3, :3].T + data["T_gt"][:3, 3]  # back in the camera frame
    uv = cam[:, :2] / cam[:, 2:] @ K_TUM[:2, :2].T + K_TUM[:2, 2]
    u, v = np.rint(uv).astype(int).T
    assert np.allclose(cam[:, 2], np.round(depth[v, u] * TUM_DEPTH_SCALE) / TUM_DEPTH_SCALE, atol=1e-5)
    again = make_real_inputs(tmp_path / "again.npz", frame=str(tmp_path / "frame"), num_points=1000)
    assert again == desc and np.array_equal(np.load(tmp_path / "again.npz")["cloud"], data["cloud"])  # seeded


def test_explicit_files_and_the_sample_layout(tmp_path):
    if not (SAMPLE / "image.png").is_file():
        pytest.skip("no bundled sample")
    desc = make_real_inputs(tmp_path / "s.npz", frame=str(SAMPLE))
    assert desc["name"] == "synth-sample" and np.isfinite(np.load(tmp_path / "s.npz")["T_gt"]).all()
    desc = make_real_inputs(
        tmp_path / "f.npz",
        image=str(SAMPLE / "image.png"),
        cloud=str(SAMPLE / "cloud.ply"),
        intrinsics=str(SAMPLE / "K.txt"),
    )
    assert desc["cloud_points"] > 0 and not np.isfinite(np.load(tmp_path / "f.npz")["T_gt"]).any()
    with pytest.raises(SystemExit):
        make_real_inputs(tmp_path / "x.npz", image=str(SAMPLE / "image.png"))


def _real_args(tmp_path, **changes) -> argparse.Namespace:
    """bench/runtime.py's options for one real-mode run on the sample, one thread, one run."""
    args = dict(
        image=None,
        cloud=None,
        intrinsics=None,
        frame=str(SAMPLE),
        real_points=20000,
        threads=[1],
        spin=["on"],
        arena=["on"],
        malloc=["on"],
        same_cloud=["off"],
        runs=1,
        warmup=0,
        model=None,
        cache=str(tmp_path),
        compare_reference=False,
        depth=None,
        depth_pose=False,
    )
    return argparse.Namespace(**{**args, **changes})


@pytest.mark.slow
def test_real_mode_times_every_stage_and_the_reference_gives_the_same_pose(tmp_path):
    from m23d_infer.graph import DEFAULT_MODEL_PATH

    if not DEFAULT_MODEL_PATH.is_file() or not (SAMPLE / "image.png").is_file():
        pytest.skip("no bundled model or sample")
    args = _real_args(tmp_path, arena=["off", "on"], compare_reference=True)
    real = run_real(args)
    assert [c["arena"] for c in real["cases"]] == [False, True]
    for case in real["cases"]:
        rt = case["runtime"]
        assert set(rt["variants"]) == {"fast", "reference"} and set(rt["variants"]["fast"]) == set(STAGES)
        assert rt["same_as_reference"] and rt["peak_rss_mib"] > 0 and "rre_deg" in rt
    off, on = (c["runtime"] for c in real["cases"])  # the memory arena changes no result
    assert (off["num_inliers"], off["rre_deg"], off["rte_m"]) == (on["num_inliers"], on["rre_deg"], on["rte_m"])
    table = format_real_table({"real": real, "runs": 1})
    assert "synth-sample" in table and "reference" in table and "| arena |" in table.replace("  ", " ")


@pytest.mark.slow
def test_real_mode_compares_the_malloc_thresholds(tmp_path):
    from m23d_infer.graph import DEFAULT_MODEL_PATH

    if not DEFAULT_MODEL_PATH.is_file() or not (SAMPLE / "image.png").is_file():
        pytest.skip("no bundled model or sample")
    # three warm-up calls: the second call still grows the heap (~16k faults either way on the sample), from the
    # fourth on the thresholds hold it (2 faults against ~1,900 without them)
    real = run_real(_real_args(tmp_path, malloc=["off", "on"], warmup=3))
    assert [c["malloc"] for c in real["cases"]] == [False, True]
    off, on = (c["runtime"] for c in real["cases"])
    assert (off["num_inliers"], off["rre_deg"], off["rte_m"]) == (on["num_inliers"], on["rre_deg"], on["rte_m"])
    assert on["page_faults_per_call"] < off["page_faults_per_call"]  # the point of the thresholds
    assert "| malloc |" in format_real_table({"real": real, "runs": 1}).replace("  ", " ")


@pytest.mark.slow
def test_real_mode_times_the_cloud_reused(tmp_path):
    from m23d_infer.graph import DEFAULT_MODEL_PATH

    if not DEFAULT_MODEL_PATH.is_file() or not (SAMPLE / "image.png").is_file():
        pytest.skip("no bundled model or sample")
    real = run_real(_real_args(tmp_path, same_cloud=["off", "on"], warmup=2))  # the second call cuts the graph
    assert [c["same_cloud"] for c in real["cases"]] == [False, True]
    off, on = (c["runtime"] for c in real["cases"])
    assert not off["cloud_reused"] and on["cloud_reused"]
    assert (off["num_inliers"], off["rre_deg"], off["rte_m"]) == (on["num_inliers"], on["rre_deg"], on["rte_m"])
    assert "| same cloud |" in format_real_table({"real": real, "runs": 1}).replace("  ", " ")


@pytest.mark.slow
def test_real_mode_times_the_rgbd_pose(tmp_path):
    from m23d_infer.graph import DEFAULT_MODEL_PATH

    if not DEFAULT_MODEL_PATH.is_file() or not (SAMPLE / "depth.png").is_file():
        pytest.skip("no bundled model or sample")
    args = _real_args(tmp_path, depth_pose=True)
    real = run_real(args)
    rt = real["cases"][0]["runtime"]
    assert real["input"]["depth_pose"] and rt["variants"]["fast"]["depth"]["median"] > 0
    assert rt["success"] and rt["rte_m"] < 0.05
