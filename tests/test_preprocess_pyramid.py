"""Neighbour pyramid vs brute-force numpy references."""

import numpy as np
import pytest

from m23d_infer import graph_io
from m23d_infer.config import tiny_config
from m23d_infer.errors import ConfigError, InputShapeError
from m23d_infer.preprocess import pyramid as pyr


def _cloud(n=1500, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.uniform(0, 0.8, (n, 3))
    return p.astype(np.float32)


def brute_neighbors(queries, support, radius, limit):
    q = np.asarray(queries, np.float64)
    s = np.asarray(support, np.float64)
    out = np.full((len(q), limit), len(s), np.int64)
    for i in range(len(q)):
        d = np.linalg.norm(s - q[i], axis=1)
        keep = np.flatnonzero(d < radius)
        keep = keep[np.argsort(d[keep], kind="stable")][:limit]
        out[i, : len(keep)] = keep
    return out


def assert_same_lists(got, ref, queries, support):
    """Same index sets per row (order may differ only among equal distances), sorted by distance."""
    assert got.shape == ref.shape and got.dtype == np.int64
    n = len(support)
    sp = np.concatenate([np.asarray(support, np.float64), np.full((1, 3), np.inf)])
    for i in range(len(got)):
        assert sorted(got[i].tolist()) == sorted(ref[i].tolist()), i
        valid = got[i] < n
        assert np.all(valid[:-1] >= valid[1:]), "padding must come last"
        d = np.linalg.norm(sp[got[i][valid]] - queries[i], axis=1)
        assert np.all(np.diff(d) >= -1e-6), "sorted by distance"


def test_voxel_downsample_centroids():
    rng = np.random.default_rng(1)
    p = rng.uniform(-1, 1, (3000, 3))
    v = 0.3
    got = pyr.voxel_downsample(p, v)
    cells = np.floor(p / v).astype(np.int64)
    ref = {}
    for c, x in zip(map(tuple, cells), p):
        ref.setdefault(c, []).append(x)
    ref_pts = np.array([np.mean(ref[c], axis=0) for c in sorted(ref)])
    assert got.dtype == np.float32 and got.shape == ref_pts.shape
    np.testing.assert_allclose(got, ref_pts, atol=1e-6)
    assert pyr.voxel_downsample(np.zeros((0, 3)), v).shape == (0, 3)
    with pytest.raises(ConfigError):
        pyr.voxel_downsample(p, 0.0)


@pytest.mark.parametrize("backend", ["open3d", "scipy"])
def test_radius_neighbors_matches_brute_force(backend):
    s = _cloud(800, 2)
    q = _cloud(200, 3)
    for radius, limit in [(0.1, 8), (0.15, 40), (0.05, 3)]:
        got = pyr.radius_neighbors(q, s, radius, limit, backend=backend)
        assert_same_lists(got, brute_neighbors(q, s, radius, limit), q, s)
    # limit larger than the support: padded
    got = pyr.radius_neighbors(q, s[:5], 10.0, 9, backend=backend)
    assert np.all(got[:, 5:] == 5) and np.all(np.sort(got[:, :5], axis=1) == np.arange(5))


def test_backends_agree_and_counts():
    s, q = _cloud(1000, 4), _cloud(300, 5)
    a = pyr.radius_neighbors(q, s, 0.12, 64, backend="open3d")
    b = pyr.radius_neighbors(q, s, 0.12, 64, backend="scipy")
    assert np.array_equal(np.sort(a, 1), np.sort(b, 1))
    c = pyr.neighbor_counts(q, s, 0.12)
    d = np.linalg.norm(q[:, None].astype(np.float64) - s[None], axis=2)
    np.testing.assert_array_equal(c, (d < 0.12).sum(1))


def _surface(n=3000, seed=6):
    """Three faces of a 1 m cube: dense enough that lists get truncated."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(0, 1, (n, 3))
    p[np.arange(n), rng.integers(0, 3, n)] = 0
    return p


def test_pyramid_layout_and_contents():
    cfg = tiny_config().points
    limits = (10, 24, 12, 8)  # some stages truncate, some pad
    p0 = pyr.voxel_downsample(_surface(), cfg.voxel_size)
    pp = pyr.build_point_pyramid(p0, cfg, limits)
    s, r = cfg.num_stages, cfg.radii()
    assert pp.num_stages == s and pp.neighbor_limits == limits
    np.testing.assert_array_equal(pp.points[0], p0)
    for i in range(1, s):
        np.testing.assert_allclose(pp.points[i], pyr.voxel_downsample(pp.points[i - 1], cfg.voxel_sizes()[i]))
        assert len(pp.points[i]) < len(pp.points[i - 1])
    for i in range(s):
        P = pp.points[i]
        assert pp.neighbors[i].shape == (len(P), limits[i])
        assert_same_lists(pp.neighbors[i], brute_neighbors(P, P, r[i], limits[i]), P, P)
    for i in range(s - 1):
        a, b = pp.points[i], pp.points[i + 1]
        assert pp.subsampling[i].shape == (len(b), limits[i])
        assert_same_lists(pp.subsampling[i], brute_neighbors(b, a, r[i], limits[i]), b, a)
        assert pp.upsampling[i].shape == (len(a), limits[i + 1])
        assert_same_lists(pp.upsampling[i], brute_neighbors(a, b, 2 * r[i], limits[i + 1]), a, b)
    # truncation and padding both exercised
    assert (pp.neighbors[0] < len(p0)).all(1).any() and (pp.neighbors[1] == len(pp.points[1])).any()
    gi = pp.graph_inputs()
    assert list(gi) == graph_io.input_names(s)[1:]
    assert all(gi[f"neighbors_{i}"] is pp.neighbors[i] for i in range(s))
    assert all(v.dtype in (np.float32, np.int64) for v in gi.values())
    # every index in range of the shadow-padded support
    for i in range(s):
        assert pp.neighbors[i].max() <= len(pp.points[i])
    for i in range(s - 1):
        assert pp.subsampling[i].max() <= len(pp.points[i])
        assert pp.upsampling[i].max() <= len(pp.points[i + 1])


def test_pyramid_errors():
    cfg = tiny_config().points
    with pytest.raises(ConfigError):
        pyr.build_point_pyramid(_cloud(50), cfg, (5, 5))
    with pytest.raises(InputShapeError):
        pyr.build_point_pyramid(np.zeros((0, 3), np.float32), cfg, (5,) * 4)
    with pytest.raises(InputShapeError):
        pyr.build_point_pyramid(np.zeros((10, 2), np.float32), cfg, (5,) * 4)


def test_calibrate_neighbor_limits():
    cfg = tiny_config().points
    clouds = [pyr.voxel_downsample(_cloud(3000, k) * 2, cfg.voxel_size) for k in range(2)]
    lim = pyr.calibrate_neighbor_limits(clouds, cfg)
    assert len(lim) == cfg.num_stages and all(1 <= k <= cfg.neighbor_limit_cap for k in lim)
    # reference: 80th percentile of stage-0 self-neighbour counts, rounded up
    counts = np.concatenate([pyr.neighbor_counts(c, c, cfg.radii()[0]) for c in clouds])
    assert lim[0] == min(int(np.ceil(np.percentile(counts, 80))), cfg.neighbor_limit_cap)
    assert max(pyr.calibrate_neighbor_limits(clouds, cfg, cap=3)) == 3
    with pytest.raises(InputShapeError):
        pyr.calibrate_neighbor_limits([], cfg)


def test_runtime_numpy_side_imports_no_torch():
    import subprocess
    import sys

    code = (
        "import sys; import m23d_infer.preprocess.pyramid, m23d_infer.preprocess.patches, "
        "m23d_infer.preprocess.image, m23d_infer.preprocess.validate, m23d_infer.postprocess.matching, "
        "m23d_infer.postprocess.pnp, m23d_infer.io.readers; assert 'torch' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
