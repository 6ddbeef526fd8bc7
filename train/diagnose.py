"""Where does a checkpoint's matching fail: coarse, fine, or the fine descriptors' locality?

    python -m m23d.train.diagnose runs/lite-srlm/last.pt --data datasets/synth-v1/metadata --split val --pairs 20

Runs the matcher (PyTorch, eval mode, no augmentation) on ``pairs`` pairs spread over the split and
reports, with the runtime's own coarse/fine matching (``m23d_infer.postprocess.matching``) and the
training ground truth (``m23d.train.gt``):

* coarse precision: matched node pairs that truly overlap (GT overlap > 0); top-1 hit: image nodes
  whose best point node (by descriptor) is a true one, against the chance of a random valid node;
* fine IR (3-D error < ``MetricConfig.inlier_threshold``) of the fine matches inside the truly
  overlapping matched node pairs, and inside the GT node pairs (min overlap > the coarse positive
  overlap: an oracle coarse level), against a random pixel-point pick inside the same oracle pairs;
* fine locality: for sampled GT pixel-point pairs, the best-scoring pixel within +-``window`` fine
  pixels of the true one is right (< 5 cm) how often, against a random valid pixel of that window,
  for all points and split into planar points and points with 3-D structure (surface variation of
  the stage-0 neighbours > ``structure``); how much the cosine varies inside the window (max - min
  of the mean profile) and where that profile peaks; how often the best pixel lies on the window's
  outer ring (a descriptor that only varies smoothly puts it there);
* descriptor spread: mean cosine between random image pixels, random points, GT pairs and random pairs.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch

from m23d.train.report_cli import run_report
from m23d_infer.metrics import MetricConfig, inlier_ratio
from m23d_infer.postprocess.matching import CoarseMatches, coarse_match, fine_match

__all__ = ["diagnose", "main", "surface_variation", "format_report"]


def _fine_ir(sample, fine, threshold: float) -> float:
    """The published IR (``m23d_infer.metrics.inlier_ratio``) of fine matches; NaN without matches."""
    if len(fine) == 0:
        return float("nan")
    points = sample.pyramid.points[0][fine.point_indices]
    return inlier_ratio(fine.pixels, points, sample.depth, sample.K, sample.T_cam_from_cloud, threshold)


def _subset(c: CoarseMatches, keep: np.ndarray) -> CoarseMatches:
    return dataclasses.replace(
        c, img_nodes=c.img_nodes[keep], pcd_nodes=c.pcd_nodes[keep], scores=c.scores[keep], distances=c.distances[keep]
    )


def _random_pick_ir(sample, pairs: CoarseMatches, rng: np.random.Generator, threshold: float, n: int = 2000) -> float:
    """IR of random (pixel, point) picks inside the given node pairs (the chance level of fine matching)."""
    if len(pairs) == 0:
        return float("nan")
    ip, pp = sample.image_patches, sample.point_patches
    offsets = np.asarray(ip.node_level_offset)
    geom = sample.img_geom
    hits = []
    for k in rng.integers(0, len(pairs), n):
        node = int(pairs.img_nodes[k])
        level = int(np.searchsorted(offsets, node, side="right") - 1)
        pixels = np.asarray(ip.pixel_index[level])[node - offsets[level]]
        pts = np.asarray(pp.node_indices)[pairs.pcd_nodes[k]][np.asarray(pp.node_masks)[pairs.pcd_nodes[k]]]
        if len(pts) == 0:
            continue
        px, pt = int(rng.choice(pixels)), int(rng.choice(pts))
        err = np.linalg.norm(geom.points.numpy()[px] - sample.pcd_geom.points_cam.numpy()[pt])
        hits.append(bool(geom.valid[px]) and err < threshold)
    return float(np.mean(hits)) if hits else float("nan")


def surface_variation(points: torch.Tensor, neighbors: torch.Tensor) -> torch.Tensor:
    """(M,) lambda_min / (lambda_0 + lambda_1 + lambda_2) of each neighbour set (0 = planar, 1/3 = isotropic).

    Args:
        points: (N, 3) stage-0 points (m).
        neighbors: (M, K) neighbour indices into ``points``, padded with N (rows of the KPConv lists of
            ``PointPyramid``: pass only the rows of the points you need).
    """
    n = points.shape[0]
    padded = torch.cat([points, torch.zeros(1, 3, dtype=points.dtype)])
    valid = (neighbors < n).to(points.dtype)[..., None]  # (N, K, 1)
    count = valid.sum(1).clamp(min=1)
    nb = padded[neighbors]
    mean = (nb * valid).sum(1) / count
    centred = (nb - mean[:, None]) * valid
    cov = centred.transpose(1, 2) @ centred / count[..., None]
    eig = torch.linalg.eigvalsh(cov.double()).clamp(min=0)  # ascending
    return (eig[:, 0] / eig.sum(1).clamp(min=1e-12)).to(points.dtype)


def _locality(
    sample,
    img_fine: torch.Tensor,
    pcd_fine: torch.Tensor,
    window: int,
    threshold: float,
    rng: np.random.Generator,
    n: int = 500,
    structure: float = 0.05,
) -> dict:
    d, h, w = img_fine.shape[1:]
    feats = img_fine.reshape(d, -1).t()
    px, pt = sample.fine_gt.pixels, sample.fine_gt.points
    y0, x0 = px // w, px % w
    inner = (y0 >= window) & (y0 < h - window) & (x0 >= window) & (x0 < w - window)
    idx = np.flatnonzero(inner.numpy())
    if len(idx) == 0:
        return {}
    idx = torch.from_numpy(rng.permutation(idx)[:n])
    px, pt, y0, x0 = px[idx], pt[idx], y0[idx], x0[idx]
    dy, dx = torch.meshgrid(torch.arange(-window, window + 1), torch.arange(-window, window + 1), indexing="ij")
    cand = (y0[:, None] + dy.reshape(-1)) * w + (x0[:, None] + dx.reshape(-1))  # (G, (2w+1)^2)
    cos = (feats[cand] * pcd_fine[pt][:, None, :]).sum(-1)
    profile = (cos - cos.mean(1, keepdim=True)).mean(0)
    valid = sample.img_geom.valid[cand]
    err = torch.linalg.norm(sample.img_geom.points[cand] - sample.pcd_geom.points_cam[pt][:, None], dim=-1)
    good = (err < threshold) & valid
    best = cos.masked_fill(~valid, -1e9).argmax(1)
    hit = good[torch.arange(len(pt)), best].float()
    chance = good.float().sum(1) / valid.float().sum(1).clamp(min=1)
    side = 2 * window + 1
    on_border = ((dy.abs() == window) | (dx.abs() == window)).reshape(-1)  # the window's outer ring
    peak = int(profile.argmax())
    out = {
        "local_top1": float(hit.mean()),
        "local_chance": float(chance.mean()),
        "window_cos_range": float(profile.max() - profile.min()),
        # a descriptor that only varies smoothly (a gradient over the window) puts its best pixel on the ring
        "local_best_on_border": float(on_border[best].float().mean()),
        "local_border_chance": float(((valid & on_border).float().sum(1) / valid.float().sum(1).clamp(min=1)).mean()),
        "profile_peak_dy": float(peak // side - window),
        "profile_peak_dx": float(peak % side - window),
    }
    # planar points (a flat neighbourhood) against points with 3-D structure (edges, corners, objects)
    structured = surface_variation(sample.points[0], sample.neighbors[0][pt]) > structure
    out["structured_fraction"] = float(structured.float().mean())
    for name, sel in (("planar", ~structured), ("structured", structured)):
        if sel.any():
            out[f"local_top1_{name}"] = float(hit[sel].mean())
            out[f"local_chance_{name}"] = float(chance[sel].mean())
    return out


@torch.no_grad()
def diagnose(
    checkpoint: str | Path, metadata: str | Path, pairs: int = 20, window: int = 5, seed: int = 0, progress: bool = True
) -> dict:
    """The diagnostics of the module docstring, averaged over ``pairs`` pairs of ``metadata``.

    Args:
        checkpoint: a training checkpoint (``m23d.models.save_checkpoint``; its train config is used
            for the GT radii when present, else the defaults resolved for its matcher config).
        metadata: a split's metadata pickle.
        pairs: number of pairs, evenly spread over the split.
        window: half-size (fine pixels) of the locality window.
    """
    from m23d.models import load_checkpoint
    from m23d.train.config import TrainConfig
    from m23d.train.dataset import PairDataset

    ck = load_checkpoint(checkpoint)
    cfg, matcher = ck.config, ck.matcher.eval()
    tcfg = TrainConfig.of_checkpoint(ck)
    ds = PairDataset(metadata, cfg, tcfg, neighbor_limits=ck.neighbor_limits, augment=False, max_pairs=pairs)
    thr = MetricConfig().inlier_threshold
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    rows = []
    for i in range(len(ds)):
        s = ds.load(i)
        ic, imf, pc, pf = matcher(s.image, *s.points, *s.neighbors, *s.subsampling, *s.upsampling)
        g = s.coarse_gt
        truth = set(zip(g.img_nodes.tolist(), g.pcd_nodes.tolist()))
        img_valid = s.img_node_valid
        pcd_valid = np.asarray(s.point_patches.node_valid, bool)
        c = coarse_match(ic.numpy(), pc.numpy(), img_valid, pcd_valid, cfg.matching)
        true_pair = np.array([(a, b) in truth for a, b in zip(c.img_nodes.tolist(), c.pcd_nodes.tolist())], bool)
        row = {"coarse_precision": float(true_pair.mean()) if len(c) else float("nan")}
        # top-1: best point node per image node that has a true partner
        sim = ic.numpy() @ pc.numpy().T
        sim[:, ~pcd_valid] = -np.inf
        has_truth = np.zeros(len(ic), bool)
        has_truth[g.img_nodes.numpy()] = True
        rows_ok = np.flatnonzero(has_truth & img_valid)
        if len(rows_ok):
            best = sim[rows_ok].argmax(1)
            row["coarse_top1"] = float(np.mean([(int(r), int(b)) in truth for r, b in zip(rows_ok, best)]))
            per_row = np.bincount(g.img_nodes.numpy(), minlength=len(ic))[rows_ok]
            row["coarse_top1_chance"] = float(np.mean(per_row / max(int(pcd_valid.sum()), 1)))
        mats = [imf.numpy()[0], pf.numpy()]
        if true_pair.any():
            row["fine_ir_in_true_matches"] = _fine_ir(
                s, fine_match(*mats, _subset(c, true_pair), s.image_patches, s.point_patches, cfg.matching), thr
            )
        overlap = torch.minimum(g.img_overlaps, g.pcd_overlaps).numpy()
        sel = overlap > tcfg.coarse_positive_overlap
        if sel.any():
            oracle = CoarseMatches(
                g.img_nodes.numpy()[sel],
                g.pcd_nodes.numpy()[sel],
                overlap[sel].astype(np.float64),
                1.0 - overlap[sel].astype(np.float64),
            )
            row["fine_ir_in_oracle"] = _fine_ir(
                s, fine_match(*mats, oracle, s.image_patches, s.point_patches, cfg.matching), thr
            )
            row["fine_ir_random_pick"] = _random_pick_ir(s, oracle, rng, thr)
        row.update(_locality(s, imf, pf, window, thr, rng))
        d = imf.shape[1]
        feats = imf.reshape(d, -1).t()
        a, b = torch.randint(0, len(feats), (2, 2000))
        p, q = torch.randint(0, len(pf), (2, 2000))
        row["cos_img_img"] = float((feats[a] * feats[b]).sum(1).mean())
        row["cos_pcd_pcd"] = float((pf[p] * pf[q]).sum(1).mean())
        if len(s.fine_gt):
            gp, gq = s.fine_gt.pixels, s.fine_gt.points
            row["cos_gt_pairs"] = float((feats[gp] * pf[gq]).sum(1).mean())
            row["cos_random_pairs"] = float((feats[gp] * pf[gq[torch.randperm(len(gq))]]).sum(1).mean())
        rows.append(row)
        if progress:
            print(f"[diagnose] {i + 1}/{len(ds)}", file=sys.stderr, flush=True)
    keys = sorted({k for r in rows for k in r})
    mean = {k: float(np.nanmean([r.get(k, np.nan) for r in rows])) for k in keys}
    return {
        "checkpoint": str(checkpoint),
        "metadata": str(metadata),
        "pairs": len(rows),
        "window": window,
        "mean": mean,
        "per_pair": rows,
    }


def format_report(report: dict) -> str:
    m = report["mean"]
    pct = lambda k: f"{100 * m[k]:.1f} %" if k in m else "-"  # noqa: E731
    num = lambda k: f"{m[k]:.3f}" if k in m else "-"  # noqa: E731
    return "\n".join(
        [
            f"{report['checkpoint']} on {report['pairs']} pairs of {report['metadata']}",
            f"coarse: precision {pct('coarse_precision')}, top-1 hit {pct('coarse_top1')} "
            f"(chance {pct('coarse_top1_chance')})",
            f"fine IR: in true coarse matches {pct('fine_ir_in_true_matches')}, "
            f"in GT node pairs {pct('fine_ir_in_oracle')} (random pick {pct('fine_ir_random_pick')})",
            f"fine locality (+-{report['window']} px): best pixel right {pct('local_top1')} (random pixel "
            f"{pct('local_chance')}); cosine range in the window {num('window_cos_range')}",
            f"  planar points: {pct('local_top1_planar')} (random {pct('local_chance_planar')}); points with 3-D "
            f"structure ({pct('structured_fraction')} of them): {pct('local_top1_structured')} (random "
            f"{pct('local_chance_structured')})",
            f"  best pixel on the window's outer ring {pct('local_best_on_border')} "
            f"(random {pct('local_border_chance')}); mean-profile peak at "
            f"(dy, dx) = ({num('profile_peak_dy')}, {num('profile_peak_dx')}) px",
            f"mean cosine: image-image {num('cos_img_img')}, point-point {num('cos_pcd_pcd')}, GT pairs "
            f"{num('cos_gt_pairs')}, random pairs {num('cos_random_pairs')}",
        ]
    )


def main(argv=None) -> int:
    """The command line of the module docstring; a user error (bad checkpoint, bad data, ``--pairs 0``)
    prints one ``error:`` line and returns 2."""
    from m23d.train.dataset import find_split

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("--data", required=True, help="metadata folder (or a .pkl)")
    p.add_argument("--split", default="val")
    p.add_argument("--pairs", type=int, default=20)
    p.add_argument("--window", type=int, default=5)
    p.add_argument("--out", default=None, help="also write the JSON report here")
    args = p.parse_args(argv)
    data = Path(args.data)
    metadata = data if data.suffix == ".pkl" else find_split(data, args.split)
    if metadata is None:
        p.error(f"no {args.split} split in {data}")
    return run_report(lambda: diagnose(args.checkpoint, metadata, args.pairs, args.window), format_report, args.out)


if __name__ == "__main__":
    raise SystemExit(main())
