"""The fast postprocess paths against their references.

* Pose-guided refinement (refine.refine_pose, refine._WindowSearch) against refine._refine_pose_reference and
  refine._guided_reference: the same matches, similarities and poses, to the bit, with the same pose fit
  (``fit="numpy"``); with OpenCV's fits (the reference's default) the same radii and poses within 1e-6.
* Fine matching's single-thread-sized products (matching._FINE_GEMM_MAX_MNK) against one product per pair
  (``_FINE_GEMM_MAX_MNK = 0``): the same matches in the same order, scores within float32 rounding.
"""

from pathlib import Path

import cv2
import numpy as np
import pytest

from m23d_infer.config import MatchingConfig
from m23d_infer.metrics import rotation_error_deg
from m23d_infer.postprocess import matching, refine
from m23d_infer.postprocess.refine import _FineInputs, _guided_reference, _refine_pose_reference, refine_pose

H, W, DF = 60, 80, 16
K = np.array([[70.0, 0, 39.5], [0, 70.0, 29.5], [0, 0, 1]])
ROOT = Path(__file__).resolve().parents[1]
TUM = ROOT.parent / "shared" / "realdata" / "tum-frame"


def _pose(rx=0.0, ry=0.0, tx=0.0, ty=0.0):
    R, _ = cv2.Rodrigues(np.array([rx, ry, 0.0]))
    return R, np.array([tx, ty, 0.0])


def _scene(seed=0, n=600, smooth=False, levels=None, h=H, w=W, df=DF):
    """A wall of points 2-2.8 m away whose descriptors are written into the fine map at their projections.
    ``smooth``: the map is a blurred random field (neighbouring pixels nearly equal: near-ties everywhere);
    ``levels``: descriptors quantised to that many values per channel (exact ties)."""
    rng = np.random.default_rng(seed)
    pix = np.unique(np.stack([rng.integers(0, w, n), rng.integers(0, h, n)], 1), axis=0)
    z = 2.0 + 0.01 * pix[:, 0]
    kk = np.array([[70.0 * w / W, 0, (w - 1) / 2], [0, 70.0 * w / W, (h - 1) / 2], [0, 0, 1]])
    pts = np.concatenate([(pix - kk[:2, 2]) / kk[[0, 1], [0, 1]] * z[:, None], z[:, None]], axis=1)
    fmap = rng.normal(size=(df, h, w)).astype(np.float32)
    if smooth:
        fmap = np.stack([cv2.GaussianBlur(c, (0, 0), 3.0) for c in fmap])
    if levels:
        fmap = np.round(fmap * levels) / levels
    fmap /= np.linalg.norm(fmap, axis=0, keepdims=True) + 1e-12
    desc = fmap[:, pix[:, 1], pix[:, 0]].T.copy()
    desc += 0.05 * rng.normal(size=desc.shape).astype(np.float32)
    if levels:
        desc = np.round(desc * levels) / levels
    desc /= np.linalg.norm(desc, axis=1, keepdims=True) + 1e-12
    return pts, desc.astype(np.float32), fmap.astype(np.float32), kk


def _same(a, b):
    return all(x.dtype == y.dtype and np.array_equal(x, y, equal_nan=x.dtype.kind == "f") for x, y in zip(a, b))


@pytest.mark.parametrize("kind", ["random", "smooth", "ties"])
@pytest.mark.parametrize("stride,radius", [(1, 12), (1, 5), (2, 6), (1, 0), (1, 2.4)])
def test_window_search_equals_the_reference(kind, stride, radius):
    pts, desc, fmap, kk = _scene(seed=3, smooth=kind == "smooth", levels=2 if kind == "ties" else None)
    fmap = np.ascontiguousarray(fmap[:, ::stride, ::stride])
    fine = _FineInputs.build(fmap, desc, pts)
    for R, t in [_pose(rx=0.02, ty=0.05), _pose(ry=-0.04, tx=0.1), _pose()]:
        ref = _guided_reference(fine, R, t, kk, radius, stride, None)
        fast = refine.guided_matches(R, t, kk, fmap, desc, pts, radius, stride)
        assert len(ref[1]) > 100 and _same(ref, fast)


