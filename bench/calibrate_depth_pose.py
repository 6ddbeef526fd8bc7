"""Calibrate the RGB-D acceptance rule (``MatchingConfig.depth_min_fitness``, ``depth_min_stability``) and
measure it.

    python bench/calibrate_depth_pose.py \\
        --val synth=datasets/synth-v1w/metadata/val.pkl:10 --val kitchen=datasets/real/metadata/val_kitchen.pkl:1 \\
        --test synth=datasets/synth-v1w/metadata/test.pkl:10 --test tum=datasets/real/metadata/val.pkl:3 \\
        --records bench/results/depth_pose_records.json
    python bench/calibrate_depth_pose.py --from-records bench/results/depth_pose_records.json   # re-analyse only

Every pair of each ``NAME=METADATA:EVERY`` subset is registered with ``Registrar.register(..., depth=...,
depth_pose=True)`` (the bundled model unless ``--model``), once as stored and once *mismatched* (the image and
depth of one pair against the cloud of a pair from another scene of the same split, as in
``bench/calibrate_acceptance.py``). Each record keeps the ICP fitness and the matched surface's stability, whether a
pose was found, its RMSE against the ground truth (inf for mismatched pairs: any pose is wrong) and the seconds.

The rule accepts a pose when its fitness and its stability reach their thresholds. On the *val* records the chosen
rule is, among those at which at most ``--max-false-success`` (2 %) of the mismatched pairs and at most
``--max-wrong`` (5 %) of the accepted real poses are wrong, the one that accepts the most right poses (mean of the
subsets' accepted RR; then the loosest). The table gives RR (a pair counts when its pose is right, RMSE < 0.1 m,
whether accepted or not), accepted RR (right and accepted), accepted, wrong accepted and mismatched accepted per
subset, on val and on *test* under the chosen rule. The logic is plain functions over record dicts
(tests/test_depth_pose.py).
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

from bench.calibrate_acceptance import mismatch_partners  # noqa: E402
from bench.prescreen import Subset  # noqa: E402
from m23d_infer.io.json_values import json_safe  # noqa: E402
from m23d_infer.metrics import MetricConfig  # noqa: E402
from m23d_infer.tables import markdown_table  # noqa: E402

RMSE_THRESHOLD = MetricConfig.rmse_threshold
DEFAULT_MAX_FALSE_SUCCESS = 0.02
DEFAULT_MAX_WRONG = 0.05
#: Thresholds tried: fitness, and stability (0 and a log grid).
FITNESS_GRID = tuple(float(x) for x in np.round(np.arange(0.0, 1.0001, 0.05), 2))
STABILITY_GRID = (0.0,) + tuple(float(x) for x in np.round(np.geomspace(0.002, 0.2, 21), 4))


def collect(subset: Subset, role: str, model=None, progress: bool = True) -> list[dict]:
    """Records of one subset: every pair as stored, then mismatched (one per pair)."""
    from m23d_infer.dataset import load_pair, metadata_root, read_metadata, subsample
    from m23d_infer.metrics import rmse
    from m23d_infer.progress import progress_bar
    from m23d_infer.registrar import Registrar

    registrar = Registrar(model, num_threads=1)  # None: the bundled model
    entries = subsample(read_metadata(subset.metadata), subset.every)
    root = metadata_root(subset.metadata)
    pairs = [load_pair(e, root) for e in entries]
    jobs = [(i, i) for i in range(len(pairs))]
    if len({p.scene_name for p in pairs}) > 1:
        jobs += mismatch_partners([p.scene_name for p in pairs])
    out = []
    with progress_bar(total=len(jobs), desc=f"{role} {subset.name}", unit="pair", enabled=progress) as bar:
        for i, j in jobs:
            img, cloud = pairs[i], pairs[j]
            t = time.perf_counter()
            reg = registrar.register(img.image, cloud.cloud, img.K, depth=img.depth, depth_pose=True)
            seconds = time.perf_counter() - t
            matched = i == j
            err = (
                rmse(cloud.cloud, reg.T_cam_from_cloud, img.T_cam_from_cloud) if matched and reg.pose_found else np.inf
            )
            out.append(
                {
                    "role": role,
                    "subset": subset.name,
                    "kind": "pair" if matched else "mismatched",
                    "scene": img.scene_name,
                    "image_file": img.image_file,
                    "cloud_file": cloud.cloud_file,
                    "found": bool(reg.pose_found),
                    "fitness": float(reg.depth_fitness or 0.0),
                    "stability": float(reg.depth_stability or 0.0),
                    "source": reg.pose_source,
                    "rmse": float(err),
                    "seconds": seconds,
                }
            )
            bar.update(1)
    return out


def accepts(record: dict, rule: tuple[float, float]) -> bool:
    """The rule (min fitness, min stability) accepts the record's pose."""
    return bool(record["found"] and record["fitness"] >= rule[0] and record.get("stability", 0.0) >= rule[1])


def _is_mismatched(record: dict) -> bool:
    return record["kind"] == "mismatched"


