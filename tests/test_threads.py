"""Sharing and determinism.

* One Registrar used from 4 threads at once gives the same results as sequential calls.
* The same inputs give the same pose, bit for bit: seeded RANSAC (``Registrar(seed=...)``),
  also from a second Registrar instance over the same model file.
* The seed is honoured end to end: it reaches the PnP and the ``max_points`` subsample, and the
  CLI's ``--seed`` reaches the Registrar.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from stubs import assert_same_registration as _same

import m23d_infer.registrar as registrar_module
from m23d_infer import Registrar


@pytest.fixture(scope="module")
def inputs(tiny_scene):
    """Four different (image, cloud, K) triples."""
    image, cloud, K = tiny_scene
    rng = np.random.default_rng(5)
    out = []
    for i in range(4):
        img = np.roll(image, 17 * i, axis=1) if i else image
        keep = np.sort(rng.choice(len(cloud), 900 + 150 * i, replace=False))
        out.append((img, cloud[keep], K))
    return out


@pytest.mark.slow
def test_four_threads_match_sequential(tiny_registrar, inputs):
    sequential = [tiny_registrar.register(*x) for x in inputs]
    assert any(r.num_correspondences for r in sequential)  # the comparison is not vacuous
    jobs = [0, 1, 2, 3, 3, 2, 1, 0]  # every input twice, all four threads busy at once
    with ThreadPoolExecutor(max_workers=4) as pool:
        threaded = list(pool.map(lambda i: tiny_registrar.register(*inputs[i]), jobs))
    for i, res in zip(jobs, threaded):
        _same(res, sequential[i])


@pytest.mark.slow
def test_same_inputs_same_pose_across_instances(tiny_registrar, tiny_model_path, inputs):
    other = Registrar(tiny_model_path, num_threads=2, seed=tiny_registrar.seed)
    for x in inputs[:2]:
        first = tiny_registrar.register(*x)
        _same(tiny_registrar.register(*x), first)
        _same(other.register(*x), first)


def test_seed_reaches_pnp_and_subsample(monkeypatch, tiny_model_path, inputs):
    seen = []
    real = registrar_module.solve_pnp

    def spy(pixels, points, K, dist, cfg, seed=0, **kw):
        seen.append(seed)
        return real(pixels, points, K, dist, cfg, seed, **kw)

    monkeypatch.setattr(registrar_module, "solve_pnp", spy)
    img, cloud, K = inputs[3]
    a = Registrar(tiny_model_path, num_threads=2, seed=11, max_points=300).register(img, cloud, K)
    b = Registrar(tiny_model_path, num_threads=2, seed=12, max_points=300).register(img, cloud, K)
    assert seen == [11, 12]
    # the cap keeps a seeded random subset: the seed changes which points are kept
    assert a.num_correspondences and b.num_correspondences
    pa = {tuple(p) for p in a.points.tolist()}
    pb = {tuple(p) for p in b.points.tolist()}
    assert pa != pb


def test_cli_seed_reaches_registrar(monkeypatch, tmp_path, tiny_model_path, tiny_scene):
    import cv2
    from typer.testing import CliRunner

    from m23d.cli.app import app

    image, cloud, K = tiny_scene
    cv2.imwrite(str(tmp_path / "i.png"), image[:, :, ::-1])
    np.save(tmp_path / "c.npy", cloud[:300])
    np.savetxt(tmp_path / "K.txt", K)
    seeds = []

    class Spy(registrar_module.Registrar):
        def __init__(self, *args, **kwargs):
            seeds.append(kwargs.get("seed"))
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(registrar_module, "Registrar", Spy)
    res = CliRunner().invoke(
        app,
        [
            "register",
            str(tmp_path / "i.png"),
            str(tmp_path / "c.npy"),
            "-k",
            str(tmp_path / "K.txt"),
            "-m",
            str(tiny_model_path),
            "--seed",
            "7",
        ],
    )
    assert res.exit_code in (0, 1), res.output
    assert seeds == [7]
