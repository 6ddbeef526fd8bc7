"""Calibrate the colour pose's acceptance rule (``MatchingConfig.color_min_inliers``) and measure it.

    python bench/calibrate_color_pose.py --val kitchen-val=datasets/real/metadata/val_kitchen.pkl:1 \\
        --val kitchen-train=datasets/real/metadata/train.pkl:5 --test tum=datasets/real/metadata/val.pkl:3 \\
        --records bench/results/color_pose_calibration.json
    python bench/calibrate_color_pose.py --from-records bench/results/color_pose_calibration.json
    python bench/calibrate_color_pose.py --val ... --set color_width_px=640    # other MatchingConfig settings
    # depth_pose and color_pose together (rgbd_color_agreement_m): one process per subset, records merged
    python bench/calibrate_color_pose.py --with-depth --val kitchen-val=datasets/real/metadata/val_kitchen.pkl:1 \\
        --mismatch-from tum=datasets/real/metadata/val.pkl:9 --records D1.json     # and kitchen-train=train.pkl:5
    python bench/calibrate_color_pose.py --from-records bench/results/rgbd_color_calibration.json
    # a coloured cloud in an unknown frame (register(..., search=True)): every cloud under the any protocol's seeded
    # rigid transform, the up axis known
    python bench/calibrate_color_pose.py --search --val kitchen-val=datasets/real/metadata/val_kitchen.pkl:2 \\
        --test tum=datasets/real/metadata/val.pkl:9 --records bench/results/color_pose_search_calibration.json

Every pair of each ``NAME=METADATA:EVERY`` subset (clouds coloured by ``m23d data colors``) is registered with
``Registrar.register(..., cloud_colors=..., color_pose=True)`` (the bundled model unless ``--model``), once as
stored and once *mismatched*: the image against the cloud of a pair of another room (:func:`room`), drawn from all
the subsets given (seeded), for which any pose is wrong. A record keeps the colour pose's PnP inliers and matches,
whether a pose was found, its RMSE against the ground truth (inf when mismatched) and the seconds.

With ``--search`` every cloud (matched or mismatched) is first moved by the ``any`` protocol's seeded rigid transform
(:class:`m23d_infer.protocols.EvalProtocol`, the cloud's pair naming the draw) and registered with ``search=True`` and
the up axis of the cloud's own pair (what a gravity-aligned map gives).

With ``--with-depth`` each pair is registered with ``depth_pose`` and ``color_pose`` together, and the limit on the
two poses' RMSE to each other (``rgbd_color_agreement_m``) is chosen the same way (``AGREEMENT_GRID``). In
``bench/results/rgbd_color_calibration.json`` (the RGB-D pose with its coloured ICP) the TUM records come from
``--test tum=datasets/real/metadata/val.pkl:3 --no-test-mismatched`` (beside a one-pair ``--val`` subset, dropped
when the records were merged; in the kitchen-val records, made before ``color_min_inliers`` became 110,
``color_ok`` was recomputed from their inliers); in ``rgbd_color_calibration_geometric.json`` (before the coloured
ICP) they were registered as a val subset of their own without mismatched pairs and relabelled ``test``.

The rule accepts a pose with at least ``color_min_inliers`` inliers. On the *val* records the chosen threshold is, of
those at which at most ``--max-false-success`` (2 %) of the mismatched pairs and at most ``--max-wrong`` (5 %) of
the accepted poses are wrong, the one that accepts the most right poses (mean accepted RR over the subsets; then the
lowest). The table gives, per subset, RR (right, RMSE < 0.1 m, accepted or not), accepted RR, accepted (wrong) and
mismatched accepted, on val and on *test* under the chosen threshold.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.calibrate_depth_pose import summarise as depth_summarise  # noqa: E402
from bench.calibrate_depth_pose import table as depth_table  # noqa: E402
from bench.prescreen import Subset  # noqa: E402
from m23d_infer.io.json_values import json_safe  # noqa: E402
from m23d_infer.metrics import MetricConfig  # noqa: E402

RMSE_THRESHOLD = MetricConfig.rmse_threshold
DEFAULT_MAX_FALSE_SUCCESS = 0.02
DEFAULT_MAX_WRONG = 0.05
#: Thresholds tried.
INLIER_GRID = tuple(range(0, 201, 5))
#: Scene-name suffix of a held-out part of another scene's room (``m23d data real``: 7scenes-redkitchen-tail).
SAME_ROOM_SUFFIX = "-tail"


def room(scene: str) -> str:
    """The room a scene shows: its name without ``SAME_ROOM_SUFFIX`` (a tail is the same kitchen, not a mismatch)."""
    return scene[: -len(SAME_ROOM_SUFFIX)] if scene.endswith(SAME_ROOM_SUFFIX) else scene


def _scene(path: str) -> str:
    return path.replace("\\", "/").split("/")[0]


def is_mismatch(record: dict) -> bool:
    """A mismatched record whose image and cloud show different rooms (records of the same room are left out)."""
    return record["kind"] == "mismatched" and room(_scene(record["image_file"])) != room(_scene(record["cloud_file"]))


def _parse_set(items: Sequence[str]) -> dict:
    out = {}
    for item in items:
        key, _, value = item.partition("=")
        out[key] = float(value) if "." in value else int(value)
    return out


def collect(
    subsets: Sequence[tuple[str, Subset]],
    model=None,
    settings=None,
    progress: bool = True,
    with_depth: bool = False,
    pool: Sequence[Subset] = (),
    test_mismatched: bool = True,
    search: bool = False,
) -> list[dict]:
    """Records of every (role, subset): each pair as stored, then mismatched against another room's cloud (from the
    subsets and ``pool``, whose own pairs are not registered). ``with_depth``: ``depth_pose`` and ``color_pose``
    together; the records add the two poses' agreement and whether each alone was accepted. ``test_mismatched``
    False: the test subsets get no mismatched pairs (half the time). ``search``: the clouds in an unknown frame (the
    module docstring)."""
    from m23d_infer.dataset import load_pair, metadata_root, read_metadata, subsample
    from m23d_infer.evaluate import protocol_key
    from m23d_infer.metrics import rmse
    from m23d_infer.progress import progress_bar
    from m23d_infer.protocols import EvalProtocol
    from m23d_infer.registrar import Registrar

    moved = EvalProtocol("any", search=True, up_known=True) if search else EvalProtocol()

    registrar = Registrar(model, num_threads=1)
    if settings:
        registrar.config = registrar.config.with_matching(**settings)
    loaded = []
    for role, sub in [*subsets, *(("pool", s) for s in pool)]:
        entries = subsample(read_metadata(sub.metadata), sub.every)
        loaded.append((role, sub, [load_pair(e, metadata_root(sub.metadata)) for e in entries]))
    rng = np.random.default_rng(0)
    jobs = []
    for k, (role, sub, pairs) in enumerate(loaded):
        if role == "pool":
            continue
        for p in pairs:
            jobs.append((role, sub.name, p, p))
        for p in pairs if role != "test" or test_mismatched else ():
            others = [q for _, _, qs in loaded for q in qs if room(q.scene_name) != room(p.scene_name)]
            if others:
                jobs.append((role, sub.name, p, others[int(rng.integers(len(others)))]))
    out = []
    with progress_bar(total=len(jobs), desc="colour pose", unit="pair", enabled=progress) as bar:
        for role, name, img, cloud in jobs:
            t = time.perf_counter()
            depth = {"depth": img.depth, "depth_pose": True} if with_depth else {}
            pp = moved.apply(cloud.cloud, cloud.T_cam_from_cloud, protocol_key(cloud))
            reg = registrar.register(
                img.image,
                pp.cloud,
                img.K,
                cloud_colors=cloud.cloud_colors,
                color_pose=True,
                **depth,
                **pp.register_kwargs(),
            )
            seconds = time.perf_counter() - t
            matched = img is cloud
            err = rmse(pp.cloud, reg.T_cam_from_cloud, pp.T_gt) if matched and reg.pose_found else np.inf
            out.append(
                {
                    "role": role,
                    "subset": name,
                    "kind": "pair" if matched else "mismatched",
                    "image_file": img.image_file,
                    "cloud_file": cloud.cloud_file,
                    "found": bool(reg.pose_found),
                    "inliers": int(reg.color_inliers or 0),
                    "matches": int(reg.color_matches or 0),
                    "source": reg.pose_source,
                    "rmse": float(err),
                    "seconds": seconds,
                    **(_depth_fields(reg, registrar.config.matching) if with_depth else {}),
                }
            )
            bar.update(1)
    return out


def _depth_fields(reg, m) -> dict:
    """With ``--with-depth``: the agreement (m) and each pose's own verdict under the model's rules."""
    return {
        "agreement": float("inf") if reg.pose_agreement_m is None else float(reg.pose_agreement_m),
        "depth_ok": bool(
            reg.pose_found
            and (reg.depth_fitness or 0.0) >= m.depth_min_fitness
            and (reg.depth_stability or 0.0) >= m.depth_min_stability
        ),
        "color_ok": bool((reg.color_inliers or 0) >= m.color_min_inliers),
    }


#: Agreement thresholds tried (m), with ``--with-depth``.
AGREEMENT_GRID = tuple(float(x) for x in np.round(np.arange(0.01, 0.2001, 0.01), 2))


def agreement_summary(records: Sequence[dict], limit: float) -> dict:
    """:func:`summarise` for the RGB-D pose accepted when both poses are and they agree within ``limit`` m."""
    as_inliers = [{**r, "inliers": int(r["depth_ok"] and r["color_ok"] and r["agreement"] < limit)} for r in records]
    return summarise(as_inliers, 1)


def choose_agreement(
    records: Sequence[dict], max_false_success: float = DEFAULT_MAX_FALSE_SUCCESS, max_wrong: float = DEFAULT_MAX_WRONG
) -> tuple[float, bool]:
    """(limit, True): of ``AGREEMENT_GRID``'s limits within both bounds, the one with the highest mean accepted RR
    over the subsets (then the tightest); (the grid's first, False) when none is."""
    return _choose(records, AGREEMENT_GRID, agreement_summary, max_false_success, max_wrong, AGREEMENT_GRID[0])


def _choose(records, grid, summary, max_false_success, max_wrong, fallback):
    """The first value of ``grid`` with the highest mean accepted RR over the subsets among those whose
    ``summary(records, value)`` keeps mismatched accepted and wrong accepted within the bounds -> (value, True);
    (fallback, False) when none does."""
    subsets = list(dict.fromkeys(r["subset"] for r in records))
    best = None
    for value in grid:
        s = summary(records, value)
        if s["mismatched_accepted"] > max_false_success * max(s["mismatched"], 1):
            continue
        if s["accepted_wrong"] > max_wrong * max(s["accepted"], 1):
            continue
        rr = float(np.mean([summary([r for r in records if r["subset"] == n], value)["accepted_rr"] for n in subsets]))
        if best is None or rr > best[0]:
            best = (rr, value)
    return (best[1], True) if best is not None else (fallback, False)


def accepts(record: dict, min_inliers: int) -> bool:
    """The threshold accepts the record's pose."""
    return bool(record["found"] and record["inliers"] >= min_inliers)


def summarise(records: Sequence[dict], min_inliers: int) -> dict:
    """One subset's figures at a threshold (:func:`bench.calibrate_depth_pose.summarise`'s, mismatched pairs of
    the same room left out)."""
    return depth_summarise(records, min_inliers, accepts, is_mismatch)


def choose_threshold(
    records: Sequence[dict], max_false_success: float = DEFAULT_MAX_FALSE_SUCCESS, max_wrong: float = DEFAULT_MAX_WRONG
) -> tuple[int, bool]:
    """(threshold, True): of ``INLIER_GRID``'s thresholds within both bounds over ``records``, the one with the
    highest mean accepted RR over the subsets (then the lowest); (the grid's last, False) when none is."""
    return _choose(records, INLIER_GRID, summarise, max_false_success, max_wrong, INLIER_GRID[-1])


def table(records: Sequence[dict], min_inliers: int) -> str:
    """The per-subset table (val, then test) at a threshold."""
    return depth_table(records, min_inliers, summarise)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--model", default=None, help="m23d ONNX model (default: the bundled one)")
    ap.add_argument("--val", action="append", default=[], metavar="NAME=METADATA:EVERY")
    ap.add_argument("--test", action="append", default=[], metavar="NAME=METADATA:EVERY")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a MatchingConfig setting")
    ap.add_argument(
        "--mismatch-from",
        action="append",
        default=[],
        metavar="NAME=METADATA:EVERY",
        help="clouds for mismatched pairs only (their own pairs are not registered)",
    )
    ap.add_argument("--no-test-mismatched", action="store_true", help="no mismatched pairs for the test subsets")
    ap.add_argument(
        "--with-depth",
        action="store_true",
        help="depth_pose and color_pose together: calibrate rgbd_color_agreement_m instead",
    )
    ap.add_argument("--search", action="store_true", help="every cloud in an unknown frame, register(search=True)")
    ap.add_argument("--records", default=None, help="write the records (and the result) here as JSON")
    ap.add_argument("--from-records", default=None, help="analyse these records instead of registering")
    ap.add_argument("--max-false-success", type=float, default=DEFAULT_MAX_FALSE_SUCCESS)
    ap.add_argument("--max-wrong", type=float, default=DEFAULT_MAX_WRONG)
    args = ap.parse_args(argv)
    settings = _parse_set(args.set)
    if args.from_records:
        records = []
        for path in args.from_records.split(","):
            saved = json.loads(Path(path).read_text())
            # JSON has no infinity: a pair without a pose (or a mismatched one) was written with rmse null
            records += [{**r, "rmse": float("inf") if r["rmse"] is None else r["rmse"]} for r in saved["records"]]
            settings = saved.get("settings", {})
        with_depth = bool(records) and "agreement" in records[0]
    else:
        if not args.val:
            ap.error("give at least one --val subset (or --from-records)")
        subsets = [("val", Subset.parse(v)) for v in args.val] + [("test", Subset.parse(v)) for v in args.test]
        pool = [Subset.parse(v) for v in args.mismatch_from]
        records = collect(
            subsets,
            args.model,
            settings,
            with_depth=args.with_depth,
            pool=pool,
            test_mismatched=not args.no_test_mismatched,
            search=args.search,
        )
        with_depth = args.with_depth
    val = [r for r in records if r["role"] == "val"]
    if with_depth:
        limit, met = choose_agreement(val, args.max_false_success, args.max_wrong)
        verdict = "the best limit within both bounds on val" if met else "NO limit meets both bounds on val"
        print(f"rgbd_color_agreement_m = {limit:g} ({verdict})")
        print(depth_table(records, limit, agreement_summary))
        if args.records and not args.from_records:
            _write(args, {"rgbd_color_agreement_m": limit, "met": met}, settings, records)
        return 0
    th, met = choose_threshold(val, args.max_false_success, args.max_wrong)
    verdict = "the best threshold within both bounds on val" if met else "NO threshold meets both bounds on val"
    print(f"color_min_inliers = {th} ({verdict}); settings {settings or 'the defaults'}")
    print(table(records, th))
    if args.records and not args.from_records:
        _write(args, {"color_min_inliers": th, "met": met, "search": args.search}, settings, records)
    return 0


def _write(args, chosen: dict, settings: dict, records: list[dict]) -> None:
    """The records file: the choice, the bounds it was made under, the settings and every record."""
    result = {**chosen, "max_false_success": args.max_false_success, "max_wrong": args.max_wrong}
    result.update(settings=settings, records=records)
    Path(args.records).write_text(json.dumps(json_safe(result), indent=1) + "\n")


if __name__ == "__main__":
    sys.exit(main())
