"""Export the matcher to ONNX with m23d metadata, and verify the file against PyTorch.

Only the inference graph is exported: ``Matcher.forward`` (inputs/outputs named
by ``m23d_infer.graph_io``) with a dynamic image height/width, dynamic point
counts N_i and dynamic neighbour counts K_i at every stage. Training-only parts
(MAE, RL) are not in the matcher and never reach the file.

Exporters (``exporter=``), measured on the 2-core CPU machine with
``bench/bench_exporters.py`` (random weights, 20k points, medians of 5-7 runs):

* ``"torchscript"`` (``torch.onnx.export(dynamo=False)``, opset 17, ``dynamic_axes``):
  the default. Exports in 2-7 s (small) / 5-22 s (paper); ORT runs its graph as
  fast as the dynamo one (small 240x320: 0.89 vs 0.92 s; eager 2.9 s).
  Its initializer de-duplication routes equal-valued weights through
  ``Identity`` nodes that ORT 1.32's optimizer then fails to load; see
  :func:`inline_initializer_identities`, applied to every export.
* ``"dynamo"`` (``torch.export`` + onnxscript, opset >= 18, ``Dim.AUTO`` shapes):
  40-95 s to export, same accuracy and ORT speed. Its graph optimizer folds
  ``x + 1e-8`` into ``x`` (an "add zero"), which turned 1 / (d^2 + eps) into inf
  for coincident points; the network therefore clamps instead of adding epsilons.

Verification: ORT (through the runtime's own ``m23d_infer.graph.MatcherGraph``,
so the runtime's metadata and input checks run too) against PyTorch eager on the
same synthetic inputs with real neighbour structure, at two image sizes and two
cloud sizes (the second case also trims every neighbour list, exercising dynamic
K_i). See :func:`relative_error` for the error measure.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from m23d.models.checkpoint import load_checkpoint
from m23d.models.example_inputs import example_inputs
from m23d.models.matcher import Matcher
from m23d_infer import graph_io
from m23d_infer.config import MatcherConfig
from m23d_infer.errors import ExportError, M23DError

from .metadata import build_metadata, check_output_path, set_metadata

#: Exporter used when none is named (chosen by measurement, see the module docstring).
DEFAULT_EXPORTER = "torchscript"
EXPORTERS = ("torchscript", "dynamo")
#: The opset each exporter uses when none is given (dynamo needs >= 18).
DEFAULT_OPSET = {"torchscript": 17, "dynamo": 18}
#: Largest accepted relative error (see :func:`relative_error`) of any output.
DEFAULT_TOLERANCE = 1e-4
#: Stage-0 points of the cloud the graph is traced with.
TRACE_POINTS = 2000


@dataclass(frozen=True)
class VerifyCase:
    """One verification input: image H x W, a synthetic cloud of ``num_points`` stage-0 points,
    neighbour lists truncated by ``trim_neighbors`` columns (dynamic K), RNG ``seed``."""

    height: int
    width: int
    num_points: int
    trim_neighbors: int = 0
    seed: int = 0

    def label(self) -> str:
        trim = f", K-{self.trim_neighbors}" if self.trim_neighbors else ""
        return f"{self.height}x{self.width}, {self.num_points} pts{trim}"


@dataclass(frozen=True)
class VerifyRow:
    """Agreement of one output in one case: max |ort - torch| and :func:`relative_error`."""

    case: str
    output: str
    shape: tuple
    max_abs: float
    rel_error: float


@dataclass
class ExportReport:
    """What :func:`export_matcher` did."""

    path: Path
    config_name: str
    exporter: str
    opset: int
    export_seconds: float
    file_bytes: int
    metadata: dict[str, str]
    tolerance: float
    verification: list[VerifyRow] = field(default_factory=list)

    @property
    def verified(self) -> bool:
        return bool(self.verification)

    @property
    def max_rel_error(self) -> float:
        return max((r.rel_error for r in self.verification), default=float("nan"))

    def worst_per_output(self) -> dict[str, VerifyRow]:
        worst: dict[str, VerifyRow] = {}
        for row in self.verification:
            if row.output not in worst or row.rel_error > worst[row.output].rel_error:
                worst[row.output] = row
        return worst

    def table(self) -> str:
        """Human-readable summary with the verification table (one row per case and output)."""
        lines = [
            f"exported {self.config_name!r} -> {self.path} ({self.file_bytes / 1e6:.1f} MB, "
            f"{self.exporter}, opset {self.opset}, {self.export_seconds:.1f} s)"
        ]
        if not self.verification:
            lines.append("not verified (--no-verify)")
            return "\n".join(lines)
        lines.append(f"{'case':<34} {'output':<11} {'shape':<20} {'max abs':>10} {'rel err':>10}")
        for r in self.verification:
            lines.append(f"{r.case:<34} {r.output:<11} {str(r.shape):<20} {r.max_abs:>10.2e} {r.rel_error:>10.2e}")
        worst = ", ".join(f"{k} {v.rel_error:.1e}" for k, v in self.worst_per_output().items())
        lines.append(f"worst relative error per output: {worst} (tolerance {self.tolerance:.0e})")
        return "\n".join(lines)


def relative_error(actual: np.ndarray, reference: np.ndarray) -> tuple[float, float]:
    """(max_abs, rel) with max_abs = max|actual - reference| and rel = max_abs / max|reference|.

    One scale per output tensor (not per element), so near-zero entries do not
    blow the measure up; for the L2-normalised outputs max|reference| is O(0.1..1).
    A shape mismatch or a non-finite value gives rel = inf.
    """
    a = np.asarray(actual, np.float64)
    b = np.asarray(reference, np.float64)
    if a.shape != b.shape or not np.isfinite(a).all() or not np.isfinite(b).all():
        return float("inf"), float("inf")
    max_abs = float(np.abs(a - b).max()) if a.size else 0.0
    scale = float(np.abs(b).max()) if b.size else 0.0
    return max_abs, max_abs / max(scale, 1e-30)


def default_verify_cases(cfg: MatcherConfig) -> list[VerifyCase]:
    """Two cases: native size with 4000 points, and a different valid size and aspect
    (native minus one image divisor per side) with 2500 points and trimmed neighbour lists."""
    h, w = cfg.image_size()
    d = cfg.image_divisor()
    h2, w2 = (h - d, w - d) if h > d and w > d else (h, w + d)
    return [VerifyCase(h, w, 4000, 0, seed=1), VerifyCase(h2, w2, 2500, 3, seed=2)]


def case_inputs(cfg: MatcherConfig, neighbor_limits: Sequence[int], case: VerifyCase) -> dict[str, np.ndarray]:
    """Graph inputs (graph_io names -> arrays) for one verification case."""
    inputs = example_inputs(cfg, case.height, case.width, case.num_points, neighbor_limits, case.seed)
    if case.trim_neighbors:
        for name, arr in inputs.items():
            if name.startswith(("neighbors_", "subsampling_", "upsampling_")):
                keep = max(1, arr.shape[1] - case.trim_neighbors)
                inputs[name] = np.ascontiguousarray(arr[:, :keep])
    return inputs


def run_eager(matcher: Matcher, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Matcher.forward on numpy graph inputs -> output name -> array."""
    names = graph_io.input_names(matcher.cfg.points.num_stages)
    with torch.no_grad():
        outs = matcher(*[torch.from_numpy(np.ascontiguousarray(inputs[n])) for n in names])
    return {k: v.numpy() for k, v in zip(graph_io.OUTPUT_NAMES, outs)}


