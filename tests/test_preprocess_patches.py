"""Point partition and image patches vs plain references."""

import numpy as np
import pytest

from m23d_infer.config import PatchConfig, paper_config, tiny_config
from m23d_infer.errors import ConfigError, InputShapeError
from m23d_infer.preprocess import patches as pt


def test_partition_matches_brute_force():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 1, (1200, 3))
    nodes = rng.uniform(0, 1, (40, 3))
    nodes[-1] = 50.0  # a node nobody joins
    cfg = PatchConfig(max_points_per_node=20, min_points_per_node=25)
    pp = pt.partition_points(pts, nodes, cfg)
    d = np.linalg.norm(pts[:, None] - nodes[None], axis=2)
    owner = d.argmin(1)
    np.testing.assert_array_equal(pp.point_to_node, owner)
    assert pp.node_indices.shape == (40, 20) and pp.node_indices.dtype == np.int64
    for j in range(40):
        mine = np.flatnonzero(owner == j)
        mine = mine[np.argsort(d[mine, j], kind="stable")][:20]
        ref = np.full(20, len(pts))
        ref[: len(mine)] = mine
        np.testing.assert_array_equal(pp.node_indices[j], ref)
        assert pp.node_sizes[j] == (owner == j).sum()
        assert pp.node_valid[j] == ((owner == j).sum() > 25)
    np.testing.assert_array_equal(pp.node_masks, pp.node_indices < len(pts))
    assert not pp.node_valid[-1] and not pp.node_masks[-1].any()
    assert pp.node_valid.any() and not pp.node_valid.all()
    with pytest.raises(InputShapeError):
        pt.partition_points(pts, np.zeros((0, 3)), cfg)


def test_image_patches_indices():
    cfg = tiny_config().patches  # cells 20/40/80, stride 2
    H, W = 160, 240
    ip = pt.image_patches(H, W, cfg)
    s = cfg.pixel_stride
    assert ip.cells == (20, 40, 80) and ip.fine_shape == (80, 120)
    assert ip.grid_shapes == ((8, 12), (4, 6), (2, 3))
    assert ip.node_level_offset == (0, 96, 120) and ip.num_nodes == 126
    # reference: loop over nodes and pixels
    for level, c in enumerate(ip.cells):
        gh, gw = ip.grid_shapes[level]
        assert ip.pixel_index[level].shape == (gh * gw, (c // s) ** 2)
        for node in range(gh * gw):
            r, k = divmod(node, gw)  # row-major
            ref = [
                (v // s) * (W // s) + (u // s)
                for v in range(r * c, (r + 1) * c, s)
                for u in range(k * c, (k + 1) * c, s)
            ]
            np.testing.assert_array_equal(ip.pixel_index[level][node], ref)
        # the cells of a level tile the fine map exactly once
        assert np.array_equal(np.sort(ip.pixel_index[level].ravel()), np.arange(80 * 120))
    uv = ip.pixel_uv(ip.pixel_index[1][7])
    r, k = divmod(7, 6)
    assert uv[0].tolist() == [k * 40, r * 40] and uv[1].tolist() == [k * 40 + 2, r * 40]
    centers = ip.node_centers_uv()
    assert centers.shape == (126, 2)
    np.testing.assert_allclose(centers[0], [9.5, 9.5])
    np.testing.assert_allclose(centers[96 + 7], [1 * 40 + 19.5, 1 * 40 + 19.5])
    assert ip.level_slice(2) == slice(120, 126)
    np.testing.assert_array_equal(np.bincount(ip.node_level()), [96, 24, 6])
    with pytest.raises(ConfigError):
        pt.image_patches(100, 160, cfg)


def test_paper_node_count():
    cfg = paper_config()
    assert pt.image_patches(480, 640, cfg.patches).num_nodes == 1008


def test_image_node_valid():
    cfg = tiny_config().patches
    ip = pt.image_patches(160, 160, cfg)
    assert pt.image_node_valid(None, ip, cfg).all()
    depth = np.zeros((160, 160))
    depth[0, 0] = 1.0  # node 0 of every level (sampled pixel)
    depth[1, 21] = 2.0  # odd row: not a sampled pixel -> ignored
    depth[40, 60] = cfg.max_depth + 0.1  # too far
    depth[100, 100] = np.nan
    depth[42, 62] = cfg.max_depth  # exactly max_depth: valid; fine (21, 31), level-0 node (2, 3)
    v = pt.image_node_valid(depth, ip, cfg)
    ref = np.zeros(ip.num_nodes, bool)
    ref[[0, 64, 80]] = True
    ref[0 * 8 + 0] = True
    ref[2 * 8 + 3] = True  # level 0, cell (2,3)
    ref[64 + 1 * 4 + 1] = True  # level 1 cell (1,1) contains (42,62)
    ref[80 + 0] = True  # level 2 cell (0,0) contains both
    np.testing.assert_array_equal(v, ref)
    with pytest.raises(InputShapeError):
        pt.image_node_valid(np.zeros((80, 80)), ip, cfg)