def test_ties_are_broken_as_the_reference_breaks_them():
    """A constant map: every window pixel ties; the reference takes the first (top-left, clipped) one."""
    pts, desc, _, kk = _scene(seed=1)
    fmap = np.ones((DF, H, W), np.float32) / np.sqrt(DF)
    fine = _FineInputs.build(fmap, desc, pts)
    ref = _guided_reference(fine, np.eye(3), np.zeros(3), kk, 4, 1, None)
    fast = refine.guided_matches(np.eye(3), np.zeros(3), kk, fmap, desc, pts, 4)
    assert _same(ref, fast)


def test_window_search_with_distortion_and_window_reuse():
    pts, desc, fmap, kk = _scene(seed=5, smooth=True)
    dist = np.array([0.05, -0.02, 0.001, 0.0, 0.0])
    fine = _FineInputs.build(fmap, desc, pts)
    search = refine._WindowSearch(fine, 1, 12, keep=True)
    R, t = _pose(rx=0.01)
    for k, radius in enumerate((12, 8.4, 5.9, 4.1, 3)):  # later windows read from the kept ones
        R, t = _pose(rx=0.01 + 0.002 * k, tx=0.004 * k)
        assert _same(_guided_reference(fine, R, t, kk, radius, 1, dist), search.search(R, t, kk, radius, dist))
    assert search.kept and search.kept_scores > 0


def test_dense_tiles_are_split_into_single_thread_products(monkeypatch):
    """A tile with more points than one single-thread product takes is scored in several products, alike."""
    monkeypatch.setattr(refine, "SINGLE_THREAD_GEMM_MNK", 3000)  # r = 5, tile 12: 7 points a product
    pts, desc, fmap, kk = _scene(seed=6, n=2000, smooth=True)
    R, t = _pose(rx=0.01, tx=0.02)
    fine = _FineInputs.build(fmap, desc, pts)
    assert _same(_guided_reference(fine, R, t, kk, 5, 1, None), refine.guided_matches(R, t, kk, fmap, desc, pts, 5))


def test_non_finite_descriptors_fall_back_to_the_reference():
    pts, desc, fmap, kk = _scene(seed=2)
    fmap[:, 10:20, 30:40] = np.nan
    fine = _FineInputs.build(fmap, desc, pts)
    R, t = _pose(tx=0.02)
    assert _same(_guided_reference(fine, R, t, kk, 5, 1, None), refine.guided_matches(R, t, kk, fmap, desc, pts, 5))


@pytest.mark.parametrize("cache,chunk", [(None, None), (0, None), (None, 700)])
def test_refine_pose_equals_the_reference(monkeypatch, cache, chunk):
    """Same pose, radii and match count, with the kept windows, without them (memory cap) and in small chunks."""
    if cache is not None:
        monkeypatch.setattr(refine, "WINDOW_CACHE_SCORES", cache)
    if chunk is not None:
        monkeypatch.setattr(refine, "_WINDOW_CHUNK_SCORES", chunk)
    cfg = MatchingConfig(refine_radius_px=12, refine_min_radius_px=2, refine_shrink=0.6)
    for seed, smooth in ((1, False), (4, True)):
        pts, desc, fmap, kk = _scene(seed=seed, smooth=smooth)
        R0, t0 = _pose(rx=0.02, ry=-0.03, tx=0.08, ty=-0.05)
        a = _refine_pose_reference(R0, t0, kk, fmap, desc, pts, cfg, fit="numpy")
        b = refine_pose(R0, t0, kk, fmap, desc, pts, cfg)
        assert a.refined and a.radii == b.radii and a.num_matches == b.num_matches
        assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t)
        _assert_close_to_opencvs_fits(_refine_pose_reference(R0, t0, kk, fmap, desc, pts, cfg), b)