def summarise(records: Sequence[dict], rule, accepts_record=accepts, is_mismatched=_is_mismatched) -> dict:
    """One subset's figures under a rule (here min fitness, min stability): pairs, RR (right, accepted or not),
    accepted RR, accepted, wrong accepted, mismatched pairs and how many of them were accepted (fractions of the
    pairs; counts). ``accepts_record(record, rule)`` and ``is_mismatched(record)`` let the colour pose's calibration
    use the same figures."""
    real = [r for r in records if r["kind"] == "pair"]
    mism = [r for r in records if is_mismatched(r)]
    right = np.array([r["rmse"] < RMSE_THRESHOLD for r in real], bool)
    acc = np.array([accepts_record(r, rule) for r in real], bool)
    acc_m = sum(1 for r in mism if accepts_record(r, rule))
    n = max(len(real), 1)
    return {
        "pairs": len(real),
        "rr": float(right.sum() / n),
        "accepted_rr": float((right & acc).sum() / n),
        "accepted": int(acc.sum()),
        "accepted_wrong": int((acc & ~right).sum()),
        "mismatched": len(mism),
        "mismatched_accepted": int(acc_m),
        "median_seconds": float(np.median([r["seconds"] for r in real])) if real else 0.0,
    }


def choose_rule(
    records: Sequence[dict],
    max_false_success: float = DEFAULT_MAX_FALSE_SUCCESS,
    max_wrong: float = DEFAULT_MAX_WRONG,
    stability_grid: Sequence[float] = STABILITY_GRID,
) -> tuple[tuple[float, float], bool]:
    """((min fitness, min stability), True): of the grid's rules that keep mismatched pairs accepted <= the
    false-success bound and wrong poses <= ``max_wrong`` of those accepted (both over all ``records``), the one
    with the highest mean accepted RR over the subsets (then the loosest); ((1, 1), False) when none does."""
    subsets = list(dict.fromkeys(r["subset"] for r in records))
    best = None
    for rule in ((f, st) for f in FITNESS_GRID for st in stability_grid):
        s = summarise(records, rule)
        fs = s["mismatched_accepted"] / max(s["mismatched"], 1)
        wrong = s["accepted_wrong"] / max(s["accepted"], 1)
        if fs > max_false_success or wrong > max_wrong:
            continue
        rr = float(np.mean([summarise([r for r in records if r["subset"] == n], rule)["accepted_rr"] for n in subsets]))
        key = (rr, -rule[0], -rule[1])
        if best is None or key > best[0]:
            best = (key, rule)
    return (best[1], True) if best is not None else ((1.0, 1.0), False)


def table(records: Sequence[dict], rule, summarise_records=None) -> str:
    """The per-subset table (val, then test) under ``rule``; ``summarise_records(records, rule)`` gives each row's
    figures (default :func:`summarise`; the colour pose's calibration passes its own)."""
    summarise_records = summarise_records or summarise
    rows = []
    for role in ("val", "test"):
        for name in dict.fromkeys(r["subset"] for r in records if r["role"] == role):
            s = summarise_records([r for r in records if r["role"] == role and r["subset"] == name], rule)
            rows.append(
                [
                    role,
                    name,
                    str(s["pairs"]),
                    f"{100 * s['rr']:.1f}",
                    f"{100 * s['accepted_rr']:.1f}",
                    f"{s['accepted']} ({s['accepted_wrong']})",
                    f"{s['mismatched_accepted']} of {s['mismatched']}",
                    f"{s['median_seconds']:.2f}",
                ]
            )
    head = ["role", "subset", "pairs", "RR %", "accepted RR %", "accepted (wrong)", "mismatched accepted", "s / pair"]
    return markdown_table(head, rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--model", default=None, help="m23d ONNX model (default: the bundled one)")
    ap.add_argument("--val", action="append", default=[], metavar="NAME=METADATA:EVERY")
    ap.add_argument("--test", action="append", default=[], metavar="NAME=METADATA:EVERY")
    ap.add_argument("--records", default=None, help="write the records (and the result) here as JSON")
    ap.add_argument("--from-records", default=None, help="analyse these records instead of registering")
    ap.add_argument("--max-false-success", type=float, default=DEFAULT_MAX_FALSE_SUCCESS)
    ap.add_argument("--max-wrong", type=float, default=DEFAULT_MAX_WRONG)
    args = ap.parse_args(argv)
    if args.from_records:
        records = json.loads(Path(args.from_records).read_text())["records"]
    else:
        if not args.val:
            ap.error("give at least one --val subset (or --from-records)")
        records = []
        for role, items in (("val", args.val), ("test", args.test)):
            for item in items:
                records += collect(Subset.parse(item), role, args.model)
    val = [r for r in records if r["role"] == "val"]
    rule, met = choose_rule(val, args.max_false_success, args.max_wrong)
    print(
        f"depth_min_fitness = {rule[0]:g}, depth_min_stability = {rule[1]:g} "
        f"({'the best of the rules within both bounds on val' if met else 'NO rule meets both bounds on val'})"
    )
    alone, _ = choose_rule(val, args.max_false_success, args.max_wrong, stability_grid=(0.0,))
    for name, r in (("the best rule on fitness alone", alone), ("chosen", rule)):
        print(f"\n{name}: fitness >= {r[0]:g}, stability >= {r[1]:g}")
        print(table(records, r))
    if args.records and not args.from_records:
        result = {"rule": list(rule), "met": met, "records": records}
        Path(args.records).write_text(json.dumps(json_safe(result), indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
