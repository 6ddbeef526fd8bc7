"""Image preparation, K scaling and input validation."""

import warnings

import cv2
import numpy as np
import pytest

from m23d_infer.errors import ImageAspectError, InputShapeError, IntrinsicsError
from m23d_infer.preprocess.image import prepare_image, resize_depth, scale_intrinsics
from m23d_infer.preprocess.validate import validate_cloud, validate_intrinsics

K640 = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])


def _rgb(h=480, w=640, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _project(K, X):
    x = X @ K.T
    return x[:, :2] / x[:, 2:]


@pytest.mark.parametrize(
    "src,dst", [((480, 640), (240, 320)), ((480, 640), (120, 160)), ((240, 320), (480, 640)), ((481, 641), (240, 320))]
)
def test_k_scaling_keeps_relative_location(src, dst):
    """A 3-D point lands at the same place in the image content before and after resizing."""
    (h, w), (th, tw) = src, dst
    K = np.array([[500.0, 0, w / 2 - 3.2], [0, 510.0, h / 2 + 1.7], [0, 0, 1]])
    X = np.random.default_rng(1).uniform([-1, -1, 2], [1, 1, 5], (50, 3))
    uv, uv2 = _project(K, X), _project(scale_intrinsics(K, tw / w, th / h), X)
    # continuous image coordinate of a pixel centre u is u + 0.5; relative location (u + 0.5) / W
    np.testing.assert_allclose((uv2[:, 0] + 0.5) / tw, (uv[:, 0] + 0.5) / w, atol=1e-12)
    np.testing.assert_allclose((uv2[:, 1] + 0.5) / th, (uv[:, 1] + 0.5) / h, atol=1e-12)


def test_k_scaling_matches_cv2_resize_content():
    """A bright dot rendered at a projected pixel is found where the scaled K projects it after cv2.resize."""
    h, w = 480, 640
    img = np.zeros((h, w), np.float32)
    img[202:206, 302:306] = 1.0  # 4x4 block with centre (303.5, 203.5), straddles output pixels
    out = cv2.resize(img, (160, 120), interpolation=cv2.INTER_AREA)
    ys, xs = np.nonzero(out)
    c = np.array([np.average(xs, weights=out[ys, xs]), np.average(ys, weights=out[ys, xs])])
    K2 = scale_intrinsics(np.eye(3), 0.25, 0.25)
    np.testing.assert_allclose(K2[:2, :2] @ [303.5, 203.5] + K2[:2, 2], c, atol=1e-6)


def test_prepare_image_rgb():
    img = _rgb()
    p = prepare_image(img, K640, (240, 320))
    assert p.tensor.shape == (1, 1, 240, 320) and p.tensor.dtype == np.float32
    assert abs(float(p.tensor.mean())) < 1e-5
    assert p.rgb.shape == (240, 320, 3) and p.rgb.dtype == np.uint8
    assert p.scale == (0.5, 0.5) and p.original_hw == (480, 640)
    np.testing.assert_allclose(p.K, [[262.5, 0, 159.5], [0, 262.5, 119.5], [0, 0, 1]])
    small = cv2.resize(img.astype(np.float32) / 255, (320, 240), interpolation=cv2.INTER_AREA)
    grey = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)
    np.testing.assert_allclose(p.tensor[0, 0], grey - grey.mean(), atol=1e-5)


