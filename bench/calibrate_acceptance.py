"""Calibrate the acceptance rule behind ``Registration.success``.

    python bench/calibrate_acceptance.py --model M.onnx --val data/synth-v1/metadata/val.pkl \\
        --test data/synth-v1/metadata/test.pkl --records records.json [--write-model calibrated.onnx]
    python bench/calibrate_acceptance.py --from-records records.json          # re-analyse, no registration

What it does:

1. Runs the registrar over every pair of each split with the acceptance rule switched off
   (a pose counts as found whenever PnP succeeded), once on the real pairs and once on
   *mismatched* pairs: the image of one pair with the cloud of a pair from another scene
   (``--mismatched-per-pair``, default 1). Per pair it records the rule's features --
   ``num_inliers``, ``inlier_ratio`` (inliers / correspondences), ``coverage`` (fraction of the
   ``coverage_grid`` x ``coverage_grid`` image cells holding an inlier, as ``Registrar`` computes
   it) -- and, for real pairs, the RMSE of the pose against the ground truth
   (``m23d_infer.metrics.rmse``; inf without a pose).
2. Evaluates every rule of a grid (min_inliers x min_inlier_ratio x min_inlier_coverage) on
   the *val* records: RR (a pair counts when the rule accepts it and RMSE < 0.1 m; averaged
   per scene, then across scenes, as published), RR loss against no rule, the false-success
   rate on mismatched pairs (every accepted mismatched pair is a false success), and the
   fraction of wrong real poses (RMSE >= 0.1 m) that the rule accepts.
3. Picks the rule that keeps false success on mismatched pairs <= ``--max-false-success``
   (2 %) and loses <= ``--max-rr-loss`` (2 points) of RR, with the fewest wrong real poses
   accepted (then the highest RR, then the fewest mismatched successes, then the loosest
   thresholds). When no rule meets both, the false-success bound still holds (a false success
   misleads a user; a lost registration is only reported as failed): the rule with the highest RR
   among those within it (then the fewest wrong poses accepted), its RR loss reported; only when
   no rule keeps false success within the bound, the one with the lowest. Prints the table, and
   measures the chosen rule on *test*.
4. ``--write-model OUT`` writes a copy of the model whose metadata config carries the chosen
   thresholds (``MatchingConfig.min_inliers``, ``min_inlier_ratio``, ``min_inlier_coverage``), so
   ``Registrar(OUT)`` applies the rule. ``--write-checkpoint CKPT`` stores the rule in the
   checkpoint the model was exported from (its provenance's ``acceptance_rule``, with how it was
   calibrated), so that ``m23d export CKPT`` gives a model with this rule again.

The logic (mismatch pairing, rule evaluation, selection) is plain functions over record dicts,
tested in tests/test_calibrate_acceptance.py on synthetic records.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from m23d_infer.metrics import MetricConfig  # noqa: E402

#: RMSE (m) below which a pose is right (the published RR threshold).
RMSE_THRESHOLD = MetricConfig.rmse_threshold
DEFAULT_MAX_FALSE_SUCCESS = 0.02
DEFAULT_MAX_RR_LOSS = 0.02
#: Grid of candidate thresholds (observed feature values are added to the inlier grid).
INLIER_GRID = (0, 4, 6, 8, 10, 12, 15, 20, 25, 30, 40, 50, 60, 80, 100, 150, 200, 300)
RATIO_GRID = (0.0, 0.02, 0.05, 0.08, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5)


@dataclass(frozen=True)
class Rule:
    """An acceptance rule, as ``Registrar._accept`` applies it (all three must hold)."""

    min_inliers: int = 0
    min_inlier_ratio: float = 0.0
    min_inlier_coverage: float = 0.0

    def label(self) -> str:
        return f"inl>={self.min_inliers} ratio>={self.min_inlier_ratio:g} cov>={self.min_inlier_coverage:.3g}"


# --------------------------------------------------------------------------- running the registrar
def mismatch_partners(scenes: Sequence[str], per_pair: int = 1, seed: int = 0) -> list[tuple[int, int]]:
    """(image index, cloud index) pairs whose cloud comes from another scene (seeded, deterministic).

    Raises:
        ValueError: fewer than two scenes (no mismatched pair can be made).
    """
    scenes = list(scenes)
    names = sorted(set(scenes))
    if len(names) < 2:
        raise ValueError("mismatched pairs need at least two scenes in the split")
    by_scene = {s: [i for i, x in enumerate(scenes) if x == s] for s in names}
    rng = np.random.default_rng(seed)
    out = []
    for i, s in enumerate(scenes):
        others = [j for t in names if t != s for j in by_scene[t]]
        for j in rng.choice(len(others), size=min(per_pair, len(others)), replace=False):
            out.append((i, others[int(j)]))
    return out


def open_registrar(model, seed: int = 0, num_threads: int | None = None):
    """A Registrar whose acceptance rule is off: success == PnP found a pose (the rule is applied offline)."""
    from m23d_infer.registrar import Registrar

    class _NoRule(Registrar):
        def _accept(self, pnp_success, reason, inliers, coverage=None):
            return bool(pnp_success), reason

    return _NoRule(model, seed=seed, num_threads=num_threads)


def _record(
    reg,
    split: str,
    kind: str,
    scene: str,
    cloud_scene: str,
    image_file: str,
    cloud_file: str,
    rmse: float,
    error: str = "",
) -> dict:
    n = 0 if reg is None else int(reg.num_correspondences)
    k = 0 if reg is None else int(reg.num_inliers)
    return {
        "split": split,
        "kind": kind,
        "scene": scene,
        "cloud_scene": cloud_scene,
        "image_file": image_file,
        "cloud_file": cloud_file,
        "pose_found": bool(reg is not None and reg.success),
        "num_correspondences": n,
        "num_inliers": k,
        "inlier_ratio": k / n if n else 0.0,
        "coverage": 0.0 if reg is None else float(reg.inlier_coverage),
        "rmse": float(rmse),
        "reason": error or ("" if reg is None else str(reg.reason)),
    }


def collect(
    entries: Sequence[dict],
    root,
    registrar,
    split: str,
    mismatched_per_pair: int = 1,
    use_depth: bool = False,
    load: Callable | None = None,
    log: Callable[[str], None] = print,
    seed: int = 0,
) -> list[dict]:
    """Register the real and mismatched pairs of one split; one record per registration."""
    from m23d_infer.errors import M23DError
    from m23d_infer.metrics import rmse as rmse_fn

    if load is None:
        from m23d_infer.dataset import load_pair as load
    cache: dict = {}

    def register(image, cloud, K, depth):
        try:
            return registrar.register(image, cloud, K, depth=depth if use_depth else None), ""
        except M23DError as exc:
            return None, f"{type(exc).__name__}: {exc}"

    records = []
    for i, e in enumerate(entries):  # one pair in memory at a time
        p = load(e, root, cache)
        reg, err = register(p.image, p.cloud, p.K, p.depth)
        T = None if reg is None or not reg.success else reg.T_cam_from_cloud
        r = rmse_fn(p.cloud, T, p.T_cam_from_cloud) if T is not None else math.inf
        records.append(_record(reg, split, "matched", p.scene_name, p.scene_name, p.image_file, p.cloud_file, r, err))
        if (i + 1) % 20 == 0 or i + 1 == len(entries):
            log(f"  {split}: {i + 1}/{len(entries)} real pairs")
    if mismatched_per_pair > 0:
        partners = mismatch_partners([e["scene_name"] for e in entries], mismatched_per_pair, seed)
        for n, (i, j) in enumerate(partners):
            a, b = load(entries[i], root, cache), load(entries[j], root, cache)
            reg, err = register(a.image, b.cloud, a.K, a.depth)
            records.append(
                _record(reg, split, "mismatched", a.scene_name, b.scene_name, a.image_file, b.cloud_file, math.inf, err)
            )
            if (n + 1) % 20 == 0 or n + 1 == len(partners):
                log(f"  {split}: {n + 1}/{len(partners)} mismatched pairs")
    return records


# --------------------------------------------------------------------------- evaluating rules
class Features:
    """The records' rule features as arrays (built once, evaluated for many rules)."""

    def __init__(self, records: Sequence[dict]):
        self.records = list(records)
        r = self.records
        self.real = np.array([x["kind"] == "matched" for x in r], bool)
        self.found = np.array([x["pose_found"] for x in r], bool)
        self.inliers = np.array([x["num_inliers"] for x in r], np.int64)
        self.ratio = np.array([x["inlier_ratio"] for x in r], np.float64)
        self.coverage = np.array([x["coverage"] for x in r], np.float64)
        self.right = np.array([x["kind"] == "matched" and x["rmse"] < RMSE_THRESHOLD for x in r], bool)
        self.scenes = np.array([x["scene"] for x in r], dtype=object)

    def accepts(self, rule: Rule) -> np.ndarray:
        return (
            self.found
            & (self.inliers >= rule.min_inliers)
            & (self.ratio >= rule.min_inlier_ratio)
            & (self.coverage >= rule.min_inlier_coverage)
        )


