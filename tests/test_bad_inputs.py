"""The bad-input corpus: every bad input gets a clear answer.

Each case is run through the Python API (readers + ``Registrar.register``) and
through the CLI (``m23d register`` via typer's CliRunner; a few also as a real
subprocess). Allowed outcomes:

* ``error``: an ``M23DError`` subclass with a message (API) / exit code 2 and a
  one-line ``error: ...`` on stderr (CLI);
* ``fail``: a ``Registration`` with ``success=False`` and a reason (API) / exit 1
  and JSON with ``"success": false`` (CLI);
* ``runs``: the input is accepted (possibly after conversion, resizing or a
  warning) and a well-formed ``Registration`` comes back; the model in these
  tests has random weights, so ``success`` itself is not asserted.

Never: a traceback from a dependency, a crash or a hang.

Decisions documented here (and in the runtime's docstrings):
* an image more than ``MAX_UPSCALE`` (4) times smaller than the model input per
  axis (10x10 px for the 160x160 tiny model) is refused as too small;
* a cloud spanning more than 100 m, or far sparser than the model's voxel size,
  is refused with a hint to divide by 1000 (millimetres);
* points behind the camera cannot be known before the pose: the PnP fails with
  a reason when the correspondences fit the mirrored cloud (see
  ``test_points_behind_camera_fail_in_pnp``); through ``register`` the
  invariant checked is that a success never puts its inliers behind the camera.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest
from foreign_onnx import write_identity_onnx

from m23d_infer.errors import (
    ImageAspectError,
    InputFileError,
    InputShapeError,
    IntrinsicsError,
    M23DError,
    ModelFormatError,
)
from m23d_infer.io.readers import read_cloud, read_depth, read_image, read_intrinsics, write_cloud_ply

typer_testing = pytest.importorskip("typer.testing")
onnx = pytest.importorskip("onnx")

ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- the good inputs
@dataclass
class Env:
    dir: Path
    image: Path
    cloud: Path
    K: Path
    model: Path
    arrays: dict = field(default_factory=dict)

    def new(self, name: str) -> Path:
        return self.dir / name


def _write_rgb(path: Path, rgb: np.ndarray) -> Path:
    img = rgb[:, :, ::-1] if rgb.ndim == 3 and rgb.shape[2] == 3 else rgb
    if rgb.ndim == 3 and rgb.shape[2] == 4:
        img = cv2.cvtColor(rgb, cv2.COLOR_RGBA2BGRA)
    assert cv2.imwrite(str(path), img), path
    return path


def _write_K(path: Path, K) -> Path:
    np.savetxt(path, np.asarray(K, np.float64))
    return path


def _save_npy(path: Path, a) -> Path:
    np.save(path, np.asarray(a))
    return path


@pytest.fixture(scope="module")
def env(tmp_path_factory, tiny_model_path, tiny_scene) -> Env:
    image, cloud, K = tiny_scene
    d = tmp_path_factory.mktemp("bad_inputs")
    return Env(
        dir=d,
        image=_write_rgb(d / "image.png", image),
        cloud=_save_npy(d / "cloud.npy", cloud),
        K=_write_K(d / "K.txt", K),
        model=Path(tiny_model_path),
        arrays={"image": image, "cloud": cloud, "K": K},
    )


# --------------------------------------------------------------------------- cases
@dataclass
class Case:
    id: str
    build: Callable[[Env], dict]  # -> overrides of image / cloud / K / model / depth / dist / cli
    expect: str  # "error" | "fail" | "runs"
    error: type = M23DError
    match: str = ""  # regex searched in the error message / failure reason
    warns: str = ""  # regex of an expected UserWarning (and CLI "warning:" line)


def _garbage(path: Path, n: int = 600, seed: int = 0) -> Path:
    path.write_bytes(np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes())
    return path


def _truncate(src: Path, dst: Path, keep: float = 0.5) -> Path:
    data = src.read_bytes()
    dst.write_bytes(data[: int(len(data) * keep)])
    return dst


def _cloud(env: Env, name: str, pts) -> dict:
    return {"cloud": _save_npy(env.new(name), np.asarray(pts))}


def _K(env: Env, name: str, K) -> dict:
    return {"K": _write_K(env.new(name), K)}


def _nan_rows(env: Env, name: str, frac: float, value=np.nan) -> dict:
    pts = env.arrays["cloud"].copy()
    rows = np.random.default_rng(1).choice(len(pts), int(frac * len(pts)), replace=False)
    pts[rows, np.arange(len(rows)) % 3] = value
    return _cloud(env, name, pts)


def _big_image(env: Env, name: str, h: int, w: int) -> dict:
    low = np.random.default_rng(2).random((12, 12 * w // h, 3))
    img = (255 * cv2.resize(low, (w, h), interpolation=cv2.INTER_LINEAR)).astype(np.uint8)
    K = np.array([[0.9 * w, 0, (w - 1) / 2], [0, 0.9 * w, (h - 1) / 2], [0, 0, 1]])
    return {"image": _write_rgb(env.new(name), img), **_K(env, name + ".K.txt", K)}  # .jpg: fast to write/read


def _with_image(env: Env, name: str, img: np.ndarray, write=None) -> dict:
    path = env.new(name)
    if write is None:
        assert cv2.imwrite(str(path), img), path
    else:
        write(path, img)
    return {"image": path}


def _palette(path: Path, rgb: np.ndarray) -> None:
    from PIL import Image

    im = Image.fromarray(rgb).quantize(32)
    assert im.mode == "P"
    im.save(path)


def _ply(env: Env, name: str, pts) -> Path:
    return write_cloud_ply(env.new(name), np.asarray(pts, np.float64))


def two_million_points(side: float = 1.2, seed: int = 3) -> np.ndarray:
    """2e6 points (float32, m) on the floor and two walls of a ``side`` m room corner.

    ``side=1.2`` voxelises to ~7k points (under the max_points cap, quick to run);
    ``side=4`` to ~75k (over the default cap of 30000).
    """
    rng = np.random.default_rng(seed)
    n = 2_000_000
    face = rng.integers(0, 3, n)
    u, v = side * rng.random((2, n), dtype=np.float32)
    zero = np.zeros(n, np.float32)
    x = np.where(face == 1, zero, u)
    y = np.where(face == 0, v, np.where(face == 1, u, zero))
    z = np.where(face == 0, zero, v)
    return np.stack([x - side / 2, y - side / 2, z + 1.0], axis=1)


def _model_meta(env: Env) -> dict:
    m = onnx.load(str(env.model), load_external_data=False)
    return {p.key: p.value for p in m.metadata_props}


def _model_with_meta(env: Env, name: str, **changes) -> dict:
    from m23d_infer import graph_io

    m = onnx.load(str(env.model))
    meta = {p.key: p.value for p in m.metadata_props}
    meta.update({getattr(graph_io, k): v for k, v in changes.items()})
    del m.metadata_props[:]
    for k, v in meta.items():
        m.metadata_props.add(key=k, value=v)
    path = env.new(name)
    onnx.save(m, str(path))
    return {"model": path}


def _other_with_m23d_meta(env: Env) -> dict:
    return {"model": write_identity_onnx(env.new("other_m23d_meta.onnx"), _model_meta(env))}


def _scaled(env: Env, s: float) -> np.ndarray:
    return env.arrays["cloud"].astype(np.float64) * s


K0 = np.array([[140.0, 0.0, 79.5], [0.0, 140.0, 79.5], [0.0, 0.0, 1.0]])

CASES = [
    # ---- image files
    Case("image_missing", lambda e: {"image": e.new("nope.png")}, "error", InputFileError, "not found"),
    Case(
        "image_truncated_png",
        lambda e: {"image": _truncate(e.image, e.new("cut.png"))},
        "error",
        InputFileError,
        "truncated",
    ),
    Case(
        "image_garbage_png",
        lambda e: {"image": _garbage(e.new("garbage.png"))},
        "error",
        InputFileError,
        "not a readable image|cannot decode",
    ),
    Case(
        "image_empty_file",
        lambda e: {"image": (e.new("empty.png").write_bytes(b""), e.new("empty.png"))[1]},
        "error",
        InputFileError,
        "empty",
    ),
    Case(
        "image_unknown_extension",
        lambda e: {"image": _garbage(e.new("image.gif"))},
        "error",
        InputFileError,
        "unknown extension",
    ),
    Case(
        "image_is_directory",
        lambda e: {"image": (e.new("dir.png").mkdir(exist_ok=True), e.new("dir.png"))[1]},
        "error",
        InputFileError,
        "directory",
    ),
    # ---- cloud files
    Case("cloud_missing", lambda e: {"cloud": e.new("nope.ply")}, "error", InputFileError, "not found"),
    Case(
        "cloud_truncated_ply",
        lambda e: {"cloud": _truncate(_ply(e, "full.ply", e.arrays["cloud"]), e.new("cut.ply"))},
        "error",
        InputFileError,
        "truncated",
    ),
    Case(
        "cloud_garbage_ply", lambda e: {"cloud": _garbage(e.new("garbage.ply"))}, "error", InputFileError, "not a PLY"
    ),
    Case(
        "cloud_truncated_npy", lambda e: {"cloud": _truncate(e.cloud, e.new("cut.npy"))}, "error", InputFileError, "npy"
    ),
    Case(
        "cloud_unknown_extension",
        lambda e: {"cloud": _garbage(e.new("cloud.las"))},
        "error",
        InputFileError,
        "unknown extension",
    ),
    Case(
        "cloud_ragged_txt",
        lambda e: {"cloud": (e.new("ragged.xyz").write_text("0 0 1\n1 1\n2 2 2\n"), e.new("ragged.xyz"))[1]},
        "error",
        InputFileError,
        "different",
    ),
    Case(
        "cloud_two_columns",
        lambda e: {"cloud": (e.new("two.txt").write_text("0 1\n1 2\n3 4\n5 6\n"), e.new("two.txt"))[1]},
        "error",
        InputFileError,
        "x y z",
    ),
    Case(
        "cloud_empty",
        lambda e: _cloud(e, "empty.npy", np.zeros((0, 3), np.float32)),
        "error",
        InputFileError,
        "no points",
    ),
    # ---- cloud contents
    Case("cloud_1_point", lambda e: _cloud(e, "one.npy", [[0.0, 0.0, 2.0]]), "error", InputShapeError, "at least"),
    Case(
        "cloud_3_points",
        lambda e: _cloud(e, "three.npy", [[0, 0, 2], [1, 0, 2], [0, 1, 2.0]]),
        "error",
        InputShapeError,
        "at least",
    ),
    Case(
        "cloud_10_points_spread",
        lambda e: _cloud(e, "ten.npy", e.arrays["cloud"][::150][:10]),
        "fail",
        match="no point patch",
    ),
    Case(
        "cloud_10_points_clustered",
        lambda e: _cloud(
            e,
            "ten_c.npy",
            np.array([0.0, 0.0, 2.0]) + 0.03 * np.c_[np.arange(10) % 4, np.arange(10) // 4, np.zeros(10)],
        ),
        "fail",
    ),
    Case(
        "cloud_identical_points",
        lambda e: _cloud(e, "same.npy", np.tile([[0.5, 0.2, 2.0]], (500, 1))),
        "error",
        InputShapeError,
        "identical",
    ),
    Case("cloud_few_nan", lambda e: _nan_rows(e, "few_nan.npy", 0.05), "runs", warns="dropped"),
    Case("cloud_most_nan", lambda e: _nan_rows(e, "most_nan.npy", 0.6), "error", InputShapeError, "NaN"),
    Case("cloud_most_inf", lambda e: _nan_rows(e, "most_inf.npy", 0.5, np.inf), "error", InputShapeError, "NaN/Inf"),
    Case("cloud_behind_camera", lambda e: {"cloud": _ply(e, "behind.ply", e.arrays["cloud"] * [1, 1, -1])}, "runs"),
    Case(
        "cloud_millimetres",
        lambda e: _cloud(e, "mm.npy", _scaled(e, 1000.0)),
        "error",
        InputShapeError,
        "divide it by 1000",
    ),
    Case(
        "cloud_millimetres_small_object",
        lambda e: _cloud(e, "mm_small.npy", _scaled(e, 60.0)),
        "error",
        InputShapeError,
        "divide it by 1000",
    ),
    Case(
        "cloud_kilometres",
        lambda e: _cloud(e, "km.npy", _scaled(e, 1e-3)),
        "error",
        InputShapeError,
        "multiply by 1000",
    ),
    Case("cloud_2M_points", lambda e: _cloud(e, "big.npy", two_million_points()), "runs"),
    # ---- intrinsics
    Case("K_missing", lambda e: {"K": e.new("nope.txt")}, "error", InputFileError, "not found"),
    Case(
        "K_truncated",
        lambda e: {"K": (e.new("K2.txt").write_text("140 0 79.5\n0 140 79.5\n"), e.new("K2.txt"))[1]},
        "error",
        InputFileError,
        "3x3",
    ),
    Case(
        "K_not_numbers",
        lambda e: {"K": (e.new("Kx.txt").write_text("a b c\nd e f\ng h i\n"), e.new("Kx.txt"))[1]},
        "error",
        InputFileError,
        "numbers",
    ),
    Case(
        "K_unknown_extension",
        lambda e: {"K": (e.new("K.yaml").write_text("fx: 1\n"), e.new("K.yaml"))[1]},
        "error",
        InputFileError,
        "unknown extension",
    ),
    Case(
        "K_bad_json",
        lambda e: {"K": (e.new("K.json").write_text('{"intrinsic_matrix": [1, 2'), e.new("K.json"))[1]},
        "error",
        InputFileError,
        "JSON",
    ),
    Case("K_3x4", lambda e: _K(e, "K34.txt", np.c_[K0, np.zeros(3)]), "error", InputFileError, "3x3"),
    Case(
        "K_nan",
        lambda e: _K(e, "Knan.txt", np.where(np.eye(3, dtype=bool), np.nan, K0)),
        "error",
        InputFileError,
        "NaN",
    ),
    Case(
        "K_zero_focal",
        lambda e: _K(e, "K0.txt", np.diag([0.0, 0.0, 1.0]) + K0 * [[0, 0, 1], [0, 0, 1], [0, 0, 0]]),
        "error",
        IntrinsicsError,
        "positive",
    ),
    Case(
        "K_negative_focal",
        lambda e: _K(e, "Kneg.txt", K0 * [[-1, 1, 1], [1, 1, 1], [1, 1, 1]]),
        "error",
        IntrinsicsError,
        "positive",
    ),
    Case(
        "K_principal_point_far",
        lambda e: _K(e, "Kfar.txt", K0 + [[0, 0, 900], [0, 0, -700], [0, 0, 0]]),
        "error",
        IntrinsicsError,
        "far outside",
    ),
    Case(
        "K_normalised",
        lambda e: _K(e, "Knorm.txt", [[0.9, 0, 0.5], [0, 0.9, 0.5], [0, 0, 1]]),
        "error",
        IntrinsicsError,
        "normalised",
    ),
    Case("K_transposed", lambda e: _K(e, "Kt.txt", K0.T), "error", IntrinsicsError, "last row|transposed"),
    # ---- image contents
    Case(
        "image_grey", lambda e: _with_image(e, "grey.png", cv2.cvtColor(e.arrays["image"], cv2.COLOR_RGB2GRAY)), "runs"
    ),
    Case(
        "image_rgba",
        lambda e: _with_image(
            e, "rgba.png", np.dstack([e.arrays["image"], np.full((160, 160), 200, np.uint8)]), write=_write_rgb
        ),
        "runs",
    ),
    Case(
        "image_16bit",
        lambda e: _with_image(e, "rgb16.png", e.arrays["image"].astype(np.uint16) * 257, write=_write_rgb),
        "runs",
    ),
    Case("image_palette", lambda e: _with_image(e, "palette.png", e.arrays["image"], write=_palette), "runs"),
    Case(
        "image_10x10",
        lambda e: {
            **_with_image(e, "tiny.png", e.arrays["image"][::16, ::16].copy(), write=_write_rgb),
            **_K(e, "K10.txt", [[9, 0, 4.5], [0, 9, 4.5], [0, 0, 1]]),
        },
        "error",
        InputShapeError,
        "too small",
    ),
    Case("image_4000x4000", lambda e: _big_image(e, "big4000.jpg", 4000, 4000), "runs"),
    Case(
        "image_4000x3000_other_aspect",
        lambda e: _big_image(e, "big4000x3000.jpg", 3000, 4000),
        "error",
        ImageAspectError,
        "crop or pad",
    ),
    Case("image_wrong_aspect", lambda e: _big_image(e, "wide.png", 160, 200), "error", ImageAspectError, "aspect"),
    # ---- depth
    Case(
        "depth_all_missing",
        lambda e: {"depth": _with_image(e, "depth0.png", np.zeros((160, 160), np.uint16))["image"]},
        "fail",
        match="no valid depth",
    ),
    Case(
        "depth_wrong_size",
        lambda e: {"depth": _with_image(e, "depth_s.png", np.full((80, 80), 1500, np.uint16))["image"]},
        "error",
        InputShapeError,
        "depth has shape",
    ),
    # ---- distortion
    Case(
        "distortion_3_coefficients",
        lambda e: {"dist": [0.1, 0.0, 0.0], "cli": ["--distortion", "0.1,0,0"]},
        "error",
        M23DError,
        "4, 5, 8, 12|distortion",
    ),
    # ---- models
    Case("model_missing", lambda e: {"model": e.new("nope.onnx")}, "error", InputFileError, "does not exist"),
    Case(
        "model_directory",
        lambda e: {"model": (e.new("dir.onnx").mkdir(exist_ok=True), e.new("dir.onnx"))[1]},
        "error",
        InputFileError,
        "directory",
    ),
    Case(
        "model_corrupt",
        lambda e: {"model": _garbage(e.new("corrupt.onnx"), 4096)},
        "error",
        ModelFormatError,
        "not a loadable ONNX",
    ),
    Case(
        "model_truncated",
        lambda e: {"model": _truncate(e.model, e.new("cut.onnx"), 0.3)},
        "error",
        ModelFormatError,
        "not a loadable ONNX",
    ),
    Case(
        "model_other_onnx",
        lambda e: {"model": write_identity_onnx(e.new("other.onnx"))},
        "error",
        ModelFormatError,
        "without m23d metadata",
    ),
    Case("model_other_onnx_with_m23d_metadata", _other_with_m23d_meta, "error", ModelFormatError, "graph inputs"),
    Case(
        "model_unknown_format_version",
        lambda e: _model_with_meta(e, "v99.onnx", META_FORMAT="99"),
        "error",
        ModelFormatError,
        "format version 99",
    ),
    Case(
        "model_bad_config_metadata",
        lambda e: _model_with_meta(e, "badcfg.onnx", META_CONFIG='{"bogus": 1}'),
        "error",
        ModelFormatError,
        "config|unknown keys",
    ),
]
assert len(CASES) >= 30 and len({c.id for c in CASES}) == len(CASES)


# --------------------------------------------------------------------------- runners and checks
_BUILT: dict[str, dict] = {}


def _inputs(env: Env, case: Case) -> dict:
    if case.id not in _BUILT:
        base = {
            "image": env.image,
            "cloud": env.cloud,
            "K": env.K,
            "model": env.model,
            "depth": None,
            "dist": None,
            "cli": [],
        }
        base.update(case.build(env))
        _BUILT[case.id] = base
    return _BUILT[case.id]


def check_registration(reg, image_hw, min_inliers: int) -> None:
    """A well-formed Registration: finite rigid pose, consistent arrays, success implies a sound pose."""
    T = np.asarray(reg.T_cam_from_cloud)
    assert T.shape == (4, 4) and np.isfinite(T).all()
    R = T[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
    k = reg.num_correspondences
    assert reg.pixels.shape == (k, 2) and reg.points.shape == (k, 3) and reg.scores.shape == (k,)
    assert reg.inliers.shape == (k,) and reg.inliers.dtype == bool
    assert np.isfinite(reg.pixels).all() and np.isfinite(reg.points).all() and np.isfinite(reg.scores).all()
    h, w = image_hw
    if k:
        assert reg.pixels[:, 0].min() >= -0.5 and reg.pixels[:, 0].max() <= w - 0.5
        assert reg.pixels[:, 1].min() >= -0.5 and reg.pixels[:, 1].max() <= h - 0.5
    assert 0.0 <= reg.confidence <= 1.0 and 0.0 <= reg.inlier_coverage <= 1.0
    if reg.success:
        assert reg.reason == "" and reg.num_inliers >= min_inliers
        z = reg.points[reg.inliers].astype(np.float64) @ R[2] + T[2, 3]
        assert (z > 0).all(), "a successful pose puts its inliers behind the camera"
    else:
        assert isinstance(reg.reason, str) and reg.reason.strip()
        assert reg.confidence == 0.0


def _registrar(model: Path, env: Env, tiny_registrar):
    from m23d_infer import Registrar

    if Path(model) == env.model:
        return tiny_registrar
    return Registrar(model, num_threads=2)


def _api(inp: dict, env: Env, tiny_registrar):
    img = read_image(inp["image"])
    pts = read_cloud(inp["cloud"])
    K = read_intrinsics(inp["K"])
    depth = read_depth(inp["depth"]) if inp["depth"] is not None else None
    reg = _registrar(inp["model"], env, tiny_registrar)
    return reg.register(img, pts, K, depth=depth, dist=inp["dist"]), img.shape[:2], reg.config.matching.min_inliers


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_api(case: Case, env, tiny_registrar):
    inp = _inputs(env, case)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if case.expect == "error":
            with pytest.raises(case.error) as info:
                _api(inp, env, tiny_registrar)
            assert isinstance(info.value, M23DError)
            message = str(info.value)
            assert message.strip() and "\n" not in message.strip()
            if case.match:
                assert re.search(case.match, message), message
            return
        reg, hw, min_inliers = _api(inp, env, tiny_registrar)
    check_registration(reg, hw, min_inliers)
    if case.expect == "fail":
        assert not reg.success
        if case.match:
            assert re.search(case.match, reg.reason), reg.reason
    texts = [str(w.message) for w in caught if issubclass(w.category, UserWarning)]
    if case.warns:
        assert any(re.search(case.warns, t) for t in texts), texts


def _cli_args(inp: dict) -> list[str]:
    args = [
        "register",
        str(inp["image"]),
        str(inp["cloud"]),
        "--intrinsics",
        str(inp["K"]),
        "--model",
        str(inp["model"]),
        "--threads",
        "2",
    ]
    if inp["depth"] is not None:
        args += ["--depth", str(inp["depth"])]
    return args + list(inp["cli"])


@pytest.fixture
def cli_shared_registrar(monkeypatch, env, tiny_registrar):
    """The CLI builds a Registrar per call; for the good tiny model hand it the session's one (saves the
    ONNX session load per case; loading bad models still goes through Registrar)."""
    import m23d_infer.registrar as registrar_module

    real = registrar_module.Registrar

    def factory(model=None, providers=None, num_threads=None, seed=0, max_points=registrar_module.DEFAULT_MAX_POINTS):
        if (
            model is not None
            and Path(model) == env.model
            and seed == tiny_registrar.seed
            and providers is None
            and max_points == tiny_registrar.max_points
        ):
            return tiny_registrar
        return real(model, providers=providers, num_threads=num_threads, seed=seed, max_points=max_points)

    monkeypatch.setattr(registrar_module, "Registrar", factory)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_cli(case: Case, env, cli_shared_registrar):
    from m23d.cli.app import app

    inp = _inputs(env, case)
    result = typer_testing.CliRunner().invoke(app, _cli_args(inp))
    assert result.exception is None or isinstance(result.exception, SystemExit), (
        f"unhandled {type(result.exception).__name__}: {result.exception}\n{result.output}"
    )
    assert "Traceback" not in result.output
    err_lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    if case.expect == "error":
        assert result.exit_code == 2, result.output
        assert len(err_lines) == 1 and err_lines[0].startswith("error: "), result.stderr
        if case.match:
            assert re.search(case.match, err_lines[0]), err_lines[0]
        assert result.stdout.strip() == ""
        return
    out = json.loads(result.stdout)
    assert result.exit_code == (0 if out["success"] else 1), result.output
    assert set(out) >= {"success", "reason", "T_cam_from_cloud", "num_inliers", "confidence"}
    assert np.isfinite(np.asarray(out["T_cam_from_cloud"])).all()
    assert all(ln.startswith("warning: ") for ln in err_lines), result.stderr
    if case.expect == "fail":
        assert out["success"] is False and out["reason"]
        if case.match:
            assert re.search(case.match, out["reason"]), out["reason"]
    if case.warns:
        assert any(re.search(case.warns, ln) for ln in err_lines), result.stderr


# --------------------------------------------------------------------------- API-only (arrays, arguments)
API_ONLY = [
    ("image_none", dict(image=None), InputShapeError, "None"),
    ("image_ragged_list", dict(image=[[0, 0, 1], [1, 2]]), InputShapeError, "not an array"),
    ("image_chw", dict(image=np.zeros((3, 160, 160), np.uint8)), InputShapeError, "transpose"),
    ("image_5_channels", dict(image=np.zeros((160, 160, 5), np.uint8)), InputShapeError, "channels"),
    ("image_float_0_255", dict(image=np.full((160, 160, 3), 200.0)), InputShapeError, "divide by 255"),
    ("image_float_nan", dict(image=np.full((160, 160), np.nan, np.float32)), InputShapeError, "NaN"),
    ("image_bool", dict(image=np.zeros((160, 160), bool)), InputShapeError, "dtype"),
    ("image_empty", dict(image=np.zeros((0, 0, 3), np.uint8)), InputShapeError, "empty|too small"),
    ("cloud_none", dict(cloud=None), InputShapeError, "None"),
    ("cloud_strings", dict(cloud=np.array([["a", "b", "c"]] * 10)), InputShapeError, "numeric"),
    ("cloud_complex", dict(cloud=np.ones((10, 3), complex)), InputShapeError, "numeric"),
    ("cloud_1d", dict(cloud=np.zeros(30)), InputShapeError, "2-D"),
    ("cloud_ragged_list", dict(cloud=[[0, 0, 1], [1, 2]]), InputShapeError, "array|numeric"),
    ("cloud_3xN", dict(cloud=np.zeros((3, 500))), InputShapeError, "transpose"),
    ("cloud_4xN_homogeneous", dict(cloud=np.ones((4, 500))), InputShapeError, "transpose"),
    ("cloud_astronomic", dict(cloud=np.r_[np.zeros((20, 3)), [[1e300, 0, 0]]]), InputShapeError, "farther than"),
    ("K_strings", dict(K=[["a"] * 3] * 3), IntrinsicsError, "numeric"),
    ("K_none", dict(K=None), IntrinsicsError, "3x3"),
    ("K_2x2", dict(K=np.eye(2)), IntrinsicsError, "3x3"),
    ("dist_nan", dict(dist=np.full(5, np.nan)), InputShapeError, "NaN"),
    ("dist_strings", dict(dist=["a"] * 5), InputShapeError, "numbers"),
    ("depth_3d", dict(depth=np.zeros((160, 160, 3))), InputShapeError, "depth has shape"),
    ("depth_strings", dict(depth=[["x"] * 160] * 160), InputShapeError, "depth"),
]


@pytest.mark.parametrize("name,kw,error,match", API_ONLY, ids=[a[0] for a in API_ONLY])
def test_api_arrays(name, kw, error, match, tiny_registrar, tiny_scene):
    image, cloud, K = tiny_scene
    args = dict(image=image, cloud=cloud, K=K)
    args.update(kw)
    with pytest.raises(error, match=match):
        tiny_registrar.register(**args)


@pytest.mark.parametrize(
    "kw,error",
    [
        (dict(max_points=0), InputShapeError),
        (dict(max_points="many"), InputShapeError),
        (dict(seed=-1), M23DError),
        (dict(seed=1.5), M23DError),
        (dict(num_threads=0), M23DError),
        (dict(num_threads="2"), M23DError),
        (dict(providers=["NoSuchExecutionProvider"]), M23DError),
    ],
)
def test_registrar_arguments(kw, error, tiny_model_path):
    from m23d_infer import Registrar

    with pytest.raises(error):
        Registrar(tiny_model_path, **kw)


# --------------------------------------------------------------------------- focused checks
def test_points_behind_camera_fail_in_pnp():
    """Exact correspondences of points behind the camera fit no rigid pose in front of it: success=False."""
    from m23d_infer.config import MatchingConfig
    from m23d_infer.postprocess.pnp import solve_pnp

    rng = np.random.default_rng(0)
    K = np.array([[500, 0, 319.5], [0, 500, 239.5], [0, 0, 1.0]])
    cam = rng.uniform([-2, -1.5, -6], [2, 1.5, -2], (300, 3))  # z < 0
    pix = cam @ K.T
    pix = pix[:, :2] / pix[:, 2:]
    res = solve_pnp(pix, cam, K, None, MatchingConfig(), seed=0)
    assert not res.success and "behind the camera" in res.reason
    # the same cloud in front of the camera registers
    front = cam * [1, 1, -1]
    pf = front @ K.T
    res = solve_pnp(pf[:, :2] / pf[:, 2:], front, K, None, MatchingConfig(), seed=0)
    assert res.success and res.num_inliers == 300


def test_large_image_K_scaled():
    """A 4000x4000 image is downsampled to the model's 160x160 and K scaled with it (pixel centres kept)."""
    from m23d_infer.preprocess.image import prepare_image

    img = np.zeros((4000, 4000, 3), np.uint8)
    K = np.array([[3600.0, 0, 1999.5], [0, 3600.0, 1999.5], [0, 0, 1]])
    p = prepare_image(img, K, (160, 160))
    assert p.tensor.shape == (1, 1, 160, 160) and p.scale == (0.04, 0.04) and p.original_hw == (4000, 4000)
    np.testing.assert_allclose(p.K, [[144.0, 0, 79.5], [0, 144.0, 79.5], [0, 0, 1]])


