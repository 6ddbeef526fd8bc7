"""Pose-guided refinement (m23d_infer.postprocess.refine) on synthetic descriptors with a known pose."""

import json

import cv2
import numpy as np
import pytest

from m23d_infer.config import MatchingConfig
from m23d_infer.errors import ConfigError
from m23d_infer.metrics import rmse
from m23d_infer.postprocess.refine import ZBUFFER_TOLERANCE_M, guided_matches, refine_pose, refine_radii

H, W, DF = 60, 80, 16
K = np.array([[70.0, 0, 39.5], [0, 70.0, 29.5], [0, 0, 1]])


def _pose(rx=0.0, ry=0.0, tx=0.0, ty=0.0):
    R, _ = cv2.Rodrigues(np.array([rx, ry, 0.0]))
    return R, np.array([tx, ty, 0.0])


def _scene(seed=0, n=400):
    """A slanted wall of points 2-2.8 m away; every point's descriptor is written into the fine
    map at its projection under the identity pose; the other pixels hold unrelated descriptors."""
    rng = np.random.default_rng(seed)
    pix = np.stack([rng.integers(0, W, n), rng.integers(0, H, n)], 1)
    pix = np.unique(pix, axis=0)
    z = 2.0 + 0.01 * pix[:, 0]  # a smooth surface: no point hides another
    pts = np.concatenate([(pix - K[:2, 2]) / K[[0, 1], [0, 1]] * z[:, None], z[:, None]], axis=1)
    desc = rng.normal(size=(len(pix), DF)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    fmap = rng.normal(size=(DF, H, W)).astype(np.float32)
    fmap /= np.linalg.norm(fmap, axis=0, keepdims=True)
    fmap[:, pix[:, 1], pix[:, 0]] = desc.T
    return pts, desc, fmap, pix


def test_radii_schedule_and_bad_settings():
    assert refine_radii(MatchingConfig(refine_radius_px=12, refine_min_radius_px=3, refine_shrink=0.5)) == (12, 6, 3)
    assert refine_radii(MatchingConfig(refine_radius_px=0)) == ()
    assert refine_radii(MatchingConfig(refine_radius_px=2, refine_min_radius_px=3)) == (2,)
    for bad in (
        dict(refine_shrink=1.0),
        dict(refine_shrink=0.0),
        dict(refine_inlier_factor=0.0),
        dict(refine_radius_px=-1.0),
        dict(refine_min_radius_px=0.0),
    ):
        with pytest.raises(ConfigError):
            refine_radii(MatchingConfig(**bad))


def test_guided_matches_find_the_true_pixels_near_a_perturbed_pose():
    pts, desc, fmap, pix = _scene()
    R, t = _pose(tx=0.03)  # ~1 px off at 2-3 m
    found, idx, sim = guided_matches(R, t, K, fmap, desc, pts, radius=4)
    assert len(idx) > 0.8 * len(pts)
    assert np.mean(np.all(found == pix[idx], axis=1)) > 0.95 and np.all(sim <= 1.0 + 1e-5)
    # too small a window around a far-off pose cannot reach the true pixels
    far, idx2, _ = guided_matches(*_pose(tx=0.3), K, fmap, desc, pts, radius=1)
    assert np.mean(np.all(far == pix[idx2], axis=1)) < 0.1


@pytest.mark.parametrize("stride,radius", [(1, 5), (2, 6), (1, 0)])
def test_guided_matches_equal_a_brute_force_window_search(stride, radius):
    """The tiled search picks what an explicit argmax over each clipped window picks, to the bit."""
    pts, desc, fmap, _ = _scene(seed=3, n=600)
    fmap = np.ascontiguousarray(fmap[:, ::stride, ::stride])
    R, t = _pose(rx=0.02, ty=0.05)
    found, idx, sim = guided_matches(R, t, K, fmap, desc, pts, radius=radius, stride=stride)
    assert len(idx) > 100
    hs, ws = fmap.shape[1:]
    cam = pts[idx] @ R.T + t
    cell = np.rint((cam[:, :2] / cam[:, 2:] @ K[:2, :2].T + K[:2, 2]) / stride).astype(int)
    r = int(round(radius / stride))
    for k, (cu, cv) in enumerate(cell):
        us = np.clip(np.arange(cu - r, cu + r + 1), 0, ws - 1)
        vs = np.clip(np.arange(cv - r, cv + r + 1), 0, hs - 1)
        vv, uu = np.meshgrid(vs, us, indexing="ij")
        scores = np.einsum("dn,d->n", fmap[:, vv.ravel(), uu.ravel()], desc[idx[k]])
        best = int(scores.argmax())
        assert np.array_equal(found[k], [uu.ravel()[best] * stride, vv.ravel()[best] * stride])
        assert sim[k] == pytest.approx(scores[best], abs=1e-5)


def test_guided_matches_drop_points_behind_the_surface():
    pts, desc, fmap, _ = _scene(n=50)
    hidden = pts[:1] * (1.0 + 3 * ZBUFFER_TOLERANCE_M / pts[0, 2])  # same ray, well behind point 0
    _, idx, _ = guided_matches(
        np.eye(3), np.zeros(3), K, fmap, np.concatenate([desc, desc[:1]]), np.concatenate([pts, hidden]), radius=2
    )
    assert 0 in idx and len(pts) not in idx


def test_refine_pose_recovers_the_true_pose():
    pts, desc, fmap, _ = _scene(seed=1)
    R0, t0 = _pose(rx=0.02, ry=-0.03, tx=0.08, ty=-0.05)  # ~ 6 px off
    gt = np.eye(4)
    T0 = np.eye(4)
    T0[:3, :3], T0[:3, 3] = R0, t0
    cfg = MatchingConfig(refine_radius_px=12, refine_min_radius_px=2, refine_shrink=0.6)
    ref = refine_pose(R0, t0, K, fmap, desc, pts, cfg)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = ref.R, ref.t
    assert ref.refined and ref.radii == refine_radii(cfg) and ref.num_matches > 0.8 * len(pts)
    assert rmse(pts, T, gt) < 0.01 < rmse(pts, T0, gt)


def test_refine_pose_off_or_without_matches_keeps_the_pose():
    pts, desc, fmap, _ = _scene()
    R0, t0 = _pose(tx=0.05)
    off = refine_pose(R0, t0, K, fmap, desc, pts, MatchingConfig(refine_radius_px=0))
    assert not off.refined and np.array_equal(off.R, R0) and np.array_equal(off.t, t0)
    behind = refine_pose(R0, t0 - np.array([0, 0, 10.0]), K, fmap, desc, pts, MatchingConfig())
    assert not behind.refined and behind.num_matches == 0


def test_registrar_reports_the_refined_pose_with_its_inliers(tiny_model_path, tiny_scene):
    from m23d_infer import Registrar
    from m23d_infer.postprocess.pnp import reprojection_errors
    from m23d_infer.preprocess.image import prepare_image

    image, cloud, K = tiny_scene
    on, off = Registrar(tiny_model_path, num_threads=1), Registrar(tiny_model_path, num_threads=1)
    off.config = off.config.with_matching(refine_radius_px=0.0)
    a, b = on.register(image, cloud, K), off.register(image, cloud, K)
    assert a.pose_found and b.pose_found  # random weights still give RANSAC a pose
    assert "refine" in a.timings and b.timings["refine"] < 1e-3
    assert np.array_equal(a.pixels, b.pixels) and np.array_equal(a.points, b.points)  # same correspondences
    assert not np.allclose(a.T_cam_from_cloud, b.T_cam_from_cloud)
    # the reported inliers are those of the reported (refined) pose, in the model input's pixels
    prep = prepare_image(image, K, on.config.image_size())
    model_px = (a.pixels + 0.5) * np.asarray(prep.scale) - 0.5
    T = a.T_cam_from_cloud
    err, z = reprojection_errors(model_px, a.points, prep.K, None, T[:3, :3], T[:3, 3])
    assert np.array_equal(a.inliers, (err < on.config.matching.pnp_reprojection_px) & (z > 0))


def test_a_bad_refine_setting_is_refused_before_a_model_is_written_or_run(tiny_model_path, tmp_path):
    import onnx

    from m23d.export import copy_with_matching
    from m23d_infer import Registrar
    from m23d_infer.errors import ModelFormatError
    from m23d_infer.graph_io import META_CONFIG

    with pytest.raises(ConfigError, match="refine_shrink"):
        copy_with_matching(tiny_model_path, tmp_path / "bad.onnx", {"refine_shrink": 1.0})
    assert not (tmp_path / "bad.onnx").exists()
    # a model whose metadata was edited by hand: refused at load, naming the setting
    model = onnx.load(str(tiny_model_path))
    entry = next(p for p in model.metadata_props if p.key == META_CONFIG)
    cfg = json.loads(entry.value)
    cfg["matching"]["refine_shrink"] = 1.0
    entry.value = json.dumps(cfg)
    onnx.save(model, str(tmp_path / "edited.onnx"))
    with pytest.raises(ModelFormatError, match="refine_shrink"):
        Registrar(tmp_path / "edited.onnx")