def verify_onnx(
    onnx_path: str | os.PathLike,
    matcher: Matcher,
    neighbor_limits: Sequence[int],
    cases: Sequence[VerifyCase] | None = None,
    log: Callable[[str], None] | None = None,
) -> list[VerifyRow]:
    """Compare ORT (via the runtime's MatcherGraph) with PyTorch eager; one row per case and output."""
    from m23d_infer.graph import MatcherGraph

    cfg = matcher.cfg
    matcher.eval()
    graph = MatcherGraph(onnx_path, providers=["CPUExecutionProvider"])
    rows = []
    for case in cases or default_verify_cases(cfg):
        inputs = case_inputs(cfg, neighbor_limits, case)
        ort_out = graph.run(inputs)
        ref = run_eager(matcher, inputs)
        for name in graph_io.OUTPUT_NAMES:
            max_abs, rel = relative_error(ort_out[name], ref[name])
            rows.append(VerifyRow(case.label(), name, tuple(ref[name].shape), max_abs, rel))
        if log:
            log(f"verified {case.label()}: worst rel err {max(r.rel_error for r in rows[-4:]):.1e}")
    return rows


# ----------------------------------------------------------------------------- export
def _dynamic_axes(num_stages: int) -> dict[str, dict[int, str]]:
    """Symbolic dims: height/width, n{i} = N_i, k{i} = K_i (shared where the layouts share them)."""
    axes: dict[str, dict[int, str]] = {"image": {2: "height", 3: "width"}}
    for i in range(num_stages):
        axes[f"points_{i}"] = {0: f"n{i}"}
        axes[f"neighbors_{i}"] = {0: f"n{i}", 1: f"k{i}"}
    for i in range(num_stages - 1):
        axes[f"subsampling_{i}"] = {0: f"n{i + 1}", 1: f"k{i}"}
        axes[f"upsampling_{i}"] = {0: f"n{i}", 1: f"k{i + 1}"}
    axes["img_coarse"] = {0: "image_nodes"}
    axes["img_fine"] = {2: "fine_height", 3: "fine_width"}
    axes["pcd_coarse"] = {0: f"n{num_stages - 1}"}
    axes["pcd_fine"] = {0: "n0"}
    return axes