def accepts(records: Sequence[dict], rule: Rule) -> np.ndarray:
    """(R,) bool: a pose was found and the rule accepts it (same comparisons as Registrar._accept)."""
    return Features(records).accepts(rule)


def _scene_mean(scenes: np.ndarray, values: np.ndarray) -> float:
    if len(values) == 0:
        return float("nan")
    return float(np.mean([values[scenes == n].mean() for n in sorted(set(scenes.tolist()))]))


def evaluate_rule(records: Sequence[dict] | Features, rule: Rule | None) -> dict:
    """RR with/without the rule, RR loss, false-success rates (see the module docstring). rule=None: no rule."""
    f = records if isinstance(records, Features) else Features(records)
    rule = rule or Rule()
    acc = f.accepts(rule)
    real, mism = f.real, ~f.real
    scenes = f.scenes[real]
    rr = _scene_mean(scenes, (acc & f.right)[real].astype(float))
    rr_base = _scene_mean(scenes, (f.found & f.right)[real].astype(float))
    wrong = real & ~f.right
    acc_real = acc & real
    return {
        "rule": asdict(rule),
        "label": rule.label(),
        "pairs": int(real.sum()),
        "mismatched_pairs": int(mism.sum()),
        "rr": rr,
        "rr_base": rr_base,
        "rr_loss": rr_base - rr,
        "false_success_mismatched": float(acc[mism].mean()) if mism.any() else float("nan"),
        "false_success_wrong_poses": float((acc & wrong).sum() / wrong.sum()) if wrong.any() else 0.0,
        "wrong_among_successes": float((acc & wrong).sum() / acc_real.sum()) if acc_real.any() else 0.0,
        "success_rate": float(acc[real].mean()) if real.any() else float("nan"),
    }