def test_refine_point_budget_is_an_even_subset_and_both_paths_agree():
    """refine_max_points: the budgeted search matches an evenly spaced subset of the visible points (the same
    subset for the reference and the fast path), and the refined poses are the same to the bit."""
    pts, desc, fmap, kk = _scene(seed=7, smooth=True)
    fine = _FineInputs.build(fmap, desc, pts)
    R, t = _pose(rx=0.01, tx=0.02)
    all_idx, _ = refine._visible_cells(fine, R, t, kk, 1, None)
    idx, cell = refine._visible_cells(fine, R, t, kk, 1, None, max_points=100)
    assert len(all_idx) > 300 and len(idx) == len(cell) == 100
    assert np.array_equal(idx, all_idx[(np.arange(100) * len(all_idx)) // 100])
    assert np.array_equal(refine._visible_cells(fine, R, t, kk, 1, None, max_points=10**6)[0], all_idx)
    search = refine._WindowSearch(fine, 1, 12, keep=True)
    assert _same(_guided_reference(fine, R, t, kk, 12, 1, None, 100), search.search(R, t, kk, 12, None, 100))
    cfg = MatchingConfig(refine_radius_px=12, refine_min_radius_px=3, refine_max_points=150)
    R0, t0 = _pose(rx=0.02, ry=-0.03, tx=0.08, ty=-0.05)
    a = _refine_pose_reference(R0, t0, kk, fmap, desc, pts, cfg, fit="numpy")
    b = refine_pose(R0, t0, kk, fmap, desc, pts, cfg)
    assert a.refined and a.radii == b.radii and a.num_matches == b.num_matches == 150
    assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t)


def test_fit_inlier_test_equals_opencvs():
    rng = np.random.default_rng(0)
    obj = rng.uniform([-1, -1, 2], [1, 1, 3], (500, 3))
    rvec, tvec = np.array([[0.01], [0.02], [-0.01]]), np.array([[0.05], [0.0], [0.1]])
    proj = cv2.projectPoints(obj, rvec, tvec, K, None)[0].reshape(-1, 2)
    pix = proj + rng.normal(0, 3, proj.shape)
    want = np.linalg.norm(proj - pix, axis=1) < 4.0
    assert np.array_equal(refine._close(obj, pix, rvec, tvec, K, None, 4.0, fast=True), want)
    pix[0] = proj[0] + [4.0, 0.0]  # an error at the limit: OpenCV's projection decides
    want = np.linalg.norm(cv2.projectPoints(obj, rvec, tvec, K, None)[0].reshape(-1, 2) - pix, axis=1) < 4.0
    assert np.array_equal(refine._close(obj, pix, rvec, tvec, K, None, 4.0, fast=True), want)


def _captured(registrar, image, cloud, K_img):
    """The arguments that one registration hands fine_match and refine_pose (the model's real outputs)."""
    from m23d_infer import registrar as registrar_module

    seen = {}

    def spy(name, fn):
        def call(*args):
            seen[name] = args
            return fn(*args)

        return call

    registrar_module.refine_pose = spy("refine", refine.refine_pose)
    registrar_module.fine_match = spy("fine", matching.fine_match)
    try:
        registrar.register(image, cloud, K_img)
    finally:
        registrar_module.refine_pose = refine.refine_pose
        registrar_module.fine_match = matching.fine_match
    return seen


def _assert_same_fine_matches(args, monkeypatch):
    fast = matching.fine_match(*args)
    with monkeypatch.context() as m:
        m.setattr(matching, "_FINE_GEMM_MAX_MNK", 0)
        ref = matching.fine_match(*args)
    assert np.array_equal(ref.pixel_indices, fast.pixel_indices)
    assert np.array_equal(ref.point_indices, fast.point_indices)
    assert np.array_equal(ref.pixels, fast.pixels)
    np.testing.assert_allclose(fast.scores, ref.scores, rtol=0, atol=1e-6)


@pytest.mark.parametrize("rows,cols,d", [(100, 64, 64), (1600, 47, 64), (37, 64, 32), (5, 3, 8)])
def test_blocked_similarity_equals_one_product_per_pair(rows, cols, d):
    rng = np.random.default_rng(rows)
    a = rng.normal(size=(6, rows, d)).astype(np.float32)
    b = rng.normal(size=(6, cols, d)).astype(np.float32)
    ref = matching._batched_similarity(a, b, max_mnk=0)
    for mnk in (None, 1, 4096):
        out = matching._batched_similarity(a, b, max_mnk=mnk)
        assert out.shape == ref.shape and out.dtype == np.float32
        np.testing.assert_allclose(out, ref, rtol=0, atol=1e-5 * np.sqrt(d))


def _assert_close_to_opencvs_fits(a, b, tol=1e-6):
    """``b`` (the fast path) against ``a`` (the reference with cv2.solvePnPRefineLM fits): same rounds, rotation
    (rad) and translation (m) within ``tol``."""
    assert a.radii == b.radii and a.num_matches == b.num_matches
    assert np.radians(rotation_error_deg(b.R, a.R)) < tol and np.abs(a.t - b.t).max() < tol


def _assert_same_refinement(args):
    a, b = _refine_pose_reference(*args, fit="numpy"), refine_pose(*args)
    assert a.radii == b.radii and a.num_matches == b.num_matches
    assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t)
    _assert_close_to_opencvs_fits(_refine_pose_reference(*args), b)
    R, t, K_m, img_fine, pcd_fine, points, cfg, stride, dist = args
    fine = _FineInputs.build(img_fine, pcd_fine, points)
    for radius in refine.refine_radii(cfg):
        assert _same(
            _guided_reference(fine, R, t, K_m, radius, stride, dist),
            refine.guided_matches(R, t, K_m, img_fine, pcd_fine, points, radius, stride, dist),
        )