def inline_initializer_identities(graph) -> int:
    """Drop ``Identity(initializer)`` nodes of an onnx.GraphProto, reading the initializer directly.

    The TorchScript exporter de-duplicates initializers with equal values (a
    fresh model has many equal GroupNorm weights) and routes the duplicates
    through such Identity nodes; ONNX Runtime 1.32's graph optimizer then fails
    to load the model ("... is not a graph input, initializer, or output of a
    previous node"), although it is valid ONNX. Returns the number of nodes removed.
    """
    inits = {i.name for i in graph.initializer}
    outputs = {o.name for o in graph.output}
    rename = {}
    keep = []
    for node in graph.node:
        if node.op_type == "Identity" and node.input[0] in inits and node.output[0] not in outputs:
            rename[node.output[0]] = node.input[0]
        else:
            keep.append(node)
    if not rename:
        return 0

    def _rewrite(nodes):
        for node in nodes:
            for i, name in enumerate(node.input):
                if name in rename:
                    node.input[i] = rename[name]
            for attr in node.attribute:  # subgraphs may read outer-scope names
                for g in [attr.g] if attr.HasField("g") else list(attr.graphs):
                    _rewrite(g.node)

    _rewrite(keep)
    copies = []
    for node in keep:
        c = type(node)()
        c.CopyFrom(node)
        copies.append(c)
    del graph.node[:]
    graph.node.extend(copies)
    return len(rename)


def _export_graph(matcher: Matcher, args: tuple, path: Path, opset: int, exporter: str):
    """Run the chosen torch exporter; returns the onnx.ModelProto (weights inline)."""
    import onnx

    num_stages = matcher.cfg.points.num_stages
    names = graph_io.input_names(num_stages)
    # no_grad: the graph of inference (e.g. max pooling as ReduceMax; with a gradient, models/point_backbone.py
    # takes another path that is only faster to train)
    with warnings.catch_warnings(), torch.no_grad():
        # TracerWarnings about Python ints from tensor shapes are expected: those
        # values stay symbolic in the graph, and verification at other sizes checks it.
        warnings.simplefilter("ignore")
        if exporter == "torchscript":
            torch.onnx.export(
                matcher,
                args,
                str(path),
                input_names=names,
                output_names=list(graph_io.OUTPUT_NAMES),
                dynamic_axes=_dynamic_axes(num_stages),
                opset_version=opset,
                do_constant_folding=True,
                dynamo=False,
            )
            model = onnx.load(str(path))
            inline_initializer_identities(model.graph)
            return model
        from torch.export import Dim

        shapes = [{2: Dim.AUTO, 3: Dim.AUTO}] + [{0: Dim.AUTO, 1: Dim.AUTO} for _ in names[1:]]
        for i in range(num_stages):  # points_i: (N_i, 3), the 3 is static
            shapes[1 + i] = {0: Dim.AUTO}
        program = torch.onnx.export(
            matcher,
            args,
            input_names=names,
            output_names=list(graph_io.OUTPUT_NAMES),
            dynamic_shapes=(shapes[0], tuple(shapes[1:])),
            opset_version=opset,
            dynamo=True,
            external_data=False,
            verbose=False,
        )
        return program.model_proto