def candidate_rules(records: Sequence[dict], coverage_grid: int = 4) -> list[Rule]:
    """The grid: inlier counts (fixed grid + observed mismatched values + 1), ratios, every coverage k/grid^2."""
    observed = {int(r["num_inliers"]) + 1 for r in records if r["kind"] == "mismatched" and r["pose_found"]}
    inliers = sorted(set(INLIER_GRID) | {v for v in observed if v <= max(INLIER_GRID)})
    cells = coverage_grid * coverage_grid
    coverages = sorted({k / cells for k in range(0, cells + 1)})
    return [Rule(i, r, c) for i in inliers for r in RATIO_GRID for c in coverages]


def _strictness(row: dict) -> tuple:
    """A row's rule as (min_inliers, min_inlier_ratio, min_inlier_coverage): ties go to the loosest rule."""
    rule = Rule(**row["rule"])
    return (rule.min_inliers, rule.min_inlier_ratio, rule.min_inlier_coverage)


def choose_rule(
    records: Sequence[dict],
    max_false_success: float = DEFAULT_MAX_FALSE_SUCCESS,
    max_rr_loss: float = DEFAULT_MAX_RR_LOSS,
    rules: Iterable[Rule] | None = None,
    coverage_grid: int = 4,
) -> tuple[dict, list[dict], bool]:
    """Pick the rule (see the module docstring). Returns (chosen row, all rows ranked, feasible?).

    Without a feasible rule, the chosen row is the one with the highest RR among those within the
    false-success bound (then the fewest wrong poses accepted), or, if none is, the one with the lowest
    mismatched false-success rate; feasible is False.
    """
    feats = Features(records)
    rows = [evaluate_rule(feats, r) for r in (rules if rules is not None else candidate_rules(records, coverage_grid))]
    if not rows:
        raise ValueError("no candidate rules")
    tol = 1e-12

    def fs(row):
        v = row["false_success_mismatched"]
        return 0.0 if math.isnan(v) else v

    feasible = [r for r in rows if fs(r) <= max_false_success + tol and r["rr_loss"] <= max_rr_loss + tol]

    def key(row):
        return (row["false_success_wrong_poses"], -row["rr"], fs(row), _strictness(row))

    if feasible:
        ok = {id(r) for r in feasible}
        ranked = sorted(feasible, key=key) + sorted([r for r in rows if id(r) not in ok], key=key)
        return ranked[0], ranked, True
    safe = [r for r in rows if fs(r) <= max_false_success + tol]
    if safe:
        best = min(safe, key=lambda r: (-r["rr"], r["false_success_wrong_poses"], fs(r), _strictness(r)))
    else:
        best = min(rows, key=lambda r: (fs(r), r["rr_loss"], _strictness(r)))
    return best, sorted(rows, key=key), False


