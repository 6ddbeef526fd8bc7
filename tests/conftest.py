"""Shared fixtures: a random-initialised *tiny* m23d model exported to ONNX once per test session, and a tiny
training checkpoint with a toy split for the report tools."""

from __future__ import annotations

import hashlib
import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
#: Sources whose content decides the exported tiny model (a change re-exports it).
_MODEL_SOURCES = (
    "models",
    "export",
    "m23d_infer/config.py",
    "m23d_infer/graph_io.py",
    "m23d_infer/preprocess/pyramid.py",
)


def _model_key() -> str:
    from importlib.metadata import version

    h = hashlib.sha256(version("torch").encode())
    for name in _MODEL_SOURCES:
        p = ROOT / name
        for f in sorted(p.rglob("*.py")) if p.is_dir() else [p]:
            h.update(str(f.relative_to(ROOT)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


@pytest.fixture(scope="session")
def tiny_model_path(request, tmp_path_factory):
    """Path of an ONNX file of a random-initialised tiny matcher (160x160 input, torch.manual_seed(0)).

    Exported once (unverified: test_export covers verification) and kept in pytest's cache
    (.pytest_cache), keyed by a hash of the model/export sources, the config and the torch
    version, so later sessions skip the ~10 s export. ``M23D_TEST_NO_MODEL_CACHE=1`` disables it.

    Random weights: the matches are meaningless, so tests use it for plumbing,
    robustness and determinism, never for accuracy.
    """
    if importlib.util.find_spec("torch") is None:
        pytest.skip("torch is needed to export the test model")
    cache = getattr(request.config, "cache", None)
    if cache is not None and not os.environ.get("M23D_TEST_NO_MODEL_CACHE"):
        folder = Path(cache.mkdir("m23d_tiny_model"))
    else:
        folder = tmp_path_factory.mktemp("tiny_model")
    path = folder / f"tiny-{_model_key()}.onnx"
    if not path.is_file():
        import torch

        from m23d.export.onnx_export import export_matcher
        from m23d.models import build_matcher
        from m23d.models.example_inputs import default_neighbor_limits
        from m23d_infer.config import tiny_config

        cfg = tiny_config()
        torch.manual_seed(0)
        tmp = folder / f"tmp-{os.getpid()}.onnx"
        export_matcher(build_matcher(cfg).eval(), cfg, default_neighbor_limits(cfg.points), tmp, verify=False)
        os.replace(tmp, path)  # atomic: a concurrent session never sees a half-written file
    return path


@pytest.fixture(scope="session")
def tiny_registrar(tiny_model_path):
    """One Registrar over the tiny model (2 intra-op threads; shared by the tests of a session)."""
    from m23d_infer import Registrar

    return Registrar(tiny_model_path, num_threads=2)


@pytest.fixture(scope="session")
def tiny_scene():
    """A small matching image/cloud/K triple for the tiny model: (image uint8 160x160x3, cloud (N,3) m, K)."""
    from m23d_infer.preprocess.pyramid import voxel_downsample

    rng = np.random.default_rng(0)
    u, v = rng.uniform(0, 1.3, (2, 3, 4000))  # a floor and two walls, 1.3 m, voxelised, 1500 points
    bump = 0.06 * np.sin(2.5 * u / 1.3 * np.pi) * np.cos(1.5 * v / 1.3 * np.pi)
    faces = [
        np.stack([u[0], v[0], bump[0]], 1),
        np.stack([0.3 * bump[1], u[1], v[1]], 1),
        np.stack([u[2], -0.3 * bump[2], v[2]], 1),
    ]
    cloud = voxel_downsample(np.concatenate(faces), 0.025)
    cloud = cloud[np.sort(rng.permutation(len(cloud))[:1500])] + np.array([-0.5, -0.5, 1.5], np.float32)
    low = rng.random((12, 12, 3))
    import cv2

    image = (255 * cv2.resize(low, (160, 160), interpolation=cv2.INTER_CUBIC).clip(0, 1)).astype(np.uint8)
    K = np.array([[140.0, 0.0, 79.5], [0.0, 140.0, 79.5], [0.0, 0.0, 1.0]])
    return image, cloud.astype(np.float32), K


@pytest.fixture(scope="session")
def make_tiny_checkpoint(tmp_path_factory):
    """A factory: ``make(cfg=None, provenance=None, **split)`` -> (checkpoint path, toy metadata folder).

    The checkpoint holds a random-initialised matcher of ``cfg`` (default: ``tiny_config()``, 160x160;
    torch.manual_seed(0)), weights only, with ``provenance``; the folder a 2+2-scene box-room split, 1,500
    points per cloud, at the config's image size (``split`` overrides ``write_box_room_split``'s arguments).
    """
    import torch

    from m23d.models import build_matcher, save_checkpoint
    from m23d.models.example_inputs import default_neighbor_limits
    from m23d.train.toy_data import write_box_room_split
    from m23d_infer.config import tiny_config

    def make(cfg=None, provenance=None, **split):
        cfg = cfg or tiny_config()
        torch.manual_seed(0)
        folder = tmp_path_factory.mktemp("tiny_checkpoint")
        ckpt = save_checkpoint(
            folder / "tiny.pt", build_matcher(cfg), default_neighbor_limits(cfg.points), provenance=provenance
        )
        split = {
            "num_train": 2,
            "num_val": 2,
            "num_points": 1500,
            "seed": 0,
            "height": cfg.image_height,
            "width": cfg.image_width,
            **split,
        }
        return ckpt, write_box_room_split(folder / "toy", **split)

    return make


@pytest.fixture(scope="session")
def tiny_checkpoint(make_tiny_checkpoint):
    """A random-initialised tiny training checkpoint (weights only) and a 2+2-scene toy metadata folder."""
    return make_tiny_checkpoint()