def export_matcher(
    matcher: Matcher,
    cfg: MatcherConfig,
    neighbor_limits: Sequence[int],
    out_path: str | os.PathLike,
    provenance: dict[str, Any] | None = None,
    *,
    verify: bool = True,
    opset: int | None = None,
    exporter: str | None = None,
    tolerance: float = DEFAULT_TOLERANCE,
    cases: Sequence[VerifyCase] | None = None,
    log: Callable[[str], None] | None = None,
) -> ExportReport:
    """Export ``matcher`` to ``out_path`` with m23d metadata, optionally verified.

    Args:
        matcher: the network (put in eval mode here); ``matcher.cfg`` must equal ``cfg``.
        cfg: its config (written to the metadata).
        neighbor_limits: (K_0..K_S-1) the model was calibrated with (written to the metadata).
        out_path: the .onnx file; written only once export (and verification) succeeded.
        provenance: JSON-able dict stored as metadata (an "export" entry is added).
        verify: compare ORT with PyTorch (see :func:`verify_onnx`) and refuse > ``tolerance``.
        opset: ONNX opset; None: the exporter's ``DEFAULT_OPSET`` (17 for TorchScript, 18 for dynamo).
        exporter: "torchscript" or "dynamo" (default :data:`DEFAULT_EXPORTER`).
        cases: verification inputs (default :func:`default_verify_cases`).
        log: called with progress lines.
    Returns:
        :class:`ExportReport`.
    Raises:
        ExportError: bad arguments, the exporter failed, or verification exceeded ``tolerance``
            (the unverified graph is left beside ``out_path`` as ``*.unverified.onnx``).
    """
    exporter = exporter or DEFAULT_EXPORTER
    if exporter not in EXPORTERS:
        raise ExportError(f"unknown exporter {exporter!r}; choose one of {EXPORTERS}")
    opset = DEFAULT_OPSET[exporter] if opset is None else int(opset)
    if exporter == "dynamo" and opset < 18:
        raise ExportError(f"the dynamo exporter needs opset >= 18, got {opset}")
    if not 13 <= opset <= 21:
        raise ExportError(f"opset {opset} is not supported; use 17 (TorchScript) or 18..21 (dynamo)")
    if matcher.cfg != cfg:
        raise ExportError(f"the matcher was built for config {matcher.cfg.name!r}, not the given {cfg.name!r}")
    limits = tuple(int(k) for k in neighbor_limits)
    if len(limits) != cfg.points.num_stages or min(limits) < 1:
        raise ExportError(f"neighbor_limits {limits} must be {cfg.points.num_stages} positive ints")
    out_path = Path(out_path)
    check_output_path(out_path)
    tmp = out_path.with_name(out_path.stem + ".unverified.onnx")
    matcher.eval()

    import onnx

    trace = example_inputs(cfg, num_points=TRACE_POINTS, neighbor_limits=limits, seed=0)
    args = tuple(torch.from_numpy(trace[n]) for n in graph_io.input_names(cfg.points.num_stages))
    if log:
        log(f"exporting {cfg.name!r} with the {exporter} exporter (opset {opset}) ...")
    start = time.perf_counter()
    try:
        model = _export_graph(matcher, args, tmp, opset, exporter)
    except M23DError:
        raise
    except Exception as exc:
        raise ExportError(f"the {exporter} exporter failed: {type(exc).__name__}: {str(exc)[:500]}") from exc
    export_seconds = time.perf_counter() - start

    provenance = dict(provenance or {})
    provenance["export"] = {
        "exporter": exporter,
        "opset": opset,
        "torch": torch.__version__,
        "onnx": onnx.__version__,
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    metadata = build_metadata(cfg, limits, provenance)
    set_metadata(model, metadata)
    model.producer_name = "m23d"
    model.doc_string = f"m23d matcher ({cfg.name}); inputs/outputs per m23d_infer.graph_io"
    try:
        onnx.checker.check_model(model)
    except Exception as exc:
        raise ExportError(f"the exported graph is not valid ONNX: {str(exc)[:500]}") from exc
    onnx.save(model, str(tmp))

    report = ExportReport(
        path=out_path,
        config_name=cfg.name,
        exporter=exporter,
        opset=opset,
        export_seconds=export_seconds,
        file_bytes=tmp.stat().st_size,
        metadata=metadata,
        tolerance=tolerance,
    )
    if verify:
        try:
            report.verification = verify_onnx(tmp, matcher, limits, cases, log)
        except M23DError as exc:
            if isinstance(exc, ExportError):
                raise
            raise ExportError(f"the exported graph does not load in the runtime: {exc}") from exc
        bad = [r for r in report.verification if not r.rel_error <= tolerance]
        if bad:
            worst = max(bad, key=lambda r: r.rel_error)
            raise ExportError(
                f"ONNX Runtime disagrees with PyTorch: {worst.output} at {worst.case} has relative error "
                f"{worst.rel_error:.2e} > {tolerance:.0e}; the unverified graph is at {tmp}\n{report.table()}"
            )
    else:  # at least make sure the runtime accepts the file
        from m23d_infer.graph import MatcherGraph

        try:
            MatcherGraph(tmp, providers=["CPUExecutionProvider"])
        except M23DError as exc:
            raise ExportError(f"the exported graph does not load in the runtime: {exc}") from exc
    os.replace(tmp, out_path)
    return report


def export_checkpoint(
    ckpt_path: str | os.PathLike,
    out_path: str | os.PathLike,
    verify: bool = True,
    opset: int | None = None,
    *,
    exporter: str | None = None,
    tolerance: float = DEFAULT_TOLERANCE,
    cases: Sequence[VerifyCase] | None = None,
    log: Callable[[str], None] | None = None,
    matching: Mapping[str, Any] | None = None,
) -> ExportReport:
    """Export a checkpoint (``m23d.models.save_checkpoint``) to ONNX; see :func:`export_matcher`.

    The checkpoint's config, neighbour limits and provenance go into the metadata
    (plus the checkpoint's path as given). A calibrated acceptance rule the checkpoint carries
    (provenance ``acceptance_rule``, written by ``bench/calibrate_acceptance.py --write-checkpoint``)
    replaces the config's ``min_inliers`` / ``min_inlier_ratio`` / ``min_inlier_coverage``; without
    one, a one-line warning (``log``, else ``warnings.warn``) names the rule the model gets.
    ``matching`` then replaces fields of the config's ``MatchingConfig`` (runtime-only settings
    such as ``fine_topk``, e.g. from ``bench/tune_matching.py``; the weights do not depend on
    them); the replaced fields are recorded in the provenance as ``matching_overrides``. Raises
    the checkpoint loader's ModelFormatError/ConfigError/InputFileError, ConfigError for an
    unknown matching field or a malformed stored rule, or ExportError.
    """
    from .metadata import RULE_FIELDS, describe_rule, stored_rule

    check_output_path(out_path, ckpt_path)
    ckpt = load_checkpoint(ckpt_path)
    cfg, matcher = ckpt.config, ckpt.matcher
    provenance = dict(ckpt.provenance)
    rule = stored_rule(provenance)
    if rule is not None:
        cfg = cfg.with_matching(**rule)
        matcher.cfg = cfg  # the matching settings are not part of the graph
    provenance.setdefault("checkpoint", os.fspath(ckpt_path))  # the path as given, e.g. runs/<run>/last.pt
    if "validation" not in provenance:
        last_val = _last_validation(Path(ckpt_path), provenance.get("steps"))
        if last_val is not None:
            provenance["validation"] = last_val
    if matching:
        cfg = cfg.with_matching(**matching)
        matcher.cfg = cfg  # the matching settings are not part of the graph
        provenance["matching_overrides"] = dict(matching)
    if rule is None and not set(RULE_FIELDS) <= set(matching or ()):
        message = (
            f"{os.fspath(ckpt_path)} carries no calibrated acceptance rule; the model gets "
            f"{_rule_source(cfg)}: {describe_rule(cfg.matching)} (calibrate: bench/calibrate_acceptance.py "
            f"--write-checkpoint; or pass --set)"
        )
        if log is not None:
            log("warning: " + message)
        else:
            warnings.warn(message, stacklevel=2)
    return export_matcher(
        matcher,
        cfg,
        ckpt.neighbor_limits,
        out_path,
        provenance,
        verify=verify,
        opset=opset,
        exporter=exporter,
        tolerance=tolerance,
        cases=cases,
        log=log,
    )


def _rule_source(cfg: MatcherConfig) -> str:
    """Where a config's acceptance rule comes from, in words: its preset's defaults, or its own values."""
    from m23d_infer.config import PRESETS

    from .metadata import RULE_FIELDS

    preset = PRESETS.get(cfg.name)
    if preset is not None and all(getattr(preset().matching, f) == getattr(cfg.matching, f) for f in RULE_FIELDS):
        return f"the {cfg.name!r} preset's default rule"
    return "the rule in the checkpoint's config"


def _last_validation(ckpt_path: Path, steps: Any) -> dict | None:
    """The last row (at or before ``steps``) of the run's ``val_log.jsonl`` next to a run's ``last.pt``
    (or one folder up, for ``checkpoints/step-*.pt``); None when there is none."""
    for folder in (ckpt_path.parent, ckpt_path.parent.parent):
        log = folder / "val_log.jsonl"
        if log.is_file():
            rows = []
            for line in log.read_text().splitlines():
                try:
                    row = json.loads(line)
                except ValueError:
                    continue
                if isinstance(row, dict) and (steps is None or row.get("step", 0) <= int(steps)):
                    rows.append(row)
            return rows[-1] if rows else None
    return None
