"""Run a registrar over a metadata split and compute the published metrics.

    from m23d_infer.evaluate import evaluate
    report = evaluate("data/synth-v1/metadata/test.pkl", Registrar("model.onnx"), out_json="results.json")
    print(report.table())

The registrar is any object with ``register(image, cloud, K, depth=None)`` returning
an object with ``T_cam_from_cloud`` (4x4), ``pixels`` (K, 2) in the input image's
pixel coordinates, ``points`` (K, 3) in the cloud's frame, and optionally
``success``, ``reason`` and ``timings`` (dict name -> seconds); that is what
:class:`m23d_infer.registrar.Registrar` returns. By default the registrar gets no
depth (the paper registers an RGB image to a cloud); ``use_depth=True`` passes the
image's depth (used to mask image patches). The depth is always used by the
metric (Inlier Ratio), never by a registrar that was not given it.

Registration Recall uses the returned pose whatever ``success`` says (as
published: the pose is scored even when the acceptance rule rejects it), except when the
registrar found no pose at all (``Registration.pose_found`` False: its identity
placeholder is not an estimate), which is a failure. (Fragments live in a camera frame near the image's
camera, so an identity "estimate" would otherwise register some pairs.)

``protocol`` (:class:`m23d_infer.protocols.EvalProtocol`) says what is done to each pair first: ``near``
(the default) nothing; ``any`` moves every cloud by a seeded random rigid transform (ground truth updated);
``prior`` gives the registrar a seeded perturbation of the ground truth as ``register(..., T_init=...)``, and
``any`` with ``search`` passes ``register(..., search=True, up=...)`` (only then are these arguments passed, so
a registrar without them runs ``near`` and plain ``any``).
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol

import numpy as np

from m23d_infer.dataset import (
    atomic_write_bytes,
    check_files,
    check_writable,
    load_pair,
    metadata_root,
    read_metadata,
    subsample,
)
from m23d_infer.errors import DataError, M23DError
from m23d_infer.graph import ModelInfo
from m23d_infer.io.json_values import json_safe
from m23d_infer.metrics import MetricConfig, PairMetrics, SummaryRow, aggregate, pair_metrics
from m23d_infer.progress import progress_bar
from m23d_infer.protocols import EvalProtocol
from m23d_infer.tables import text_table


class RegistrarLike(Protocol):
    def register(self, image: np.ndarray, cloud: np.ndarray, K: np.ndarray, depth: np.ndarray | None = None) -> Any: ...


@dataclass
class PairResult:
    """One pair's outcome. Errors/metrics as in :mod:`m23d_infer.metrics`; times in seconds."""

    index: int
    scene_name: str
    image_file: str
    cloud_file: str
    overlap: float
    num_correspondences: int
    inlier_ratio: float
    feature_matched: bool
    rmse: float
    registered: bool
    rre_deg: float
    rte_m: float
    registrar_success: bool | None
    reason: str
    timings: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0
    T_est: list | None = None  # 4x4 as nested lists (None when the registrar gave none)

    def metrics(self) -> PairMetrics:
        return PairMetrics(
            self.num_correspondences,
            self.inlier_ratio,
            self.feature_matched,
            self.rmse,
            self.registered,
            self.rre_deg,
            self.rte_m,
        )


@dataclass
class EvalReport:
    """Per-pair results, per-scene summaries and their mean (scenes weigh the same)."""

    metadata: str
    use_depth: bool
    metric_config: MetricConfig
    pairs: list[PairResult]
    per_scene: dict[str, SummaryRow]
    mean: SummaryRow
    seconds: float = 0.0
    model: dict[str, Any] = field(default_factory=dict)  # the model file and its provenance, when known
    protocol: dict[str, Any] = field(default_factory=lambda: {"name": "near"})  # EvalProtocol.to_dict()
    depth_pose: bool = False  # the registrar's RGB-D pose (register(..., depth_pose=True))
    color_pose: bool = False  # the registrar's colour pose (register(..., cloud_colors=C, color_pose=True))
    cloud_colors: bool = False  # the clouds' colours were passed (color_pose, or depth_pose's coloured ICP)

    def table(self) -> str:
        """The per-scene table in the layout of the paper's Tables I-II: one column per
        scene and a Mean column; IR / FMR / RR in %, RRE in degrees, RTE in metres."""
        cols = list(self.per_scene) + ["Mean"]
        rows_src = list(self.per_scene.values()) + [self.mean]
        rows = [[name] + [fmt(getattr(r, attr)) for r in rows_src] for name, attr, fmt in METRIC_ROWS]
        return text_table([""] + cols, rows, left_columns=1)

    def summary_dict(self) -> dict:
        """What the report says without its per-pair records: split, model, metric thresholds,
        per-scene rows and the mean (fractions, degrees, metres)."""
        return {
            "metadata": self.metadata,
            "use_depth": self.use_depth,
            "depth_pose": self.depth_pose,
            "color_pose": self.color_pose,
            "cloud_colors": self.cloud_colors,
            "protocol": self.protocol,
            "model": self.model,
            "metric_config": self.metric_config.to_dict(),
            "seconds": self.seconds,
            "mean": self.mean.to_dict(),
            "per_scene": {k: v.to_dict() for k, v in self.per_scene.items()},
            "acceptance": self.acceptance(),
        }

    def acceptance(self) -> dict[str, int]:
        """How many poses the model's rule accepted (``success``), and how many of those are wrong (RMSE >= the
        registration threshold): the reliability of ``success`` on this split."""
        accepted = [p for p in self.pairs if p.registrar_success]
        return {
            "pairs": len(self.pairs),
            "accepted": len(accepted),
            "accepted_wrong": sum(1 for p in accepted if not p.registered),
        }

    def to_dict(self) -> dict:
        return {**self.summary_dict(), "pairs": [asdict(p) for p in self.pairs]}

    def write_json(self, path: str | os.PathLike, pairs: bool = True) -> None:
        """Write :meth:`to_dict` (``pairs=False``: :meth:`summary_dict`) as JSON (NaN/inf become null), atomically."""
        text = json.dumps(json_safe(self.to_dict() if pairs else self.summary_dict()), indent=1, allow_nan=False)
        atomic_write_bytes(path, (text + "\n").encode())