def format_table(rows: Sequence[dict], title: str = "") -> str:
    head = (
        f"{'rule':<40} {'RR %':>6} {'RR base':>7} {'loss':>6} {'FS mism %':>9} {'FS wrong %':>10} {'wrong/succ %':>12}"
    )
    lines = ([title] if title else []) + [head, "-" * len(head)]
    for r in rows:

        def pct(v):
            return "   n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:6.1f}"

        lines.append(
            f"{r['label']:<40} {pct(r['rr'])} {pct(r['rr_base']):>7} {pct(r['rr_loss'])} "
            f"{pct(r['false_success_mismatched']):>9} {pct(r['false_success_wrong_poses']):>10} "
            f"{pct(r['wrong_among_successes']):>12}"
        )
    return "\n".join(lines)


def write_model(src, dst, rule: Rule) -> Path:
    """Copy an m23d ONNX model with the rule's thresholds in its metadata config (and provenance)."""
    from m23d.export.metadata import copy_with_matching

    return copy_with_matching(src, dst, asdict(rule))


def check_checkpoint_matches(ckpt, model) -> None:
    """Refuse (ConfigError) a checkpoint that does not describe ``model``'s network: the configs apart from
    the matching settings, and the neighbour limits, must be the same."""
    import dataclasses

    from m23d.models.checkpoint import load_checkpoint
    from m23d_infer.config import MatchingConfig
    from m23d_infer.errors import ConfigError
    from m23d_infer.graph import read_model_info

    info, c = read_model_info(model), load_checkpoint(ckpt)
    a, b = (dataclasses.replace(x, matching=MatchingConfig()) for x in (info.config, c.config))
    if a != b or tuple(info.neighbor_limits) != tuple(c.neighbor_limits):
        raise ConfigError(
            f"{ckpt} is not the checkpoint of {model} (its config {c.config.name!r} or neighbour "
            f"limits {tuple(c.neighbor_limits)} differ from the model's {info.config.name!r} / "
            f"{tuple(info.neighbor_limits)})"
        )


def write_checkpoint(ckpt, rule: Rule, calibration: dict | None = None) -> Path:
    """Store the rule in a checkpoint's provenance (``acceptance_rule``), in place and atomically;
    ``m23d export`` then gives its models this rule."""
    from m23d.export.metadata import ACCEPTANCE_RULE_KEY
    from m23d.models.checkpoint import update_provenance

    return update_provenance(ckpt, {ACCEPTANCE_RULE_KEY: {**asdict(rule), "calibration": dict(calibration or {})}})


