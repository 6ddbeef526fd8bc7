"""Coarse and fine matching vs plain-loop references."""

import numpy as np
import pytest

from m23d_infer.config import MatchingConfig, PatchConfig
from m23d_infer.postprocess import matching as mt
from m23d_infer.preprocess.patches import image_patches, partition_points


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def ref_coarse(a, b, va, vb, cfg):
    ia, ib = [i for i in range(len(a)) if va[i]], [j for j in range(len(b)) if vb[j]]
    d = {(i, j): float(np.sqrt(max(2 - 2 * np.clip(np.dot(a[i], b[j]), -1, 1), 0))) for i in ia for j in ib}
    k = cfg.coarse_topk
    row = {i: set(sorted(ib, key=lambda j: d[i, j])[:k]) for i in ia}
    col = {j: set(sorted(ia, key=lambda i: d[i, j])[:k]) for j in ib}
    cand = sorted([(d[i, j], i, j) for i in ia for j in ib if j in row[i] and i in col[j]])
    passed = [c for c in cand if c[0] <= cfg.coarse_max_distance]
    if len(passed) < min(cfg.coarse_min_pairs, len(cand)):
        passed = cand[: cfg.coarse_min_pairs]
    return passed


@pytest.mark.parametrize("max_dist,min_pairs,k", [(1.2, 5, 3), (0.9, 40, 2), (1.1, 10, 1), (0.1, 7, 3)])
def test_coarse_match_vs_loop(max_dist, min_pairs, k):
    rng = np.random.default_rng(0)
    a, b = _unit(rng.normal(size=(42, 6))), _unit(rng.normal(size=(30, 6)))
    va, vb = rng.random(42) > 0.2, rng.random(30) > 0.1
    cfg = MatchingConfig(coarse_topk=k, coarse_max_distance=max_dist, coarse_min_pairs=min_pairs)
    got = mt.coarse_match(a.astype(np.float32), b.astype(np.float32), va, vb, cfg)
    ref = ref_coarse(a.astype(np.float32).astype(np.float64), b.astype(np.float32).astype(np.float64), va, vb, cfg)
    assert [(i, j) for _, i, j in ref] == list(zip(got.img_nodes.tolist(), got.pcd_nodes.tolist()))
    np.testing.assert_allclose(got.distances, [r[0] for r in ref], atol=1e-9)
    np.testing.assert_allclose(got.scores, 1 - got.distances**2 / 2, atol=1e-9)
    assert va[got.img_nodes].all() and vb[got.pcd_nodes].all()


def test_coarse_match_empty():
    cfg = MatchingConfig()
    a = _unit(np.ones((4, 3)))
    got = mt.coarse_match(a, a, np.zeros(4, bool), None, cfg)
    assert len(got) == 0 and got.img_nodes.dtype == np.int64


def ref_fine(f, p, coarse, ip, pp, cfg):
    """One patch pair at a time, one entry at a time."""
    df = f.shape[0]
    flat = f.reshape(df, -1).T.astype(np.float64)
    n0 = len(p)
    best = {}
    level_of = ip.node_level()
    for a, b in zip(coarse.img_nodes, coarse.pcd_nodes):
        lvl = level_of[a]
        pix = ip.pixel_index[lvl][a - ip.node_level_offset[lvl]]
        pts = [q for q in pp.node_indices[b] if q < n0]
        if not pts:
            continue
        s = np.array([[0.5 * (np.dot(flat[x], p[q]) + 1) for q in pts] for x in pix])
        k = cfg.fine_topk
        for i in range(len(pix)):
            row = np.argsort(-s[i], kind="stable")[:k]
            for j in row:
                col = np.argsort(-s[:, j], kind="stable")[:k]
                if i in col and s[i, j] > cfg.fine_min_score:
                    key = (int(pix[i]), int(pts[j]))
                    best[key] = max(best.get(key, -1), s[i, j])
    return best