def test_prepare_image_formats_agree():
    rgb = _rgb(240, 320)
    base = prepare_image(rgb, K640 / [[2], [2], [1]], (240, 320))
    rgba = np.concatenate([rgb, np.full((240, 320, 1), 7, np.uint8)], axis=2)
    np.testing.assert_allclose(prepare_image(rgba, base.K, (240, 320)).tensor, base.tensor, atol=1e-6)
    np.testing.assert_allclose(
        prepare_image(rgb.astype(np.uint16) * 257, base.K, (240, 320)).tensor, base.tensor, atol=1e-5
    )
    np.testing.assert_allclose(prepare_image(rgb / 255.0, base.K, (240, 320)).tensor, base.tensor, atol=1e-5)
    grey = rgb[:, :, 0]
    g = prepare_image(grey, base.K, (240, 320))
    np.testing.assert_allclose(g.tensor[0, 0], grey / 255.0 - (grey / 255.0).mean(), atol=1e-5)
    assert g.rgb.shape == (240, 320, 3)
    # upscaling works too
    assert prepare_image(grey, base.K, (480, 640)).tensor.shape == (1, 1, 480, 640)


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros((4, 480, 640), np.uint8)[0:0],  # empty
        np.zeros((480, 640, 2), np.uint8),  # 2 channels
        np.zeros((3, 480, 640), np.uint8),  # CHW
        np.zeros((1, 480, 640, 3), np.uint8),  # batch
        np.zeros(10, np.uint8),
        np.full((480, 640), np.nan, np.float32),
        np.full((480, 640), 200.0),  # float out of [0, 1]
        np.zeros((480, 640), np.int32),
    ],
)
def test_prepare_image_errors(bad):
    with pytest.raises(InputShapeError) as e:
        prepare_image(bad, K640, (240, 320))
    assert str(e.value)


def test_aspect_error():
    with pytest.raises(ImageAspectError, match="crop or pad"):
        prepare_image(_rgb(480, 600), K640, (240, 320))
    prepare_image(_rgb(480, 644), K640, (240, 320))  # within 1 %
    assert issubclass(ImageAspectError, InputShapeError)


@pytest.mark.parametrize(
    "K,match",
    [
        (np.eye(2), "3x3"),
        (np.full((3, 3), np.nan), "NaN"),
        ([[-5, 0, 320], [0, 5, 240], [0, 0, 1]], "positive"),
        ([[500, 0, 320], [0, 500, 240], [0, 0, 2]], "last row"),
        ([[500, 0, 320], [0, 500, 240], [0, 1, 1]], "last row"),
        ([[500, 3, 320], [0, 500, 240], [0, 0, 1]], "skew"),
        ([[500, 0, 320], [2, 500, 240], [0, 0, 1]], "transposed"),
        ([[500, 0, 960], [0, 500, 540], [0, 0, 1]], "far outside"),
        ([[0.8, 0, 0.5], [0, 1.1, 0.5], [0, 0, 1]], "normalised"),
        ("abc", "numeric"),
    ],
)
def test_validate_intrinsics_errors(K, match):
    with pytest.raises(IntrinsicsError, match=match):
        validate_intrinsics(K, (480, 640))


def test_validate_intrinsics_ok():
    k = validate_intrinsics(K640.tolist(), (480, 640))
    assert k.dtype == np.float64 and k.shape == (3, 3)


def test_validate_cloud():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(100, 6))
    out = validate_cloud(p)
    assert out.dtype == np.float32 and out.shape == (100, 3) and out.flags.c_contiguous
    q = p.copy()
    q[:5, 1] = np.nan
    q[5, 2] = np.inf
    with pytest.warns(UserWarning, match="dropped 6"):
        out = validate_cloud(q)
    assert out.shape == (94, 3)
    q[:50, 0] = np.nan
    with pytest.raises(InputShapeError, match="NaN"):
        validate_cloud(q)
    for bad, match in [
        (np.zeros(10), "2-D"),
        (np.zeros((10, 2)), "3 columns"),
        (np.zeros((0, 3)), "empty"),
        (np.ones((2, 3)), "at least"),
        (np.ones((50, 3)), "identical"),
        (np.array([["a", "b", "c"]] * 5), "numeric"),
    ]:
        with pytest.raises(InputShapeError, match=match):
            validate_cloud(bad)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        validate_cloud(p[:, :3].astype(np.float32))


def test_resize_depth_nearest():
    d = np.arange(16, dtype=np.float32).reshape(4, 4)
    out = resize_depth(d, (2, 2))
    assert out.shape == (2, 2) and set(out.ravel()) <= set(d.ravel())
