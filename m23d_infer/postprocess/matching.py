"""Coarse (patch) and fine (pixel-point) matching on the matcher's outputs (docs/DESIGN.md §2, "Postprocess").

Coarse: distance ``sqrt(2 - 2 cos)`` between the valid image and point nodes,
mutual top-k (``coarse_topk``), keep pairs with distance <= ``coarse_max_distance``;
if fewer than ``min(coarse_min_pairs, candidates)`` pass, take the
``coarse_min_pairs`` best mutual candidates instead.

Fine: inside every coarse pair, the image patch's pixels against the node's
points (padding masked), similarity ``0.5 (cos + 1)``, mutual top-k
(``fine_topk``), keep > ``fine_min_score``; merge all pairs and drop duplicate
(pixel, point) pairs. Vectorised as one batched matmul per image level (levels
have different patch sizes), in chunks of pairs to bound memory.

Descriptors are expected L2-normalised (the graph's outputs are). Ties in
similarity are broken arbitrarily.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from m23d_infer.config import MatchingConfig
from m23d_infer.errors import InputShapeError
from m23d_infer.preprocess.patches import ImagePatches, PointPatches

__all__ = ["CoarseMatches", "FineMatches", "coarse_match", "fine_match", "mutual_topk_mask"]

#: Fine matching processes at most about this many similarity entries at once (memory bound).
_FINE_CHUNK_ELEMENTS = 1 << 23
#: OpenBLAS runs a matrix product of at most this many multiply-adds (M x N x K) on one thread
#: (``GEMM_MULTITHREAD_THRESHOLD`` 4 x 65536) and threads larger ones; its threads spin-wait for work, which at the
#: postprocess's sizes costs far more than it gains: on a loaded two-core machine the fine stage's threaded products
#: took 16x the CPU time and 9x the wall time of the same products one thread each (the real TUM frame,
#: bench/profile_fine.py). The postprocess keeps its products under this bound.
SINGLE_THREAD_GEMM_MNK = 1 << 18
#: Each product of the fine similarities is cut into row blocks of at most this many multiply-adds (0: one product
#: per pair, the reference). The single-thread kernel rounds differently from the threaded one (by ~1 ulp, as any
#: change of OPENBLAS_NUM_THREADS does), and now the same on any machine whatever its thread count.
_FINE_GEMM_MAX_MNK = SINGLE_THREAD_GEMM_MNK


@dataclass
class CoarseMatches:
    """Matched node pairs, best (smallest distance) first.

    Attributes:
        img_nodes: (C,) int64 rows of ``img_coarse`` (image node ids).
        pcd_nodes: (C,) int64 rows of ``pcd_coarse`` (point node ids).
        scores: (C,) float64 cosine similarity of the pair (higher is better).
        distances: (C,) float64 ``sqrt(2 - 2 cos)``.
    """

    img_nodes: np.ndarray
    pcd_nodes: np.ndarray
    scores: np.ndarray
    distances: np.ndarray

    def __len__(self) -> int:
        return len(self.img_nodes)


@dataclass
class FineMatches:
    """Pixel-point correspondences, best score first.

    Attributes:
        pixels: (K, 2) float64 (u, v) in model-input pixels.
        point_indices: (K,) int64 indices into the stage-0 points.
        scores: (K,) float64 similarity 0.5 (cos + 1).
        pixel_indices: (K,) int64 flat indices into the (H/s) x (W/s) fine map.
    """

    pixels: np.ndarray
    point_indices: np.ndarray
    scores: np.ndarray
    pixel_indices: np.ndarray

    def __len__(self) -> int:
        return len(self.point_indices)


def mutual_topk_mask(scores: np.ndarray, k: int, valid: np.ndarray | None = None) -> np.ndarray:
    """Mutual top-k of the last two axes of ``scores`` (..., R, C), larger is better.

    An entry is kept when it is among the k best of its row and among the k
    best of its column, both counted over ``valid`` entries only.
    Returns a bool array of the same shape.
    """
    s = np.asarray(scores)
    if valid is not None:
        s = np.where(valid, s, -np.inf)
    rows, cols = s.shape[-2], s.shape[-1]
    out = np.zeros(s.shape, bool)
    if rows == 0 or cols == 0 or k < 1:
        return out
    kr, kc = min(k, cols), min(k, rows)
    row_top = np.argpartition(-s, kr - 1, axis=-1)[..., :kr]
    col_top = np.argpartition(-s, kc - 1, axis=-2)[..., :kc, :]
    row_mask = np.zeros(s.shape, bool)
    np.put_along_axis(row_mask, row_top, True, axis=-1)
    col_mask = np.zeros(s.shape, bool)
    np.put_along_axis(col_mask, col_top, True, axis=-2)
    out = row_mask & col_mask
    if valid is not None:
        out &= valid
    return out


def _mutual_topk_entries(scores: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(b, i, j) of the mutual top-k entries of a (B, R, C) score stack (invalid entries already -inf)."""
    if k == 1:  # argmax fast path (argpartition over the full stack is ~10x slower)
        row_arg = scores.argmax(axis=-1)  # (B, R)
        col_arg = scores.argmax(axis=-2)  # (B, C)
        b, i = np.nonzero(np.take_along_axis(col_arg, row_arg, axis=-1) == np.arange(scores.shape[1]))
        return b, i, row_arg[b, i]
    return np.nonzero(mutual_topk_mask(scores, k))