def _fmt(v: float, digits: int) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}f}"


# (row name, SummaryRow attribute, cell format) of the paper's Tables I-II; "-" for NaN / missing
def _pct(v: float | None) -> str:
    return _fmt(None if v is None else 100 * v, 1)


METRIC_ROWS: tuple[tuple[str, str, Callable[[Any], str]], ...] = (
    ("Pairs", "pairs", lambda v: f"{v:d}"),
    ("Inlier Ratio (%)", "ir", _pct),
    ("Feature Matching Recall (%)", "fmr", _pct),
    ("Registration Recall (%)", "rr", _pct),
    ("RRE (deg)", "rre_deg", lambda v: _fmt(v, 2)),
    ("RTE (m)", "rte_m", lambda v: _fmt(v, 3)),
)


def model_record(registrar: Any) -> dict[str, Any]:
    """``{"file": ..., "provenance": {...}, "matching": {...}}`` of a :class:`~m23d_infer.registrar.Registrar`:
    its model (training data, steps, ... as exported) and the matching/PnP/refinement settings it
    applied (``MatchingConfig``); ``{}`` for a registrar without an m23d model."""
    info = getattr(getattr(registrar, "graph", None), "info", None)
    if not isinstance(info, ModelInfo):
        return {}
    config = getattr(registrar, "config", info.config)
    return {"file": str(info.path), "provenance": dict(info.provenance), "matching": asdict(config.matching)}


def protocol_key(pair) -> str:
    """The name that seeds a pair's protocol draws: its scene, image and cloud files."""
    return f"{pair.scene_name}|{pair.image_file}|{pair.cloud_file}"


def checked_entries(
    metadata_path: str | os.PathLike,
    root: str | os.PathLike | None,
    every: int,
    limit: int | None,
    out_json: str | os.PathLike | None,
) -> tuple[list[dict], Path]:
    """The split's entries to evaluate (every ``every``-th, at most ``limit``) and their data root, after checking
    that ``out_json`` can be written and every referenced file exists (so nothing fails after the first pair).

    Raises:
        DataError: no pairs, invalid metadata or a missing file; InputFileError: ``out_json`` is not writable.
    """
    if out_json is not None:
        check_writable(out_json)
    entries = subsample(read_metadata(metadata_path), every, limit)
    if not entries:
        raise DataError(f"{metadata_path} holds no pairs")
    data_root = Path(root) if root is not None else metadata_root(metadata_path)
    check_files(entries, data_root)
    return entries, data_root


