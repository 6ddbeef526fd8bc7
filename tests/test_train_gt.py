"""Ground truth: node overlaps and pixel-point pairs, against hand-made scenes and a brute-force loop."""

from __future__ import annotations

import numpy as np
import pytest

from m23d.train.gt import fine_correspondences, image_geometry, node_overlaps, point_geometry
from m23d_infer.config import PatchConfig
from m23d_infer.preprocess.patches import image_patches, partition_points

K = np.array([[20.0, 0, 19.5], [0, 20.0, 19.5], [0, 0, 1]])
PATCHES = PatchConfig(cell_px=20, image_levels=1, min_points_per_node=0)


def _plane_scene():
    """A 40x40 image of a plane at z = 2 m; fine pixels (stride 2) back-project 0.2 m apart."""
    depth = np.full((40, 40), 2.0)
    img = image_geometry(depth, K, stride=2, max_depth=6.0)
    return depth, img


def test_image_geometry_backprojects():
    _, img = _plane_scene()
    assert img.fine_shape == (20, 20)
    # fine entry (y=3, x=5) is pixel (u, v) = (10, 6): X = (10 - 19.5) * 2 / 20
    p = img.points[3 * 20 + 5].numpy()
    np.testing.assert_allclose(p, [(10 - 19.5) * 0.1, (6 - 19.5) * 0.1, 2.0], rtol=1e-6)
    assert img.valid.all()


def test_overlap_full_half_and_none():
    _, img = _plane_scene()
    ip = image_patches(40, 40, PATCHES)  # 2x2 nodes of 20 px, 10x10 fine pixels each
    bp = img.points.numpy()
    pix0 = ip.pixel_index[0][0]  # top-left node
    # point node A: exactly the back-projected pixels of the top half of node 0 (50 of its 100 pixels)
    a = bp[pix0[:50]]
    # point node B: 30 points 2 m behind the camera (never visible)
    b = np.random.default_rng(0).normal(size=(30, 3)) * 0.05 + [0, 0, -2.0]
    pts = np.concatenate([a, b]).astype(np.float32)
    nodes = np.stack([a.mean(0), b.mean(0)]).astype(np.float32)
    pp = partition_points(pts, nodes, PATCHES)
    pcd = point_geometry(pts, K, np.eye(4))
    gt = node_overlaps(img, ip, pcd, pp, radius_3d=0.0375, radius_2d=8.0)
    assert gt.img_nodes.tolist() == [0] and gt.pcd_nodes.tolist() == [0]
    assert gt.img_overlaps.item() == pytest.approx(0.5)
    assert gt.pcd_overlaps.item() == pytest.approx(1.0)

    # a 3 cm shift along the optical axis still matches (< 3.75 cm); 5 cm does not
    for shift, expect in ((0.03, 1), (0.05, 0)):
        moved = pts + np.array([0, 0, shift], np.float32) * (pts[:, 2:3] > 0)
        gt = node_overlaps(img, ip, point_geometry(moved, K, np.eye(4)), pp, 0.0375, 8.0)
        assert len(gt) == expect


def test_fine_pairs_plane_and_occlusion():
    depth, img = _plane_scene()
    bp = img.points.numpy()
    # point 0: on a fine pixel; point 1: 1 cm off; point 2: behind the plane (occluded, 0.5 m)
    # point 3: outside the image; point 4: behind the camera
    pts = np.array([bp[45], bp[46] + [0.01, 0, 0], bp[47] * 1.25, [50, 0, 2], [0, 0, -1]], np.float32)
    pcd = point_geometry(pts, K, np.eye(4))
    gt = fine_correspondences(img, pcd, 0.0375, 8.0)
    assert gt.points.tolist() == [0, 1]
    assert gt.pixels.tolist() == [45, 46]


def test_gt_pose_is_applied():
    _, img = _plane_scene()
    bp = img.points.numpy()
    T = np.eye(4)
    T[:3, 3] = [0.3, -0.1, 0.5]  # x_cam = p + t
    pts = (bp[[45, 100, 201]] - T[:3, 3]).astype(np.float32)  # cloud frame
    gt = fine_correspondences(img, point_geometry(pts, K, T), 0.0375, 8.0)
    assert gt.pixels.tolist() == [45, 100, 201]


def _brute_force(img, ip, pcd, pp, r3, r2):
    out = {}
    pts, uv, front = pcd.points_cam.numpy(), pcd.uv.numpy(), pcd.in_front.numpy()
    for level, pix in enumerate(ip.pixel_index):
        for i, row in enumerate(pix):
            ok_px = img.valid.numpy()[row]
            ipts, iuv = img.points.numpy()[row][ok_px], img.uv.numpy()[row][ok_px]
            if len(ipts) == 0:
                continue
            for j in range(pp.num_nodes):
                if not pp.node_valid[j]:
                    continue
                idx = pp.node_indices[j][pp.node_masks[j]]
                idx = idx[front[idx]]
                if len(idx) == 0:
                    continue
                d = np.linalg.norm(ipts[:, None] - pts[idx][None], axis=-1)
                nn = d.argmin(1)
                oki = (d.min(1) < r3) & (np.linalg.norm(iuv - uv[idx][nn], axis=1) < r2)
                nn = d.argmin(0)
                okp = (d.min(0) < r3) & (np.linalg.norm(uv[idx] - iuv[nn], axis=1) < r2)
                ri, rp = oki.sum() / len(ipts), okp.sum() / len(pp.node_indices[j][pp.node_masks[j]])
                if ri > 0 and rp > 0:
                    out[(i + ip.node_level_offset[level], j)] = (ri, rp)
    return out


def test_node_overlaps_match_brute_force():
    rng = np.random.default_rng(3)
    depth = 1.5 + 0.3 * rng.random((80, 80))
    depth[:10] = 0  # a band without depth
    Kb = np.array([[60.0, 0, 39.5], [0, 60.0, 39.5], [0, 0, 1]])
    patches = PatchConfig(cell_px=20, image_levels=2, min_points_per_node=3)
    img = image_geometry(depth, Kb, 2, 6.0)
    ip = image_patches(80, 80, patches)
    vis = img.points.numpy()[img.valid.numpy()]
    pts = np.concatenate(
        [
            vis[rng.choice(len(vis), 300)] + rng.normal(size=(300, 3)) * 0.02,
            rng.normal(size=(100, 3)) * 0.5 + [0, 0, 1.6],
        ]
    ).astype(np.float32)
    nodes = pts[rng.choice(len(pts), 12, replace=False)]
    pp = partition_points(pts, nodes, patches)
    T = np.eye(4)
    pcd = point_geometry(pts, Kb, T)
    gt = node_overlaps(img, ip, pcd, pp, 0.0375, 8.0)
    got = {
        (int(a), int(b)): (float(c), float(d))
        for a, b, c, d in zip(gt.img_nodes, gt.pcd_nodes, gt.img_overlaps, gt.pcd_overlaps)
    }
    ref = _brute_force(img, ip, pcd, pp, 0.0375, 8.0)
    assert len(ref) > 5
    assert set(got) == set(ref)
    for key, (ri, rp) in ref.items():
        assert got[key][0] == pytest.approx(ri, abs=1e-6)
        assert got[key][1] == pytest.approx(rp, abs=1e-6)