def _batched_similarity(a: np.ndarray, b: np.ndarray, max_mnk: int | None = None) -> np.ndarray:
    """(c, R, C) = a (c, R, D) @ b (c, C, D)^T in float32, in row blocks of at most ``max_mnk`` multiply-adds per
    product (``_FINE_GEMM_MAX_MNK``; 0: one product per pair, the reference)."""
    max_mnk = _FINE_GEMM_MAX_MNK if max_mnk is None else max_mnk
    bt = b.transpose(0, 2, 1)
    c, rows, d = a.shape
    step = max(1, max_mnk // max(1, d * b.shape[1])) if max_mnk else rows
    if step >= rows:
        return np.matmul(a, bt)
    out = np.empty((c, rows, b.shape[1]), np.result_type(a, b))
    for r0 in range(0, rows, step):
        np.matmul(a[:, r0 : r0 + step], bt, out=out[:, r0 : r0 + step])
    return out


def _check2(name, a, d=None):
    a = np.asarray(a)
    if a.ndim != 2 or (d is not None and a.shape[1] != d):
        raise InputShapeError(f"{name} must be 2-D" + (f" with {d} columns" if d else "") + f", got {a.shape}")
    return a


def coarse_match(
    img_coarse: np.ndarray,
    pcd_coarse: np.ndarray,
    img_valid: np.ndarray | None,
    pcd_valid: np.ndarray | None,
    cfg: MatchingConfig,
) -> CoarseMatches:
    """Match image nodes to point nodes.

    Args:
        img_coarse: (M, Dc) L2-normalised image node descriptors.
        pcd_coarse: (N, Dc) L2-normalised point node descriptors.
        img_valid, pcd_valid: (M,), (N,) bool or None (all valid).
        cfg: ``coarse_topk``, ``coarse_max_distance``, ``coarse_min_pairs``.

    Returns:
        CoarseMatches, best first (ties by image node, then point node).
    """
    a = _check2("img_coarse", img_coarse).astype(np.float64)
    b = _check2("pcd_coarse", pcd_coarse, a.shape[1]).astype(np.float64)
    va = np.ones(len(a), bool) if img_valid is None else np.asarray(img_valid, bool).reshape(-1)
    vb = np.ones(len(b), bool) if pcd_valid is None else np.asarray(pcd_valid, bool).reshape(-1)
    if va.shape != (len(a),) or vb.shape != (len(b),):
        raise InputShapeError(f"node masks must be ({len(a)},) and ({len(b)},), got {va.shape} and {vb.shape}")
    ia, ib = np.flatnonzero(va), np.flatnonzero(vb)
    empty = np.zeros(0, np.int64)
    if len(ia) == 0 or len(ib) == 0:
        return CoarseMatches(empty, empty, np.zeros(0), np.zeros(0))
    cos = np.clip(a[ia] @ b[ib].T, -1.0, 1.0)
    dist = np.sqrt(np.maximum(2.0 - 2.0 * cos, 0.0))
    cand = mutual_topk_mask(-dist, cfg.coarse_topk)
    r, c = np.nonzero(cand)  # row-major: sorted by (image node, point node)
    d = dist[r, c]
    order = np.argsort(d, kind="stable")
    r, c, d = r[order], c[order], d[order]
    keep = d <= cfg.coarse_max_distance
    if keep.sum() < min(cfg.coarse_min_pairs, len(d)):
        keep = np.arange(len(d)) < cfg.coarse_min_pairs
    r, c, d = r[keep], c[keep], d[keep]
    return CoarseMatches(ia[r].astype(np.int64), ib[c].astype(np.int64), cos[r, c], d)


def fine_match(
    img_fine: np.ndarray,
    pcd_fine: np.ndarray,
    coarse: CoarseMatches,
    image_patches: ImagePatches,
    point_patches: PointPatches,
    cfg: MatchingConfig,
) -> FineMatches:
    """Dense pixel-point matches inside the coarse pairs.

    Args:
        img_fine: (Df, H/s, W/s) or (1, Df, H/s, W/s) L2-normalised fine image map.
        pcd_fine: (N0, Df) L2-normalised stage-0 point descriptors.
        coarse: the coarse pairs.
        image_patches, point_patches: node -> pixels / points.
        cfg: ``fine_topk``, ``fine_min_score``.

    Returns:
        FineMatches (duplicates removed), best score first, ties by (pixel, point).
    """
    f = np.asarray(img_fine)
    if f.ndim == 4 and f.shape[0] == 1:
        f = f[0]
    if f.ndim != 3 or f.shape[1:] != image_patches.fine_shape:
        raise InputShapeError(
            f"img_fine must be (Df, {image_patches.fine_shape[0]}, "
            f"{image_patches.fine_shape[1]}), got {np.shape(img_fine)}"
        )
    df = f.shape[0]
    p = _check2("pcd_fine", pcd_fine, df)
    n0 = len(p)
    if point_patches.node_indices.size and point_patches.node_indices.max() > n0:
        raise InputShapeError("point_patches index more points than pcd_fine has")
    img_flat = np.ascontiguousarray(f.reshape(df, -1).T, dtype=np.float32)  # (Hs*Ws, Df)
    pcd_pad = np.concatenate([np.asarray(p, np.float32), np.zeros((1, df), np.float32)])  # row n0 = padding
    level_of = image_patches.node_level()
    pix_out, pt_out, sc_out = [], [], []
    for level, pix_index in enumerate(image_patches.pixel_index):  # one batched matmul per level
        sel = np.flatnonzero(level_of[coarse.img_nodes] == level)
        if len(sel) == 0:
            continue
        local = coarse.img_nodes[sel] - image_patches.node_level_offset[level]
        pix = pix_index[local]  # (C, P_l)
        pts = point_patches.node_indices[coarse.pcd_nodes[sel]]  # (C, P)
        chunk = max(1, _FINE_CHUNK_ELEMENTS // max(1, pix.shape[1] * (pts.shape[1] + df)))
        for start in range(0, len(sel), chunk):  # chunks of pairs bound memory; not a loop per patch
            px, pt = pix[start : start + chunk], pts[start : start + chunk]
            sim = _batched_similarity(img_flat[px], pcd_pad[pt])  # (c, P_l, P) cosines
            sim += 1.0
            sim *= 0.5
            sim += np.where(pt < n0, np.float32(0), np.float32(-np.inf))[:, None, :]  # mask padding
            c, i, j = _mutual_topk_entries(sim, cfg.fine_topk)
            score = sim[c, i, j]
            ok = score > cfg.fine_min_score
            c, i, j = c[ok], i[ok], j[ok]
            pix_out.append(px[c, i])
            pt_out.append(pt[c, j])
            sc_out.append(score[ok].astype(np.float64))
    if not pix_out:
        e = np.zeros(0, np.int64)
        return FineMatches(np.zeros((0, 2)), e, np.zeros(0), e)
    pix_all, pt_all, sc_all = np.concatenate(pix_out), np.concatenate(pt_out), np.concatenate(sc_out)
    best_first = np.argsort(-sc_all, kind="stable")
    pix_all, pt_all, sc_all = pix_all[best_first], pt_all[best_first], sc_all[best_first]
    key = pix_all.astype(np.int64) * (n0 + 1) + pt_all
    _, first = np.unique(key, return_index=True)  # a duplicate keeps its best score
    pix_all, pt_all, sc_all = pix_all[first], pt_all[first], sc_all[first]
    order = np.lexsort((pt_all, pix_all, -sc_all))
    pix_all, pt_all, sc_all = pix_all[order], pt_all[order], sc_all[order]
    return FineMatches(image_patches.pixel_uv(pix_all), pt_all.astype(np.int64), sc_all, pix_all.astype(np.int64))