# --------------------------------------------------------------------------- command line
def _current_rule(model) -> Rule | None:
    if model is None:
        return None
    from m23d_infer.graph import read_model_info

    m = read_model_info(model).config.matching
    return Rule(m.min_inliers, m.min_inlier_ratio, m.min_inlier_coverage)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, help="m23d ONNX model")
    ap.add_argument("--val", type=Path, help="metadata pickle to calibrate on")
    ap.add_argument("--test", type=Path, help="metadata pickle to measure the chosen rule on")
    ap.add_argument("--from-records", type=Path, help="skip registration, re-analyse a --records file")
    ap.add_argument("--records", type=Path, help="write the per-pair records here (JSON)")
    ap.add_argument("--mismatched-per-pair", type=int, default=1)
    ap.add_argument("--limit", type=int, help="only the first N pairs of each split (quick checks)")
    ap.add_argument("--every", type=int, default=1, help="only every K-th pair of each split (an even subsample)")
    ap.add_argument("--use-depth", action="store_true", help="pass the image's depth to the registrar")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-false-success", type=float, default=DEFAULT_MAX_FALSE_SUCCESS)
    ap.add_argument("--max-rr-loss", type=float, default=DEFAULT_MAX_RR_LOSS)
    ap.add_argument("--top", type=int, default=12, help="rows of the rule table to print")
    ap.add_argument("--write-model", type=Path, help="write a copy of --model with the chosen thresholds")
    ap.add_argument(
        "--write-checkpoint",
        type=Path,
        metavar="CKPT",
        help="store the chosen thresholds in the checkpoint --model was exported from (in place), "
        "so `m23d export CKPT` reproduces them",
    )
    args = ap.parse_args(argv)
    if args.write_model is not None:
        if args.model is None:
            ap.error("--write-model needs --model")
        from m23d.export.metadata import check_output_path

        check_output_path(args.write_model, args.model)  # before the run, not after it
    if args.write_checkpoint is not None:
        if args.model is None:
            ap.error("--write-checkpoint needs --model (the model exported from it)")
        from m23d_infer.dataset import check_writable
        from m23d_infer.errors import M23DError

        try:  # before the run, not after it
            check_checkpoint_matches(args.write_checkpoint, args.model)
            check_writable(args.write_checkpoint)
        except M23DError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    if args.records is not None:
        from m23d_infer.dataset import check_writable

        check_writable(args.records)

    if args.from_records:
        records = json.loads(args.from_records.read_text())
    else:
        if args.model is None or args.val is None:
            ap.error("--model and --val are needed (or --from-records)")
        from m23d_infer.dataset import metadata_root, read_metadata, subsample

        registrar = open_registrar(args.model, seed=args.seed, num_threads=args.threads)
        records = []
        for split, path in (("val", args.val), ("test", args.test)):
            if path is None:
                continue
            entries = subsample(read_metadata(path), args.every, args.limit or None)
            print(f"{split}: {len(entries)} pairs from {path}", flush=True)
            records += collect(
                entries, metadata_root(path), registrar, split, args.mismatched_per_pair, args.use_depth, seed=args.seed
            )
        if args.records:
            args.records.write_text(json.dumps(records, indent=1))
            print(f"records written to {args.records}")
    val = [r for r in records if r["split"] == "val"]
    test = [r for r in records if r["split"] == "test"]
    if not val:
        print("no val records", file=sys.stderr)
        return 2
    grid = 4
    if args.model is not None:
        from m23d_infer.graph import read_model_info

        grid = read_model_info(args.model).config.matching.coverage_grid
    chosen, ranked, feasible = choose_rule(val, args.max_false_success, args.max_rr_loss, coverage_grid=grid)
    current = _current_rule(args.model)
    shown = (
        [evaluate_rule(val, None)]
        + ([evaluate_rule(val, current)] if current else [])
        + [chosen]
        + [r for r in ranked[: args.top] if r is not chosen]
    )
    print(
        format_table(
            shown,
            f"val ({len(val)} records): no rule, {'current rule, ' if current else ''}"
            f"chosen, then the best {args.top} candidates",
        )
    )
    rule = Rule(**chosen["rule"])
    bounds = (
        f"FS mismatched <= {100 * args.max_false_success:g} % and RR loss <= {100 * args.max_rr_loss:g} points on val"
    )
    if feasible:
        print(f"\nchosen: {rule.label()}  (meets {bounds})")
    else:
        print(
            f"\nchosen: {rule.label()}  (NO RULE MEETS {bounds}; this one has FS mismatched "
            f"{100 * chosen['false_success_mismatched']:.1f} % and loses {100 * chosen['rr_loss']:.1f} points of RR)"
        )
    if test:
        rows = [evaluate_rule(test, None)] + ([evaluate_rule(test, current)] if current else [])
        rows.append(evaluate_rule(test, rule))
        print(format_table(rows, f"\ntest ({len(test)} records): no rule, {'current, ' if current else ''}chosen"))
    print(
        f"\nMatchingConfig(min_inliers={rule.min_inliers}, min_inlier_ratio={rule.min_inlier_ratio:g}, "
        f"min_inlier_coverage={rule.min_inlier_coverage:g})"
    )
    if args.write_model:
        print(f"written {write_model(args.model, args.write_model, rule)}")
    if args.write_checkpoint:
        import time

        calibration = {
            "by": "bench/calibrate_acceptance.py",
            "model": str(args.model),
            "val": str(args.val or args.from_records),
            "val_records": len(val),
            "feasible": bool(feasible),
            "max_false_success": args.max_false_success,
            "max_rr_loss": args.max_rr_loss,
            "val_rr": chosen["rr"],
            "val_rr_loss": chosen["rr_loss"],
            "val_false_success_mismatched": chosen["false_success_mismatched"],
            "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        write_checkpoint(args.write_checkpoint, rule, calibration)
        print(f"stored {rule.label()} in {args.write_checkpoint} (provenance 'acceptance_rule')")
    return 0 if feasible else 1


if __name__ == "__main__":
    raise SystemExit(main())
