"""Where do real pairs differ from synthetic ones? Three measurements on a split's pairs.

    python bench/real_gap.py align --metadata datasets/real/metadata/val.pkl --every 17
    python bench/real_gap.py own-depth --metadata datasets/real/metadata/val.pkl --every 15 [--frame camera]
    python bench/real_gap.py thickness --metadata datasets/synth-v1w/metadata/val.pkl --every 15 --sigmas 0,0.01,0.02
    python bench/real_gap.py thickness --metadata datasets/real/metadata/val_kitchen.pkl --every 2 --sigmas 0 --thin 48

- ``align``: how far the stored cloud, moved into the camera by its ground truth, lies from the surface that the
  image's own depth shows: the median distance (cm) from its points in the view to the back-projected depth. A
  cloud fused from several depth frames is as thick as their noise and their pose errors.
- ``own-depth``: each pair registered twice, with its stored cloud (as ``m23d eval``) and with the image's own depth
  back-projected (voxelised at the model's voxel; ``--frame``: moved by a random rigid transform as in
  ``bench/eval_realdata.py`` (default), in the stored cloud's frame, or in the camera's own): IR / RR / accepted of
  both. The same image, a cloud that is only its visible surface.
- ``thickness``: ``m23d eval`` of the pairs with Gaussian noise of each sigma (m) added to every cloud point before
  registration (the ground truth is unchanged): how much surface thickness alone costs. ``--thin K`` then
  voxelises the cloud at ``THIN_VOXEL_M`` and projects every point onto the plane of its K nearest neighbours
  (:func:`thin`): how much of it a thinner surface gets back (sigma 0 with a real split: a real fragment thinned).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from scipy.spatial import cKDTree

from m23d.bench.eval_realdata import random_transform
from m23d.data.prepare import backproject_image
from m23d_infer import Registrar
from m23d_infer.dataset import load_pair
from m23d_infer.evaluate import checked_entries, evaluate
from m23d_infer.metrics import pair_metrics
from m23d_infer.preprocess.pyramid import voxel_downsample
from m23d_infer.prior import from_frame, to_frame
from m23d_infer.tables import text_table

#: ``align`` measures every k-th cloud point in the view (against every depth pixel).
ALIGN_CLOUD_STEP = 10
#: ``--thin`` voxelises at this size (m) first, so the neighbourhoods cost the same whatever the cloud's density.
THIN_VOXEL_M = 0.02


def _pairs(metadata: str, every: int, limit: int | None):
    entries, root = checked_entries(metadata, None, every, limit, None)
    cache: dict = {}
    for e in entries:
        yield load_pair(e, root, cache)


def own_surface(pair) -> np.ndarray:
    """(M, 3) the pair's depth back-projected into its camera frame (m)."""
    return backproject_image(np.nan_to_num(pair.depth, nan=0.0), pair.K, np.inf)


def alignment_cm(pair) -> float:
    """Median distance (cm) from the stored cloud's points in the view (under the ground truth) to the own depth."""
    cam = to_frame(np.asarray(pair.T_cam_from_cloud, np.float64), pair.cloud)
    cam = cam[cam[:, 2] > 0.1]
    uv = cam @ np.asarray(pair.K, np.float64).T
    uv = uv[:, :2] / uv[:, 2:]
    h, w = pair.depth.shape
    cam = cam[(uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)]
    distances, _ = cKDTree(own_surface(pair)).query(cam[::ALIGN_CLOUD_STEP])
    return 100.0 * float(np.median(distances))


def thin(cloud: np.ndarray, k: int) -> np.ndarray:
    """(N, 3) every point projected onto the least-squares plane of its ``k`` nearest neighbours (itself included)."""
    c = np.asarray(cloud, np.float64)
    _, idx = cKDTree(c).query(c, min(k, len(c)))
    nb = c[idx]
    centre = nb.mean(axis=1)
    d = nb - centre[:, None]
    normal = np.linalg.eigh(np.einsum("nki,nkj->nij", d, d))[1][:, :, 0]  # the smallest eigenvalue's vector
    return c - np.einsum("ni,ni->n", c - centre, normal)[:, None] * normal


class _Thickened:
    """A registrar that adds Gaussian noise (sigma m) to every cloud point first, seeded by the cloud, and then
    (``thin_k`` > 0) thins it (:func:`thin` after voxelising at ``THIN_VOXEL_M``)."""

    def __init__(self, registrar: Registrar, sigma: float, thin_k: int = 0) -> None:
        self.registrar, self.sigma, self.thin_k, self.info = registrar, sigma, thin_k, registrar.info

    def register(self, image, cloud, K, **kwargs):
        c = np.asarray(cloud, np.float64)
        rng = np.random.default_rng(np.frombuffer(np.ascontiguousarray(c[:64]).tobytes(), np.uint32))
        c = c + rng.normal(0.0, self.sigma, c.shape)
        if self.thin_k:
            c = thin(voxel_downsample(c, THIN_VOXEL_M), self.thin_k)
        return self.registrar.register(image, c.astype(np.float32), K, **kwargs)


