"""Property-based fuzzing of the preprocessing and of ``Registrar.register``.

Properties: only the library's own exceptions (``M23DError`` subclasses) escape, and every
output is well-formed; a Registration marked ``success`` has no NaN/Inf anywhere.

The normal suite runs a small budget (25 examples per preprocessing property, a third of
that for ``register``). A longer run::

    M23D_FUZZ_EXAMPLES=2000 python -m pytest tests/test_fuzz.py -q

``M23D_FUZZ_SEED=<int>`` replays one derandomised run (hypothesis prints a failing example's
reproduction anyway).
"""

from __future__ import annotations

import os
import warnings

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, seed, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

from m23d_infer.config import tiny_config  # noqa: E402
from m23d_infer.errors import M23DError  # noqa: E402
from m23d_infer.preprocess.image import prepare_image  # noqa: E402
from m23d_infer.preprocess.patches import partition_points  # noqa: E402
from m23d_infer.preprocess.pyramid import build_point_pyramid, voxel_downsample  # noqa: E402
from m23d_infer.preprocess.validate import validate_cloud, validate_intrinsics  # noqa: E402

EXAMPLES = int(os.environ.get("M23D_FUZZ_EXAMPLES", "25"))
REGISTER_EXAMPLES = max(4, EXAMPLES // 3)
_SEED = os.environ.get("M23D_FUZZ_SEED")

CFG = tiny_config()


def fuzz(examples: int = EXAMPLES):
    """hypothesis settings for this module (no deadline: the machine is shared, timings vary)."""

    def wrap(fn):
        fn = settings(
            max_examples=examples,
            deadline=None,
            suppress_health_check=[
                HealthCheck.too_slow,
                HealthCheck.data_too_large,
                HealthCheck.filter_too_much,
                HealthCheck.function_scoped_fixture,
            ],
            derandomize=_SEED is not None,
        )(fn)
        return seed(int(_SEED))(fn) if _SEED is not None else fn

    return wrap


def _quiet(fn, *args, **kwargs):
    """Call fn; M23DError is an allowed outcome (returns None); warnings must be UserWarnings."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            out = fn(*args, **kwargs)
        except M23DError as exc:
            assert str(exc).strip(), "an M23DError without a message"
            hypothesis.event(f"{type(exc).__name__}: {str(exc)[:30]}")
            out = None
    for w in caught:
        assert issubclass(w.category, UserWarning), (w.category, w.message)
    return out


# --------------------------------------------------------------------------- strategies
SPECIAL_VALUES = (np.nan, np.inf, -np.inf, 0.0, -0.0, 1e-30, 1e30, 1e12, -1e12)
special = st.sampled_from(SPECIAL_VALUES)


def special_as(dtype) -> st.SearchStrategy[float]:
    """The special values rounded to ``dtype``: hypothesis (>= 6.1xx) rejects array elements that
    the array's dtype cannot hold exactly, e.g. 1e-30 for float32."""
    return st.sampled_from([float(np.asarray(v, dtype=dtype)) for v in SPECIAL_VALUES])


def coordinate(dtype) -> st.SearchStrategy[float]:
    return st.one_of(st.floats(-50, 50, allow_nan=False, width=32), special_as(dtype))


@st.composite
def clouds(draw, max_rows: int = 60):
    dtype = draw(st.sampled_from([np.float32, np.float64, np.int32, np.int64, np.float16]))
    rows = draw(st.integers(0, max_rows))
    cols = draw(st.sampled_from([3, 3, 3, 0, 1, 2, 4, 6]))
    if np.issubdtype(dtype, np.integer):
        elems = st.integers(-1000, 1000)
    elif dtype == np.float16:
        elems = st.floats(-100, 100, width=16)
    else:
        elems = coordinate(dtype)
    shape = draw(st.sampled_from([(rows, cols), (rows, cols), (rows,), (rows, cols, 1)]))
    return draw(hnp.arrays(dtype, shape, elements=elems))


@st.composite
def finite_points(draw, min_rows: int = 1, max_rows: int = 300):
    n = draw(st.integers(min_rows, max_rows))
    scale = draw(st.sampled_from([0.01, 0.1, 1.0, 3.0, 20.0]))
    seed_ = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed_)
    kind = draw(st.sampled_from(["box", "plane", "line", "cluster", "duplicates"]))
    pts = rng.random((n, 3)) * scale
    if kind == "plane":
        pts[:, 2] = 0.5
    elif kind == "line":
        pts[:, 1:] = pts[:, :1]
    elif kind == "cluster":
        pts = 1.0 + 1e-4 * rng.standard_normal((n, 3))
    elif kind == "duplicates":
        pts = np.repeat(pts[: max(1, n // 10)], 10, axis=0)[:n]
    return (pts + draw(st.sampled_from([0.0, -5.0, 1000.0]))).astype(np.float32)


@st.composite
def intrinsics(draw):
    if draw(st.booleans()):
        return draw(
            hnp.arrays(
                np.float64,
                draw(st.sampled_from([(3, 3), (3, 3), (2, 2), (3, 4), (9,)])),
                elements=st.one_of(st.floats(-1e4, 1e4, allow_nan=False), special),
            )
        )
    f = draw(st.floats(-10, 2000))
    fy = draw(st.one_of(st.just(f), st.floats(-10, 2000)))
    cx, cy = draw(st.floats(-300, 500)), draw(st.floats(-300, 500))
    K = np.array([[f, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    if draw(st.integers(0, 9)) == 0:
        K[draw(st.integers(0, 2)), draw(st.integers(0, 2))] = draw(special)
    return K


@st.composite
def images(draw):
    h = draw(st.sampled_from([1, 10, 39, 40, 80, 160, 161, 320]))
    w = draw(st.sampled_from([h, h, h, 1, 50, 200]))
    c = draw(st.sampled_from([None, None, 1, 3, 3, 4, 2, 5]))
    shape = (h, w) if c is None else (h, w, c)
    dtype = draw(st.sampled_from([np.uint8, np.uint8, np.uint16, np.float32, np.float64, np.int16, np.bool_]))
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    if dtype == np.bool_:
        return rng.random(shape) > 0.5
    if np.issubdtype(dtype, np.integer):
        info = np.iinfo(dtype)
        return rng.integers(max(info.min, -1000), min(info.max, 65535), shape, endpoint=True).astype(dtype)
    img = rng.random(shape).astype(dtype)
    if draw(st.integers(0, 5)) == 0:
        img.flat[0] = draw(special)
    elif draw(st.integers(0, 5)) == 0:
        img *= 255
    return img


# --------------------------------------------------------------------------- preprocessing
@fuzz()
@given(clouds())
def test_validate_cloud(points):
    out = _quiet(validate_cloud, points)
    if out is not None:
        assert out.dtype == np.float32 and out.ndim == 2 and out.shape[1] == 3 and len(out) >= 4
        assert np.isfinite(out).all()


@fuzz()
@given(intrinsics(), st.sampled_from([(160, 160), (480, 640), (1, 1)]))
def test_validate_intrinsics(K, hw):
    out = _quiet(validate_intrinsics, K, hw)
    if out is not None:
        assert out.shape == (3, 3) and np.isfinite(out).all() and out[0, 0] >= 1 and out[1, 1] >= 1


@fuzz()
@given(finite_points(), st.one_of(st.floats(1e-3, 10.0), st.sampled_from([0.0, -1.0, np.nan, np.inf])))
def test_voxel_downsample(points, voxel):
    out = _quiet(voxel_downsample, points, voxel)
    if out is not None:
        assert out.dtype == np.float32 and out.shape[1] == 3 and 1 <= len(out) <= len(points)
        assert np.isfinite(out).all()
        lo, hi = points.min(0), points.max(0)
        tol = 1e-3 * np.maximum(1.0, np.abs(points).max(0))
        assert (out >= lo - tol).all() and (out <= hi + tol).all()


@fuzz()
@given(finite_points(), st.lists(st.integers(-1, 40), min_size=3, max_size=5))
def test_build_point_pyramid(points, limits):
    points0 = voxel_downsample(points, CFG.points.voxel_size)
    pyr = _quiet(build_point_pyramid, points0, CFG.points, limits)
    if pyr is None:
        return
    n = pyr.lengths()
    assert len(n) == CFG.points.num_stages and n[0] == len(points0) and all(m >= 1 for m in n)
    for i in range(pyr.num_stages):
        nb = pyr.neighbors[i]
        assert nb.shape == (n[i], pyr.neighbor_limits[i]) and nb.dtype == np.int64
        assert nb.min() >= 0 and nb.max() <= n[i]
    for i in range(pyr.num_stages - 1):
        assert pyr.subsampling[i].shape[0] == n[i + 1] and pyr.subsampling[i].max() <= n[i]
        assert pyr.upsampling[i].shape[0] == n[i] and pyr.upsampling[i].max() <= n[i + 1]
    for name, a in pyr.graph_inputs().items():
        assert np.isfinite(a).all(), name


@fuzz()
@given(finite_points(0, 300), finite_points(0, 20))
def test_partition_points(points, nodes):
    pp = _quiet(partition_points, points, nodes, CFG.patches)
    if pp is None:
        return
    n0, m = len(points), len(nodes)
    assert pp.node_indices.shape == (m, CFG.patches.max_points_per_node)
    assert pp.node_indices.min(initial=0) >= 0 and pp.node_indices.max(initial=0) <= n0
    assert pp.node_sizes.sum() == n0 and pp.point_to_node.shape == (n0,)
    np.testing.assert_array_equal(pp.node_masks, pp.node_indices < n0)
    np.testing.assert_array_equal(pp.node_valid, pp.node_sizes > CFG.patches.min_points_per_node)


@fuzz()
@given(images(), intrinsics(), st.sampled_from([(160, 160), (240, 320)]))
def test_prepare_image(image, K, target):
    p = _quiet(prepare_image, image, K, target)
    if p is not None:
        assert p.tensor.shape == (1, 1, *target) and p.tensor.dtype == np.float32
        assert np.isfinite(p.tensor).all() and np.isfinite(p.K).all()
        assert p.rgb.shape == (*target, 3) and p.rgb.dtype == np.uint8


# --------------------------------------------------------------------------- register()
@st.composite
def plausible_cloud(draw):
    """Clouds a user might pass: 50..2000 points, 0.3..5 m across, of varied shape, near or far from 0."""
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    n = draw(st.integers(50, 3000))
    size = draw(st.floats(0.3, 3.0))
    kind = draw(st.sampled_from(["box", "surfaces", "plane", "sphere", "blobs"]))
    if kind == "box":
        pts = rng.random((n, 3)) * size
    elif kind == "surfaces":
        pts = rng.random((n, 3)) * size
        pts[np.arange(n), rng.integers(0, 3, n)] = 0.0
    elif kind == "plane":
        pts = np.c_[rng.random((n, 2)) * size, np.zeros(n)]
    elif kind == "sphere":
        v = rng.standard_normal((n, 3))
        pts = size / 2 * v / np.linalg.norm(v, axis=1, keepdims=True)
    else:
        centres = rng.random((5, 3)) * size
        pts = centres[rng.integers(0, 5, n)] + 0.05 * size * rng.standard_normal((n, 3))
    if draw(st.integers(0, 9)) == 0:
        pts[rng.integers(0, n, max(1, n // 50))] = np.nan  # a few bad rows: dropped with a warning
    offset = np.array(draw(st.sampled_from([[0, 0, 2.0], [-1, -1, 0.5], [0, 0, -3.0], [3e5, 4e6, 100.0]])))
    dtype = draw(st.sampled_from([np.float32, np.float64]))
    return (pts + offset).astype(dtype)


@st.composite
def register_inputs(draw):
    """Mostly plausible inputs (so that the whole pipeline runs), some hostile in one or more parts."""
    hostile = draw(st.integers(0, 3)) == 0
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    if hostile and draw(st.booleans()):
        image = draw(images())
    else:
        side = draw(st.sampled_from([40, 160, 320, 800]))
        kind = draw(st.sampled_from(["noise", "smooth", "flat", "grey16"]))
        if kind == "noise":
            image = (rng.random((side, side, 3)) * 255).astype(np.uint8)
        elif kind == "smooth":
            low = rng.random((6, 6, 3)).astype(np.float32)
            import cv2

            image = (255 * cv2.resize(low, (side, side))).astype(np.uint8)
        elif kind == "flat":
            image = np.full((side, side, 3), draw(st.integers(0, 255)), np.uint8)
        else:
            image = rng.integers(0, 65536, (side, side), dtype=np.uint16)
    cloud = draw(clouds(max_rows=200)) if hostile and draw(st.booleans()) else draw(plausible_cloud())
    if hostile and draw(st.booleans()):
        K = draw(intrinsics())
    else:
        s = np.asarray(image).shape
        h, w = (s[0], s[1]) if len(s) >= 2 else (160, 160)
        f = draw(st.floats(0.3, 3.0)) * w
        K = np.array([[f, 0, (w - 1) / 2 + draw(st.floats(-5, 5))], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    depth = None
    if draw(st.integers(0, 4)) == 0 and np.asarray(image).ndim >= 2:
        s = np.asarray(image).shape[:2]
        depth = draw(st.sampled_from([0.0, 1.5, np.nan, 10.0])) * np.ones(s, np.float32)
    dist = None
    if draw(st.integers(0, 5)) == 0:
        dist = draw(
            st.sampled_from(
                [
                    np.zeros(5),
                    np.array([0.1, -0.05, 0, 0]),
                    np.zeros(3),
                    np.full(5, np.nan),
                    np.array([50.0, 50.0, 0, 0, 0]),
                ]
            )
        )
    return image, cloud, K, depth, dist


@fuzz(REGISTER_EXAMPLES)
@given(register_inputs())
def test_register(tiny_registrar, args):
    image, cloud, K, depth, dist = args
    reg = _quiet(tiny_registrar.register, image, cloud, K, depth=depth, dist=dist)
    hypothesis.event(
        "error"
        if reg is None
        else "success"
        if reg.success
        else "matched, rejected"
        if reg.num_correspondences
        else f"failed before matching: {reg.reason[:30]}"
    )
    if reg is None:
        return
    T = reg.T_cam_from_cloud
    assert T.shape == (4, 4) and np.isfinite(T).all()
    assert isinstance(reg.success, bool)
    for a in (reg.pixels, reg.points, reg.scores):
        assert np.isfinite(a).all()
    assert reg.inliers.shape == (reg.num_correspondences,)
    assert 0.0 <= reg.confidence <= 1.0 and 0.0 <= reg.inlier_coverage <= 1.0
    if reg.success:
        assert reg.reason == "" and reg.num_inliers >= tiny_registrar.config.matching.min_inliers
        R = T[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    else:
        assert reg.reason
