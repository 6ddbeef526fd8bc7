"""The ``metadata_props`` an exported m23d ONNX file carries (docs/DESIGN.md §5).

Machine-read keys (names in ``m23d_infer.graph_io``; the runtime validates them):
    m23d_format_version     FORMAT_VERSION
    m23d_config             cfg.to_json() (the one source of every size)
    m23d_neighbor_limits    JSON list [K_0, ..., K_S-1]
    m23d_provenance         JSON object (training data, checkpoint, exporter, ...)

Human-readable keys, all derived from the config (never read back; the config wins):
    m23d_config_name, m23d_image_size ("HxW"), m23d_image_divisor, m23d_token_grid,
    m23d_voxel_sizes_m, m23d_radii_m, m23d_kpconv_sigmas_m, m23d_matching (JSON),
    m23d_training_data (provenance["training_data"] when given), m23d_inputs, m23d_outputs.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

from m23d_infer import graph_io
from m23d_infer.config import FORMAT_VERSION, MatcherConfig
from m23d_infer.errors import ExportError

#: Prefix of every key m23d writes.
PREFIX = "m23d_"
#: The ``MatchingConfig`` fields of the acceptance rule behind ``Registration.success``.
RULE_FIELDS = ("min_inliers", "min_inlier_ratio", "min_inlier_coverage")
#: Provenance key of a checkpoint (and of the models exported from it) holding its calibrated acceptance
#: rule: ``{"min_inliers": ..., "min_inlier_ratio": ..., "min_inlier_coverage": ..., "calibration": {...}}``,
#: written by ``bench/calibrate_acceptance.py --write-checkpoint``.
ACCEPTANCE_RULE_KEY = "acceptance_rule"


def stored_rule(provenance: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """The calibrated acceptance rule in a provenance (``{field: value}`` of RULE_FIELDS), or None.

    Raises ConfigError when the entry is there but is not such a rule (a hand-edited checkpoint).
    """
    from m23d_infer.errors import ConfigError

    entry = (provenance or {}).get(ACCEPTANCE_RULE_KEY)
    if entry is None:
        return None
    if not isinstance(entry, Mapping) or any(f not in entry for f in RULE_FIELDS):
        raise ConfigError(f"provenance[{ACCEPTANCE_RULE_KEY!r}] must hold {', '.join(RULE_FIELDS)}, got {entry!r}")
    return {
        "min_inliers": int(entry["min_inliers"]),
        "min_inlier_ratio": float(entry["min_inlier_ratio"]),
        "min_inlier_coverage": float(entry["min_inlier_coverage"]),
    }


def describe_rule(matching) -> str:
    """``min_inliers=30, min_inlier_ratio=0.3, min_inlier_coverage=0`` of a ``MatchingConfig`` (or a dict)."""
    get = matching.get if isinstance(matching, Mapping) else lambda f: getattr(matching, f)
    return ", ".join(f"{f}={get(f):g}" for f in RULE_FIELDS)


def _floats(values: Sequence[float]) -> str:
    return json.dumps([round(float(v), 6) for v in values])


def build_metadata(
    cfg: MatcherConfig, neighbor_limits: Sequence[int], provenance: Mapping[str, Any] | None = None
) -> dict[str, str]:
    """All metadata_props of an exported model, as key -> string.

    Args:
        cfg: the matcher config.
        neighbor_limits: (K_0..K_S-1) the model was calibrated with.
        provenance: JSON-able dict (e.g. {"training_data": ..., "checkpoint": ..., "exporter": ...}).
    """
    provenance = dict(provenance or {})
    h, w = cfg.image_size()
    gh, gw = cfg.token_grid()
    meta = {
        graph_io.META_FORMAT: str(FORMAT_VERSION),
        graph_io.META_CONFIG: cfg.to_json(),
        graph_io.META_NEIGHBOR_LIMITS: json.dumps([int(k) for k in neighbor_limits]),
        graph_io.META_PROVENANCE: json.dumps(provenance, sort_keys=True, default=str),
        PREFIX + "config_name": cfg.name,
        PREFIX + "image_size": f"{h}x{w}",
        PREFIX + "image_divisor": str(cfg.image_divisor()),
        PREFIX + "token_grid": f"{gh}x{gw}",
        PREFIX + "voxel_sizes_m": _floats(cfg.points.voxel_sizes()),
        PREFIX + "radii_m": _floats(cfg.points.radii()),
        PREFIX + "kpconv_sigmas_m": _floats(cfg.points.sigmas()),
        PREFIX + "matching": json.dumps(_asdict(cfg.matching), sort_keys=True),
        PREFIX + "training_data": str(provenance.get("training_data", provenance.get("train_data", "unknown"))),
        PREFIX + "inputs": ",".join(graph_io.input_names(cfg.points.num_stages)),
        PREFIX + "outputs": ",".join(graph_io.OUTPUT_NAMES),
    }
    return meta


def _asdict(obj) -> dict:
    import dataclasses

    return dataclasses.asdict(obj)


def set_metadata(model, metadata: Mapping[str, str]) -> None:
    """Replace the m23d keys of an ``onnx.ModelProto``'s metadata_props with ``metadata`` (in place)."""
    keep = [(p.key, p.value) for p in model.metadata_props if not p.key.startswith(PREFIX)]
    del model.metadata_props[:]
    for key, value in keep + sorted(metadata.items()):
        model.metadata_props.add(key=key, value=str(value))


def read_metadata(model) -> dict[str, str]:
    """metadata_props of an ``onnx.ModelProto`` as a dict."""
    return {p.key: p.value for p in model.metadata_props}


def check_output_path(output: str | os.PathLike, source: str | os.PathLike | None = None) -> None:
    """Refuse, before any work, an ONNX ``output`` that would replace ``source`` (the model or checkpoint
    it is made from), that is not a .onnx file, or that cannot be written (ExportError / InputFileError)."""
    from m23d_infer.dataset import check_writable

    output = Path(output)
    if output.suffix.lower() != ".onnx":
        raise ExportError(f"{output}: write the model to a .onnx file")
    if source is not None and output.resolve() == Path(source).resolve():
        raise ExportError(f"{output} is the file it is made from; write the new model to another path")
    check_writable(output)


def copy_with_matching(src: str | os.PathLike, dst: str | os.PathLike, matching: Mapping[str, Any]) -> Path:
    """Copy an m23d ONNX model with ``matching`` replacing fields of its ``MatchingConfig``.

    Only the metadata changes (the runtime-only matching/PnP/acceptance settings; the graph and its
    weights are the same bytes). The replaced fields are added to the provenance's
    ``matching_overrides``. Raises ModelFormatError (not an m23d model), ConfigError (unknown field or bad
    value) or ExportError / InputFileError (``dst`` is ``src``, not .onnx, or cannot be written).
    """
    import onnx

    from m23d_infer.dataset import atomic_write_bytes
    from m23d_infer.graph import read_model_info

    info = read_model_info(src)
    check_output_path(dst, src)
    cfg = info.config.with_matching(**matching)
    provenance = dict(info.provenance)
    provenance["matching_overrides"] = {**provenance.get("matching_overrides", {}), **matching}
    model = onnx.load(str(src))
    metadata = build_metadata(cfg, info.neighbor_limits, provenance)
    # keys build_metadata does not make (e.g. an int8 copy's precision) travel with the model
    metadata.update({k: v for k, v in read_metadata(model).items() if k.startswith(PREFIX) and k not in metadata})
    set_metadata(model, metadata)
    atomic_write_bytes(dst, model.SerializeToString())
    return Path(dst)
