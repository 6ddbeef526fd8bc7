"""Where do real pairs differ from synthetic ones? Three measurements on a split's pairs.

    python bench/real_gap.py align --metadata datasets/real/metadata/val.pkl --every 17
    python bench/real_gap.py own-depth --metadata datasets/real/metadata/val.pkl --every 15 [--frame camera]
    python bench/real_gap.py thickness --metadata datasets/synth-v1w/metadata/val.pkl --every 15 --sigmas 0,0.01,0.02
    python bench/real_gap.py thickness --metadata datasets/real/metadata/val_kitchen.pkl --every 2 --sigmas 0 --thin 48
    python bench/real_gap.py pose-fit --metadata datasets/real/metadata/val.pkl --every 3 --record color.json
    python bench/real_gap.py color-icp --metadata datasets/real/metadata/val_kitchen.pkl --every 1 --record rgbd.json \
        --setting 0.02,0.04,0.968 --setting 0.02,0.04,0.99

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
- ``pose-fit``: which pose the data fit better, the ground truth or the one an ``m23d eval --out`` record
  (``--record``, same metadata and ``--every``) found: the image's own depth (the ``align`` distance under each)
  and, where the cloud has colours, the photo (:func:`photo_ncc`: the photo against the coloured cloud rendered
  under each), per pair, summarised for the accepted right, the accepted wrong and the rejected pairs. A colour
  pose never sees the depth, so the depth is an independent judge of it; the photo is not (the pose was fitted
  to it), but the ground truth should fit it best where the ground truth is right.
- ``color-icp``: the coloured ICP (:func:`m23d_infer.postprocess.color_icp.refine_with_colors`) run again from each
  pose of an ``m23d eval --depth-pose --out`` record made *without* the clouds' colours, once per ``--setting
  VOXEL,DISTANCE,GEOMETRIC_WEIGHT``: how many accepted and rejected poses are right before and after, how many turn
  right or wrong, and the median RMSE (m). The verdict is the geometric ICP's, so the accepted set does not change.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from m23d.bench.eval_realdata import random_transform
from m23d.data.prepare import backproject_image
from m23d_infer import Registrar
from m23d_infer.dataset import load_pair
from m23d_infer.evaluate import checked_entries, evaluate
from m23d_infer.metrics import MetricConfig, pair_metrics
from m23d_infer.preprocess.pyramid import voxel_downsample
from m23d_infer.prior import from_frame, to_frame
from m23d_infer.tables import text_table

#: ``align`` measures every k-th cloud point in the view (against every depth pixel).
ALIGN_CLOUD_STEP = 10
#: ``pose-fit`` renders the coloured cloud this many pixels wide (the colour pose's refinement width).
PHOTO_FIT_WIDTH = 320
#: RMSE (m) under which a pose is right (the published RR threshold).
RIGHT_M = MetricConfig.rmse_threshold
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


def alignment_cm(pair, T_cam_from_cloud: np.ndarray | None = None) -> float:
    """Median distance (cm) from the stored cloud's points in the view (under ``T_cam_from_cloud``, by default
    the ground truth) to the own depth."""
    T = pair.T_cam_from_cloud if T_cam_from_cloud is None else T_cam_from_cloud
    cam = to_frame(np.asarray(T, np.float64), pair.cloud)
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


def photo_ncc(pair, poses: list[np.ndarray], width: int = PHOTO_FIT_WIDTH) -> list[float]:
    """Per pose (camera-from-cloud 4x4) the normalised cross-correlation of the gradient magnitudes of the photo
    and of the pair's coloured cloud rendered under it (:func:`m23d_infer.preprocess.render.render_cloud`,
    ``width`` px wide), over the pixels the rendering covers (eroded by one pixel, so the splats' edges do not
    count). The cloud's colours, spacing and the photo's gradients are computed once for all the poses."""
    import cv2

    from m23d_infer.postprocess.color_pose import _resize, working_size
    from m23d_infer.preprocess.image import scale_intrinsics
    from m23d_infer.preprocess.render import point_spacing, render_cloud

    known = pair.cloud_colors[:, 3] > 0
    points, colors = pair.cloud[known], pair.cloud_colors[known, :3]
    spacing = point_spacing(points)
    hw = working_size(pair.image.shape[:2], width)
    K = scale_intrinsics(pair.K, hw[1] / pair.image.shape[1], hw[0] / pair.image.shape[0])

    def gradient(rgb):
        grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        return np.hypot(cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1)).astype(np.float64)

    photo = gradient(_resize(pair.image, hw))
    out = []
    for T in poses:
        view = render_cloud(points, colors, T, K, hw, spacing)
        shown = cv2.erode((view.point_index >= 0).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        a, b = photo[shown], gradient(view.rgb)[shown]
        a, b = a - a.mean(), b - b.mean()
        out.append(float((a * b).sum() / (np.sqrt((a * a).sum() * (b * b).sum()) + 1e-12)))
    return out


def pose_fit(metadata: str, every: int, limit: int | None, record: str, out: str | None = None) -> int:
    """The ``pose-fit`` measurement (module docstring); prints the table, returns 0."""
    import json

    rows_out, groups = [], {"accepted right": [], "accepted wrong": [], "rejected": []}
    for pair, rec, T_est in _recorded_poses(metadata, every, limit, record):
        row = {"image_file": pair.image_file, "rmse": rec["rmse"]}
        row["group"] = (
            "rejected" if not rec["registrar_success"] else "accepted right" if rec["registered"] else "accepted wrong"
        )
        row["depth_gt_cm"], row["depth_est_cm"] = alignment_cm(pair), alignment_cm(pair, T_est)
        if pair.cloud_colors is not None:
            row["photo_gt"], row["photo_est"] = photo_ncc(pair, [pair.T_cam_from_cloud, T_est])
        groups[row["group"]].append(row)
        rows_out.append(row)
    rows = []
    for name, v in groups.items():
        if not v:
            continue
        col = {key: np.asarray([r.get(key, np.nan) for r in v]) for key in v[0] if key.startswith(("depth", "photo"))}
        cells = [name, str(len(v))]
        cells += [f"{np.median(col['depth_gt_cm']):.2f} / {np.median(col['depth_est_cm']):.2f}"]
        cells += [f"{100 * np.mean(col['depth_est_cm'] < col['depth_gt_cm']):.0f}"]
        if "photo_gt" in col:
            cells += [f"{np.median(col['photo_gt']):.3f} / {np.median(col['photo_est']):.3f}"]
            cells += [f"{100 * np.mean(col['photo_est'] > col['photo_gt']):.0f}"]
        rows.append(cells)
    head = ["pairs", "n", "depth to cloud (cm), GT / estimate", "estimate fits the depth better %"]
    if len(rows[0]) > 4:
        head += ["photo gradient NCC, GT / estimate", "estimate fits the photo better %"]
    print(text_table(head, rows))
    print(f"\n{metadata} --every {every}, poses from {record}; medians over the pairs")
    if out:
        Path(out).write_text(json.dumps({"metadata": metadata, "every": every, "record": record, "pairs": rows_out}))
    return 0


def _recorded_poses(metadata: str, every: int, limit: int | None, record: str):
    """(pair, its record, its (4, 4) T_est) for every pair of the split whose record holds a finite pose, in the
    split's order, which must be the record's (the same --every and --limit)."""
    import json

    pairs_rec = json.loads(Path(record).read_text())["pairs"]
    for k, pair in enumerate(_pairs(metadata, every, limit)):
        rec = pairs_rec[k]
        if (rec["image_file"], rec["cloud_file"]) != (pair.image_file, pair.cloud_file):
            raise SystemExit(f"{record}: pair {k} is {rec['image_file']}, not {pair.image_file}: same --every?")
        T_est = np.asarray(rec.get("T_est") or np.full((4, 4), np.nan), np.float64)
        if np.isfinite(T_est).all():
            yield pair, rec, T_est


def color_icp(metadata: str, every: int, limit: int | None, record: str, settings: list[str]) -> int:
    """The ``color-icp`` measurement (module docstring); prints the table, returns 0."""
    from m23d_infer.config import PatchConfig
    from m23d_infer.metrics import rmse
    from m23d_infer.postprocess.color_icp import refine_with_colors
    from m23d_infer.postprocess.depth_pose import depth_pixels, depth_points

    parsed = [tuple(float(x) for x in s.split(",")) for s in settings]
    if any(len(s) != 3 for s in parsed):
        raise SystemExit("--setting is VOXEL,DISTANCE,GEOMETRIC_WEIGHT, e.g. 0.02,0.04,0.968")
    max_depth = PatchConfig().max_depth
    runs: list[tuple[bool, float, list[float]]] = []  # (accepted, RMSE before, RMSE after per setting)
    for pair, rec, T_est in _recorded_poses(metadata, every, limit, record):
        if pair.cloud_colors is None:
            raise SystemExit(f"{pair.cloud_file} has no colours: run `m23d data colors ROOT --split SPLIT`")
        v, u = depth_pixels(pair.depth, max_depth)
        cam = depth_points(pair.depth, pair.K, max_depth)
        known = pair.cloud_colors[:, 3] > 0
        after = []
        for voxel, distance, weight in parsed:
            ref = refine_with_colors(
                T_est, cam, pair.image[v, u], pair.cloud[known], pair.cloud_colors[known, :3], voxel, distance, weight
            )
            after.append(rmse(pair.cloud, ref.T_cam_from_cloud, pair.T_cam_from_cloud))
        runs.append((bool(rec["registrar_success"]), float(rec["rmse"]), after))
    rows = []
    for i, setting in enumerate(settings):
        for name, accepted in (("accepted", True), ("rejected", False)):
            sel = [r for r in runs if r[0] == accepted]
            if not sel:
                continue
            before = np.array([r[1] for r in sel]) < RIGHT_M
            now = np.array([r[2][i] for r in sel]) < RIGHT_M
            rmse_before = np.median([r[1] for r in sel])
            rmse_after = np.median([r[2][i] for r in sel])
            rows.append(
                [
                    setting,
                    name,
                    str(len(sel)),
                    f"{before.sum()} -> {now.sum()}",
                    str((~before & now).sum()),
                    str((before & ~now).sum()),
                    f"{rmse_before:.3f} -> {rmse_after:.3f}",
                ]
            )
    head = ["voxel, distance, weight", "poses", "n", "right", "turned right", "turned wrong", "median RMSE (m)"]
    print(text_table(head, rows))
    print(f"\n{metadata} --every {every}, poses from {record}")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("what", choices=("align", "own-depth", "thickness", "pose-fit", "color-icp"))
    p.add_argument("--metadata", required=True)
    p.add_argument("--every", type=int, default=15)
    p.add_argument("--limit", type=int, default=None)
    p.add_argument("--model", default=None, help="ONNX model (default: the bundled one)")
    p.add_argument("--sigmas", default="0,0.01,0.02", help="thickness: noise sigmas (m), comma-separated")
    p.add_argument("--thin", type=int, default=0, metavar="K", help="thickness: then thin with K neighbours (0: no)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0, help="own-depth: the random rigid transforms")
    p.add_argument("--frame", choices=OWN_FRAMES, default="random", help="own-depth: the frame of the cloud")
    p.add_argument("--record", default=None, help="pose-fit, color-icp: an `m23d eval --out` record of the same pairs")
    p.add_argument("--setting", action="append", default=[], help="color-icp: VOXEL,DISTANCE,GEOMETRIC_WEIGHT")
    p.add_argument("--out", default=None, help="pose-fit: write the per-pair figures (JSON) here")
    args = p.parse_args(argv)
    if args.what == "pose-fit":
        if not args.record:
            p.error("pose-fit needs --record (an `m23d eval ... --out` file with per-pair poses)")
        return pose_fit(args.metadata, args.every, args.limit, args.record, args.out)
    if args.what == "color-icp":
        if not args.record or not args.setting:
            p.error("color-icp needs --record (an `m23d eval --depth-pose --out` file) and at least one --setting")
        return color_icp(args.metadata, args.every, args.limit, args.record, args.setting)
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