@pytest.fixture(scope="module")
def bundled_registrar():
    from m23d_infer import Registrar
    from m23d_infer.graph import DEFAULT_MODEL_PATH

    if not DEFAULT_MODEL_PATH.is_file():
        pytest.skip("no bundled model")
    return Registrar(num_threads=2)


@pytest.mark.slow
def test_bundled_model_on_the_sample_matches_and_refines_as_the_references(bundled_registrar, monkeypatch):
    from m23d_infer.io.readers import read_cloud, read_image, read_intrinsics

    sample = ROOT / "examples" / "synth-sample"
    if not (sample / "image.png").is_file():
        pytest.skip("no bundled sample")
    seen = _captured(
        bundled_registrar,
        read_image(sample / "image.png"),
        read_cloud(sample / "cloud.ply"),
        read_intrinsics(sample / "K.txt"),
    )
    _assert_same_fine_matches(seen["fine"], monkeypatch)
    _assert_same_refinement(seen["refine"])


@pytest.mark.slow
def test_bundled_model_on_the_real_tum_frame_matches_and_refines_as_the_references(
    bundled_registrar, tmp_path, monkeypatch
):
    if not (TUM / "depth.png").is_file():
        pytest.skip("no ../shared/realdata/tum-frame")
    from m23d.bench.runtime import make_real_inputs

    make_real_inputs(tmp_path / "in.npz", frame=str(TUM), num_points=20000)
    data = np.load(tmp_path / "in.npz")
    seen = _captured(bundled_registrar, data["image"], data["cloud"], data["K"])
    _assert_same_fine_matches(seen["fine"], monkeypatch)
    _assert_same_refinement(seen["refine"])


def test_tiny_model_matches_and_refines_as_the_references(tiny_registrar, tiny_scene, monkeypatch):
    seen = _captured(tiny_registrar, *tiny_scene)
    _assert_same_fine_matches(seen["fine"], monkeypatch)
    if "refine" not in seen:
        pytest.skip("PnP found no pose with the random tiny model")
    _assert_same_refinement(seen["refine"])