def evaluate(
    metadata_path: str | os.PathLike,
    registrar: RegistrarLike,
    out_json: str | os.PathLike | None = None,
    progress: bool = True,
    use_depth: bool = False,
    root: str | os.PathLike | None = None,
    metric_config: MetricConfig = MetricConfig(),
    limit: int | None = None,
    every: int = 1,
    out_pairs: bool = True,
    protocol: EvalProtocol | None = None,
    depth_pose: bool = False,
    color_pose: bool = False,
    cloud_colors: bool = False,
) -> EvalReport:
    """Register every pair of a split and compute IR / FMR / RR / RRE / RTE.

    Args:
        metadata_path: a 2D3D-MATR metadata pickle.
        registrar: an object with ``register(image, cloud, K, depth=None)`` (see the module docstring).
        out_json: if given, write the report (per-pair results included) there.
        progress: show a progress bar.
        use_depth: pass the image's depth to the registrar.
        root: data root; default :func:`m23d_infer.dataset.metadata_root`.
        metric_config: metric thresholds.
        limit: evaluate only the first ``limit`` pairs (quick checks).
        every: evaluate every ``every``-th pair of the split (an even subsample over all scenes),
            applied before ``limit``.
        out_pairs: write the per-pair records to ``out_json`` too (False: the summary only).
        protocol: ``near`` (None, the default: the pairs as stored), ``any`` or ``prior``; see the module
            docstring and :mod:`m23d_infer.protocols`.
        depth_pose: the registrar's RGB-D pose, ``register(..., depth=..., depth_pose=True)`` (implies ``use_depth``).
        color_pose: the registrar's colour pose, ``register(..., cloud_colors=..., color_pose=True)``, with the
            colours ``m23d data colors`` wrote beside the split's clouds.
        cloud_colors: pass those colours without ``color_pose`` too (with ``depth_pose``: its coloured ICP);
            ``color_pose`` implies it.

    Raises:
        DataError: the metadata is invalid, or refers to a missing file (the first one is named;
            all files are checked before the first registration), or with colours asked for a cloud has none.
        InputFileError: ``out_json`` cannot be written (checked before the first registration too).
    """
    t0 = time.perf_counter()
    protocol = protocol or EvalProtocol()
    use_depth = use_depth or depth_pose
    cloud_colors = cloud_colors or color_pose
    extra = {"depth_pose": True} if depth_pose else {}
    if color_pose:
        extra["color_pose"] = True
    entries, root = checked_entries(metadata_path, root, every, limit, out_json)
    k_cache: dict[str, np.ndarray] = {}
    results: list[PairResult] = []
    with progress_bar(total=len(entries), desc="eval", unit="pair", enabled=progress) as bar:
        for i, e in enumerate(entries):
            pair = load_pair(e, root, k_cache)
            colors = {}
            if cloud_colors:
                if pair.cloud_colors is None:
                    raise DataError(
                        f"{pair.cloud_file} has no colours beside it: run `m23d data colors ROOT --split SPLIT`"
                    )
                colors = {"cloud_colors": pair.cloud_colors}
            case = protocol.apply(pair.cloud, pair.T_cam_from_cloud, protocol_key(pair))
            t = time.perf_counter()
            reason = ""
            try:
                reg = registrar.register(
                    pair.image,
                    case.cloud,
                    pair.K,
                    depth=pair.depth if use_depth else None,
                    **case.register_kwargs(),
                    **extra,
                    **colors,
                )
            except M23DError as exc:  # a pair the registrar refuses is a failed pair, not the end of the run
                reg, reason = None, f"{type(exc).__name__}: {exc}"
            dt = time.perf_counter() - t
            if reg is None:
                pixels, points, T_est, success, timings = np.zeros((0, 2)), np.zeros((0, 3)), None, False, {}
            else:
                pixels = np.asarray(reg.pixels, np.float64).reshape(-1, 2)
                points = np.asarray(reg.points, np.float64).reshape(-1, 3)
                T_est = None if reg.T_cam_from_cloud is None else np.asarray(reg.T_cam_from_cloud, np.float64)
                success = getattr(reg, "success", None)
                success = None if success is None else bool(success)
                reason = str(getattr(reg, "reason", "") or "")
                timings = {str(k): float(v) for k, v in (getattr(reg, "timings", None) or {}).items()}
                if not getattr(reg, "pose_found", True):
                    T_est = None  # the Registrar's "no pose found" placeholder is not an estimate
            m = pair_metrics(pixels, points, T_est, case.T_gt, case.cloud, pair.depth, pair.K, metric_config)
            results.append(
                PairResult(
                    index=i,
                    scene_name=pair.scene_name,
                    image_file=pair.image_file,
                    cloud_file=pair.cloud_file,
                    overlap=pair.overlap,
                    num_correspondences=m.num_correspondences,
                    inlier_ratio=m.inlier_ratio,
                    feature_matched=bool(m.feature_matched),
                    rmse=m.rmse,
                    registered=bool(m.registered),
                    rre_deg=m.rre_deg,
                    rte_m=m.rte_m,
                    registrar_success=success,
                    reason=reason,
                    timings=timings,
                    seconds=dt,
                    T_est=None if T_est is None else T_est.tolist(),
                )
            )
            bar.update(1)
            if (i + 1) % 10 == 0 or i + 1 == len(entries):
                bar.set_postfix_str(f"RR {100 * np.mean([r.registered for r in results]):.1f}%")
    per_scene, mean = aggregate([r.scene_name for r in results], [r.metrics() for r in results])
    report = EvalReport(
        metadata=str(metadata_path),
        use_depth=use_depth,
        metric_config=metric_config,
        pairs=results,
        per_scene=per_scene,
        mean=mean,
        seconds=time.perf_counter() - t0,
        model=model_record(registrar),
        protocol=protocol.to_dict(),
        depth_pose=depth_pose,
        color_pose=color_pose,
        cloud_colors=cloud_colors,
    )
    if out_json is not None:
        report.write_json(out_json, pairs=out_pairs)
    return report