def test_far_from_origin_cloud_is_recentred(tiny_registrar, tiny_scene):
    """A geo-referenced float64 cloud (1e6 m offsets) gives the same registration, moved back."""
    image, cloud, K = tiny_scene
    c0 = np.round(np.median(cloud.astype(np.float64), axis=0))  # the registrar re-centres on the median
    local = cloud.astype(np.float64) - c0
    offset = np.array([4.0e6, -2.5e6, 1.0e5])
    near = tiny_registrar.register(image, local, K)
    far = tiny_registrar.register(image, local + c0 + offset, K)
    assert far.success == near.success and far.num_correspondences == near.num_correspondences
    np.testing.assert_array_equal(far.pixels, near.pixels)
    assert far.points.dtype == np.float64  # float32 would round 4e6 m to 0.25-0.5 m steps
    np.testing.assert_allclose(far.points, near.points + c0 + offset, rtol=0, atol=1e-6)
    if near.success:
        p = near.points[:5].astype(np.float64)
        cam_near = p @ near.R.T + near.t
        cam_far = (p + c0 + offset) @ far.R.T + far.t
        np.testing.assert_allclose(cam_far, cam_near, atol=1e-6)

    # a few stray points far away (0.4 % of the cloud, under the extent check's trim) do not move the centre
    # off the scene (a mean would land ~4e6 m away, where float32 keeps 0.25 m steps of the scene)
    stray = np.vstack([local + c0 + offset, np.full((len(local) // 250 + 1, 3), 1.0e9)])
    points0, centre = tiny_registrar._prepare_cloud(stray)
    np.testing.assert_allclose(centre, c0 + offset, atol=1.0)


_MEMORY_SCRIPT = textwrap.dedent("""
    import json, numpy as np
    from m23d_infer import Registrar

    def kb(key):
        for line in open("/proc/self/status"):
            if line.startswith(key):
                return int(line.split()[1])

    reg = Registrar({model!r}, num_threads=2, max_points={cap})
    image, K, small = np.load({image!r}), np.load({K!r}), np.load({cloud!r})
    reg.register(image, small, K)
    before = kb("VmHWM")
    big = np.load({big!r})
    r = reg.register(image, big, K)
    print(json.dumps({{"before_kb": before, "after_kb": kb("VmHWM"), "cloud_mb": big.nbytes / 2**20,
                      "k": r.num_correspondences, "timings": r.timings}}))
""")


def test_two_million_points_bounded_memory(tmp_path, env, tiny_model_path, tiny_scene):
    """2e6 points, over the cap: voxelised, capped; the extra peak memory is a small multiple of the cloud.

    Measured in a fresh process (VmHWM after a warm-up call vs after the 2e6-point call); the cap is set
    below the voxelised size (7k) so that the capped path runs.
    """
    image, cloud, K = tiny_scene
    big = _inputs(env, next(c for c in CASES if c.id == "cloud_2M_points"))["cloud"]
    for name, a in (("image", image), ("K", K), ("cloud", cloud)):
        np.save(tmp_path / f"{name}.npy", a)
    paths = {n: str(tmp_path / f"{n}.npy") for n in ("image", "K", "cloud")}
    script = _MEMORY_SCRIPT.format(model=str(tiny_model_path), cap=2000, big=str(big), **paths)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    m = json.loads(out.stdout.strip().splitlines()[-1])
    extra_mb = (m["after_kb"] - m["before_kb"]) / 1024
    # The 23 MB float32 cloud, its float64 copy, voxel keys and the sort: measured ~10x the cloud; refuse > 20x.
    assert extra_mb < 20 * m["cloud_mb"], m
    print(f"2e6 points: +{extra_mb:.0f} MB peak over {m['cloud_mb']:.0f} MB of cloud; timings {m['timings']}")


@pytest.mark.parametrize("case_id", ["model_corrupt", "image_missing", "cloud_millimetres"])
def test_cli_subprocess(case_id, env):
    """The real `m23d register` process: exit 2, one line on stderr, no traceback."""
    inp = _inputs(env, next(c for c in CASES if c.id == case_id))
    cmd = [sys.executable, "-c", "from m23d.cli.app import main; main()", *_cli_args(inp)]
    out = subprocess.run(
        cmd, capture_output=True, text=True, timeout=120, cwd=ROOT, env={**os.environ, "PYTHONWARNINGS": "ignore"}
    )
    assert out.returncode == 2, out.stderr
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in out.stderr, out.stderr
