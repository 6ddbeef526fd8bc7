"""The RGB-D pose (m23d_infer.postprocess.depth_pose, Registrar.register(depth_pose=True)) and its calibration."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from bench.calibrate_depth_pose import choose_rule, summarise
from m23d.cli.app import app
from m23d_infer.config import MatchingConfig
from m23d_infer.errors import ConfigError
from m23d_infer.graph import DEFAULT_MODEL_PATH
from m23d_infer.io.readers import read_cloud, read_depth, read_image, read_intrinsics, read_pose
from m23d_infer.metrics import MetricConfig, backproject_pixels, rmse
from m23d_infer.postprocess.depth_pose import _kabsch, _mutual_matches, _ransac, depth_points, depth_pose

SAMPLE = Path(__file__).resolve().parents[1] / "examples" / "synth-sample"
RIGHT = MetricConfig.rmse_threshold


def _rigid(rng):
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    q *= np.sign(np.linalg.det(q))
    return q, rng.uniform(-1, 1, 3)


@pytest.fixture(scope="module")
def sample():
    depth = read_depth(SAMPLE / "depth.png")
    return read_cloud(SAMPLE / "cloud.ply"), depth, read_intrinsics(SAMPLE / "K.txt"), read_pose(SAMPLE / "gt_pose.txt")


def test_kabsch_recovers_a_batch_of_rigid_motions():
    rng = np.random.default_rng(0)
    Rs, ts = zip(*(_rigid(rng) for _ in range(5)))
    P = rng.standard_normal((5, 6, 3))
    Q = np.einsum("bij,bnj->bni", np.array(Rs), P) + np.array(ts)[:, None]
    R, t = _kabsch(P, Q)
    np.testing.assert_allclose(R, np.array(Rs), atol=1e-9)
    np.testing.assert_allclose(t, np.array(ts), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)


def test_ransac_finds_the_motion_among_outliers_and_is_seeded():
    rng = np.random.default_rng(1)
    R, t = _rigid(rng)
    src = rng.uniform(-2, 2, (400, 3))
    dst = src @ R.T + t
    dst[:300] = rng.uniform(-2, 2, (300, 3))  # 75 % wrong matches
    T1 = _ransac(src, dst, 20000, 0.05, np.random.default_rng(5))
    T2 = _ransac(src, dst, 20000, 0.05, np.random.default_rng(5))
    np.testing.assert_array_equal(T1, T2)
    np.testing.assert_allclose(T1[:3, :3], R, atol=1e-6)
    np.testing.assert_allclose(T1[:3, 3], t, atol=1e-6)
    assert _ransac(src[:2], dst[:2], 100, 0.05, rng) is None


def test_mutual_matches_are_mutual_nearest_neighbours():
    rng = np.random.default_rng(2)
    a = rng.standard_normal((50, 33))
    b = np.concatenate([a[:20] + 1e-3, rng.standard_normal((30, 33)) * 5])
    m = _mutual_matches(a, b)
    assert {(i, i) for i in range(20)} <= set(map(tuple, m.tolist()))
    d = ((a[:, None] - b[None]) ** 2).sum(-1)
    for i, j in m:
        assert d[i].argmin() == j and d[:, j].argmin() == i
    assert _mutual_matches(a[:0], b).shape == (0, 2)


def test_depth_points_back_project_like_the_metrics(sample):
    _, depth, K, _ = sample
    pts = depth_points(depth, K, 6.0)
    v, u = np.nonzero((depth > 0) & (depth <= 6.0))
    np.testing.assert_allclose(pts, backproject_pixels(np.stack([u, v], 1), depth[v, u], K), atol=1e-12)
    np.testing.assert_allclose(depth_points(depth, K, 6.0, dist=np.zeros(5)), pts, atol=1e-9)
    assert len(depth_points(depth, K, 0.01)) == 0


def test_the_sample_depth_registers_to_its_cloud_from_any_frame(sample):
    cloud, depth, K, T_gt = sample
    cfg = MatchingConfig()
    cam = depth_points(depth, K, 6.0)
    R, t = _rigid(np.random.default_rng(3))  # the cloud in a frame of its own: FPFH needs no guess
    moved = cloud @ R.T + t
    T_move = np.eye(4)
    T_move[:3, :3], T_move[:3, 3] = R, t
    T_gt_moved = T_gt @ np.linalg.inv(T_move)
    dp = depth_pose(cam, moved, cfg, seed=0)
    assert dp.found and dp.source == "depth"
    assert rmse(moved, dp.T_cam_from_cloud, T_gt_moved) < 0.02
    assert dp.fitness >= cfg.depth_min_fitness and dp.rmse_m < cfg.depth_icp_distance_m
    again = depth_pose(cam, moved, cfg, seed=0)
    np.testing.assert_array_equal(again.T_cam_from_cloud, dp.T_cam_from_cloud)


def test_a_cloud_of_other_geometry_is_not_explained(sample):
    _, depth, K, _ = sample
    rng = np.random.default_rng(4)
    blob = rng.uniform(-1.5, 1.5, (20000, 3)) + [0, 0, 3]  # no surface at all
    dp = depth_pose(depth_points(depth, K, 6.0), blob, MatchingConfig(), seed=0)
    assert not dp.found or dp.fitness < MatchingConfig().depth_min_fitness
    few = depth_pose(depth_points(depth, K, 6.0)[:5], blob, MatchingConfig())
    assert not few.found and "too few" in few.reason


@pytest.mark.skipif(not DEFAULT_MODEL_PATH.is_file(), reason="no bundled model")
def test_registrar_depth_pose_on_the_sample(sample):
    from m23d_infer import Registrar

    cloud, depth, K, T_gt = sample
    image = read_image(SAMPLE / "image.png")
    reg = Registrar()
    plain = reg.register(image, cloud, K, depth=depth)
    rgbd = reg.register(image, cloud, K, depth=depth, depth_pose=True)
    assert plain.pose_source == "image" and plain.depth_fitness is None
    assert rgbd.success and rgbd.pose_source in ("depth", "image+depth")
    assert rmse(cloud, rgbd.T_cam_from_cloud, T_gt) < min(0.02, rmse(cloud, plain.T_cam_from_cloud, T_gt))
    assert rgbd.confidence == pytest.approx(rgbd.depth_fitness) and rgbd.timings["depth"] > 0
    assert rgbd.to_dict()["pose_source"] == rgbd.pose_source
    with pytest.raises(ConfigError, match="pass depth"):
        reg.register(image, cloud, K, depth_pose=True)
    with pytest.raises(ConfigError, match="drop search"):
        reg.register(image, cloud, K, depth=depth, depth_pose=True, search=True)


def test_cli_depth_pose_needs_depth_and_no_search(tmp_path):
    args = ["register", str(SAMPLE / "image.png"), str(SAMPLE / "cloud.ply"), "-k", str(SAMPLE / "K.txt")]
    res = CliRunner().invoke(app, args + ["--depth-pose"])
    assert res.exit_code == 2 and "add --depth" in res.output
    res = CliRunner().invoke(app, args + ["--depth", str(SAMPLE / "depth.png"), "--depth-pose", "--search"])
    assert res.exit_code == 2 and "drop --search" in res.output
    res = CliRunner().invoke(
        app, ["register-batch", "m.csv", "-o", str(tmp_path / "o.jsonl"), "--depth-pose", "--no-depth"]
    )
    assert res.exit_code == 2 and "drop --no-depth" in res.output


@pytest.mark.skipif(not DEFAULT_MODEL_PATH.is_file(), reason="no bundled model")
def test_cli_depth_pose_registers_the_sample(tmp_path):
    out = tmp_path / "r.json"
    args = ["register", str(SAMPLE / "image.png"), str(SAMPLE / "cloud.ply"), "-k", str(SAMPLE / "K.txt")]
    res = CliRunner().invoke(app, args + ["--depth", str(SAMPLE / "depth.png"), "--depth-pose", "--json", str(out)])
    assert res.exit_code == 0, res.output
    d = json.loads(out.read_text())
    assert d["success"] and d["depth_fitness"] > 0 and d["pose_source"] != "image"
    cloud = read_cloud(SAMPLE / "cloud.ply")
    assert rmse(cloud, np.array(d["T_cam_from_cloud"]), read_pose(SAMPLE / "gt_pose.txt")) < RIGHT


def _rec(kind, fitness, rmse_m, stability=0.1, found=True, subset="s"):
    return {
        "kind": kind,
        "fitness": fitness,
        "stability": stability,
        "rmse": rmse_m,
        "found": found,
        "subset": subset,
        "seconds": 1.0,
    }


def test_rule_choice_keeps_wrong_and_mismatched_within_bounds():
    recs = [_rec("pair", 0.9, 0.02)] * 18 + [_rec("pair", 0.6, 0.5), _rec("pair", 0.3, 0.01, stability=0.001)]
    recs += [_rec("mismatched", 0.95, np.inf, stability=0.003)] + [_rec("mismatched", 0.2, np.inf)] * 19
    s = summarise(recs, (0.5, 0.0))
    assert (s["pairs"], s["accepted"], s["accepted_wrong"], s["mismatched_accepted"]) == (20, 19, 1, 1)
    assert s["rr"] == pytest.approx(19 / 20) and s["accepted_rr"] == pytest.approx(18 / 20)
    assert summarise(recs, (0.5, 0.01))["mismatched_accepted"] == 0  # the sliding mismatch goes
    (fit, stab), met = choose_rule(recs, max_false_success=0.0, max_wrong=0.0)
    assert met and 0.6 < fit <= 0.9 and stab <= 0.1  # every right pose at 0.9 kept, the wrong one and the mismatch out
    s = summarise(recs, (fit, stab))
    assert (s["accepted"], s["accepted_wrong"], s["mismatched_accepted"]) == (18, 0, 0)
    (fit, stab), met = choose_rule(recs, max_false_success=0.0, max_wrong=0.0, stability_grid=(0.0,))
    assert met and fit > 0.95 and summarise(recs, (fit, stab))["accepted"] == 0  # fitness alone must drop them all
    bad = [_rec("pair", 0.9, 0.5), _rec("mismatched", 0.95, np.inf)]
    rule, met = choose_rule(bad, 0.0, 0.0)
    assert summarise(bad, rule)["accepted"] == 0 and summarise(bad, rule)["mismatched_accepted"] == 0


@pytest.mark.skipif(not DEFAULT_MODEL_PATH.is_file(), reason="no bundled model")
def test_register_batch_depth_pose_line(tmp_path):
    manifest = tmp_path / "m.csv"
    manifest.write_text(
        "id,image,cloud,intrinsics,depth\n"
        f"s,{SAMPLE / 'image.png'},{SAMPLE / 'cloud.ply'},{SAMPLE / 'K.txt'},{SAMPLE / 'depth.png'}\n"
        f"nodepth,{SAMPLE / 'image.png'},{SAMPLE / 'cloud.ply'},{SAMPLE / 'K.txt'},\n"
    )
    out = tmp_path / "o.jsonl"
    res = CliRunner().invoke(app, ["register-batch", str(manifest), "-o", str(out), "--depth-pose"])
    lines = {d["id"]: d for d in map(json.loads, out.read_text().splitlines())}
    assert lines["s"]["success"] and lines["s"]["pose_source"] != "image" and lines["s"]["depth_stability"] > 0
    assert lines["nodepth"]["error"].startswith("ConfigError") and "pass depth" in lines["nodepth"]["error"]
    assert res.exit_code in (0, 1), res.output


def test_stability_is_zero_for_a_plane_and_high_for_a_box_corner():
    from m23d_infer.postprocess.depth_pose import _stability

    g = np.stack(np.meshgrid(np.linspace(0, 1, 20), np.linspace(0, 1, 20)), -1).reshape(-1, 2)
    z = np.zeros((len(g), 1))
    plane = np.concatenate([g, z], 1)
    up = np.tile([0.0, 0.0, 1.0], (len(g), 1))
    assert _stability(plane, up) < 1e-9
    corner = np.concatenate([plane, np.concatenate([g[:, :1], z, g[:, 1:]], 1), np.concatenate([z, g], 1)])
    normals = np.concatenate([up, np.tile([0.0, 1.0, 0.0], (len(g), 1)), np.tile([1.0, 0.0, 0.0], (len(g), 1))])
    assert _stability(corner, normals) > 0.05
    assert _stability(corner[:5], normals[:5]) == 0.0


@pytest.mark.slow
@pytest.mark.skipif(not DEFAULT_MODEL_PATH.is_file(), reason="no bundled model")
def test_rgbd_pose_from_four_threads_matches_sequential(sample):
    from concurrent.futures import ThreadPoolExecutor

    from m23d_infer import Registrar

    cloud, depth, K, _ = sample
    image = read_image(SAMPLE / "image.png")
    R, t = _rigid(np.random.default_rng(6))
    clouds = [cloud, cloud @ R.T + t]  # two frames of the same cloud
    reg = Registrar()
    sequential = [reg.register(image, c, K, depth=depth, depth_pose=True) for c in clouds]
    with ThreadPoolExecutor(max_workers=4) as pool:
        threaded = list(
            pool.map(lambda i: reg.register(image, clouds[i], K, depth=depth, depth_pose=True), [0, 1, 1, 0])
        )
    for i, res in zip([0, 1, 1, 0], threaded):
        np.testing.assert_array_equal(res.T_cam_from_cloud, sequential[i].T_cam_from_cloud)
        assert (res.success, res.depth_fitness, res.depth_stability) == (
            sequential[i].success,
            sequential[i].depth_fitness,
            sequential[i].depth_stability,
        )