#: ``own-depth --frame``: the frames the own-depth cloud can be given in (:func:`own_depth_case`).
OWN_FRAMES = ("random", "stored", "camera")


def own_depth_case(surface: np.ndarray, pair, frame: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(cloud (M, 3) float32, its T_cam_from_cloud (4, 4)) of an own-depth surface (camera frame, m) given in
    ``frame``: ``random`` moved by a random rigid transform (30 degrees, 0.5 m, as ``bench/eval_realdata.py``),
    ``stored`` in the pair's stored cloud frame (its ground truth kept), ``camera`` in the camera frame itself."""
    if frame == "random":
        T_gt = np.linalg.inv(random_transform(rng, 30.0, 0.5))
    elif frame == "stored":
        T_gt = np.asarray(pair.T_cam_from_cloud, np.float64)
    elif frame == "camera":
        T_gt = np.eye(4)
    else:
        raise ValueError(f"frame must be one of {OWN_FRAMES}, got {frame!r}")
    return from_frame(T_gt, surface).astype(np.float32), T_gt


def _metrics(reg, T_gt, cloud, pair):
    T = reg.T_cam_from_cloud if reg.pose_found else None
    return pair_metrics(reg.pixels, reg.points, T, T_gt, cloud, np.nan_to_num(pair.depth, nan=0.0), pair.K)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("what", choices=("align", "own-depth", "thickness"))
    p.add_argument("--metadata", required=True)
    p.add_argument("--every", type=int, default=15)
    p.add_argument("--limit", type=int, default=None)
    p.add_argument("--model", default=None, help="ONNX model (default: the bundled one)")
    p.add_argument("--sigmas", default="0,0.01,0.02", help="thickness: noise sigmas (m), comma-separated")
    p.add_argument("--thin", type=int, default=0, metavar="K", help="thickness: then thin with K neighbours (0: no)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0, help="own-depth: the random rigid transforms")
    p.add_argument("--frame", choices=OWN_FRAMES, default="random", help="own-depth: the frame of the cloud")
    args = p.parse_args(argv)
    if args.what == "align":
        cm = [alignment_cm(pair) for pair in _pairs(args.metadata, args.every, args.limit)]
        print(
            f"{len(cm)} pairs: stored cloud to own depth, median {np.median(cm):.1f} cm (per-pair medians "
            f"{np.percentile(cm, 10):.1f}-{np.percentile(cm, 90):.1f} cm, 10th-90th percentile)"
        )
        return 0
    registrar = Registrar(args.model, num_threads=args.threads)
    if args.what == "thickness":
        rows = []
        for sigma in (float(s) for s in args.sigmas.split(",")):
            thickened = _Thickened(registrar, sigma, args.thin)
            m = evaluate(args.metadata, thickened, every=args.every, limit=args.limit).mean
            rows.append([f"{100 * sigma:g}", *(f"{100 * v:.1f}" for v in (m.ir, m.fmr, m.rr))])
        print(text_table(["noise sigma (cm)", "IR %", "FMR %", "RR %"], rows))
        return 0
    rng = np.random.default_rng(args.seed)
    stored, own = [], []
    for pair in _pairs(args.metadata, args.every, args.limit):
        reg = registrar.register(pair.image, pair.cloud, pair.K)
        stored.append((_metrics(reg, pair.T_cam_from_cloud, pair.cloud, pair), reg.success))
        surface = voxel_downsample(own_surface(pair), registrar.config.points.voxel_size)
        cloud, T_gt = own_depth_case(surface, pair, args.frame, rng)
        reg = registrar.register(pair.image, cloud, pair.K)
        own.append((_metrics(reg, T_gt, cloud, pair), reg.success))
    rows = [
        [
            name,
            *(f"{100 * np.mean([getattr(m, k) for m, _ in res]):.1f}" for k in ("inlier_ratio", "registered")),
            str(sum(ok for _, ok in res)),
        ]
        for name, res in (("stored cloud", stored), ("own depth", own))
    ]
    print(text_table(["cloud", "IR %", "RR %", "accepted"], rows))
    print(f"\n{len(stored)} pairs of {args.metadata} (every {args.every}th; per pair, not per scene)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