@pytest.mark.parametrize("k", [1, 2])
def test_fine_match_vs_loop(k):
    rng = np.random.default_rng(1)
    pcfg = PatchConfig(cell_px=20, image_levels=3, pixel_stride=2, max_points_per_node=12, min_points_per_node=2)
    ip = image_patches(80, 160, pcfg)  # 32 + 8 + 2 nodes, patches of 100 / 400 / 1600 pixels
    pts = rng.uniform(0, 1, (150, 3))
    nodes = rng.uniform(0, 1, (9, 3))
    pp = partition_points(pts, nodes, pcfg)
    df = 4
    pcd_fine = _unit(rng.normal(size=(150, df))).astype(np.float32)
    img_fine = _unit(rng.normal(size=(40 * 80, df))).T.reshape(1, df, 40, 80).astype(np.float32)
    # pairs from every level, duplicates of pixels across levels included
    img_nodes = np.array([0, 5, 31, 33, 39, 40, 41, 0, 12])
    pcd_nodes = np.array([1, 2, 3, 1, 4, 0, 5, 2, 1])
    coarse = mt.CoarseMatches(img_nodes, pcd_nodes, np.zeros(9), np.zeros(9))
    cfg = MatchingConfig(fine_topk=k, fine_min_score=0.8)
    got = mt.fine_match(img_fine, pcd_fine, coarse, ip, pp, cfg)
    ref = ref_fine(img_fine[0], pcd_fine.astype(np.float64), coarse, ip, pp, cfg)
    assert len(got) == len(ref) > 20
    got_keys = list(zip(got.pixel_indices.tolist(), got.point_indices.tolist()))
    assert len(set(got_keys)) == len(got_keys), "duplicates dropped"
    assert set(got_keys) == set(ref)
    np.testing.assert_allclose(got.scores, [ref[key] for key in got_keys], atol=1e-5)
    assert np.all(np.diff(got.scores) <= 0), "best first"
    np.testing.assert_array_equal(got.pixels, ip.pixel_uv(got.pixel_indices))
    assert got.pixels.dtype == np.float64 and got.point_indices.dtype == np.int64
    # the (Df, H/s, W/s) layout works as well, and chunking does not change the result
    old = mt._FINE_CHUNK_ELEMENTS
    try:
        mt._FINE_CHUNK_ELEMENTS = 1
        got2 = mt.fine_match(img_fine[0], pcd_fine, coarse, ip, pp, cfg)
    finally:
        mt._FINE_CHUNK_ELEMENTS = old
    np.testing.assert_array_equal(got2.point_indices, got.point_indices)
    np.testing.assert_array_equal(got2.pixel_indices, got.pixel_indices)


def test_fine_match_empty_and_planted():
    pcfg = PatchConfig(cell_px=20, image_levels=1, pixel_stride=2, max_points_per_node=8, min_points_per_node=0)
    ip = image_patches(20, 20, pcfg)  # one node of 100 pixels
    pts = np.random.default_rng(2).uniform(size=(5, 3))
    pp = partition_points(pts, pts.mean(0, keepdims=True), pcfg)
    df = 3
    img = np.zeros((df, 10, 10), np.float32)
    img[0] = 1.0
    pcd = np.tile(np.array([[0, 1, 0]], np.float32), (5, 1))
    pcd[3] = [1, 0, 0]  # point 3 matches every pixel; pixels tie, mutual picks one
    coarse = mt.CoarseMatches(np.array([0]), np.array([0]), np.zeros(1), np.zeros(1))
    got = mt.fine_match(img, pcd, coarse, ip, pp, MatchingConfig(fine_topk=1, fine_min_score=0.75))
    assert got.point_indices.tolist() == [3] and got.scores[0] == pytest.approx(1.0)
    empty = mt.fine_match(img, pcd, mt.CoarseMatches(*(np.zeros(0, np.int64),) * 4), ip, pp, MatchingConfig())
    assert len(empty) == 0 and empty.pixels.shape == (0, 2)
