"""fp32 m23d ONNX model -> int8 model (ONNX Runtime dynamic quantisation), an optional precision mode.

Dynamic quantisation stores the weights of the chosen operators as int8 and quantises their
activations per call (no calibration data needed); everything else stays fp32, so the graph's
inputs, outputs and m23d metadata are unchanged and the runtime loads the result like any model.
Whether it pays is measured, not assumed: ``python -m m23d.bench.bench_precision`` reports the
graph time and the accuracy change on ``synth-v1`` val (docs/BENCHMARKS.md, "Precision modes").

    from m23d.export.quantize import quantize_model
    quantize_model("m23d_lite.onnx", "m23d_lite-int8.onnx")
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from m23d_infer import graph_io
from m23d_infer.dataset import atomic_write_bytes
from m23d_infer.errors import ConfigError, ExportError
from m23d_infer.graph import read_model_info

from .metadata import PREFIX, check_output_path, read_metadata, set_metadata

#: Operator sets that may be quantised (names accepted by ``quantize_model(ops=...)``).
OP_SETS = {
    "matmul": ("MatMul", "Gemm"),  # transformer, KPConv and head projections
    "all": ("MatMul", "Gemm", "Conv"),  # + the image CNN's convolutions (ConvInteger)
}
DEFAULT_OPS = "matmul"
#: metadata key naming the precision of a quantised model (fp32 models do not carry it).
META_PRECISION = PREFIX + "precision"


@dataclass(frozen=True)
class QuantizeReport:
    """What ``quantize_model`` wrote. Sizes in bytes."""

    source: Path
    output: Path
    ops: tuple[str, ...]
    source_bytes: int
    output_bytes: int

    def summary(self) -> str:
        return (
            f"wrote {self.output} (int8 {','.join(self.ops)}): {self.output_bytes / 2**20:.1f} MiB "
            f"from {self.source_bytes / 2**20:.1f} MiB"
        )


def quantize_model(source: str | os.PathLike, output: str | os.PathLike, ops: str = DEFAULT_OPS) -> QuantizeReport:
    """Write an int8 (dynamic) copy of an m23d fp32 ONNX model.

    Args:
        source: an m23d ONNX model (validated first: a file without m23d metadata is refused).
        output: the .onnx file to write (replaced atomically).
        ops: a key of ``OP_SETS`` (which operator types get int8 weights).

    Raises:
        ConfigError: unknown ``ops``.
        InputFileError / ModelFormatError: ``source`` is missing or not an m23d model.
        ExportError: ``source`` is already quantised, ``output`` is ``source`` or not .onnx, or ONNX
            Runtime's quantiser failed.
    """
    if ops not in OP_SETS:
        raise ConfigError(f"unknown op set {ops!r}; choose one of {sorted(OP_SETS)}")
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    source, output = Path(source), Path(output)
    read_model_info(source)  # typed errors for a missing / corrupt / foreign file
    check_output_path(output, source)
    source_bytes = source.stat().st_size
    model = onnx.load(str(source))
    meta = read_metadata(model)
    if META_PRECISION in meta:
        raise ExportError(f"{source} is already quantised ({meta[META_PRECISION]}); quantise the fp32 export")
    op_types = list(OP_SETS[ops])
    fd, tmp = tempfile.mkstemp(suffix=".onnx", dir=output.parent)
    os.close(fd)
    try:
        try:
            root = logging.getLogger()
            level = root.level
            root.setLevel(logging.ERROR)  # the quantiser logs a generic pre-processing hint as a root warning
            try:
                quantize_dynamic(str(source), tmp, weight_type=QuantType.QInt8, op_types_to_quantize=op_types)
            finally:
                root.setLevel(level)
        except Exception as exc:  # the quantiser raises untyped errors
            raise ExportError(f"ONNX Runtime could not quantise {source}: {type(exc).__name__}: {exc}") from None
        quantised = onnx.load(tmp)
        provenance = json.loads(meta.get(graph_io.META_PROVENANCE, "{}"))
        provenance["precision"] = {"mode": "int8-dynamic", "ops": op_types, "fp32_source": source.name}
        m23d_keys = {k: v for k, v in meta.items() if k.startswith(PREFIX)}
        m23d_keys[graph_io.META_PROVENANCE] = json.dumps(provenance, sort_keys=True)
        m23d_keys[META_PRECISION] = "int8-dynamic:" + ",".join(op_types)
        set_metadata(quantised, m23d_keys)
        onnx.save(quantised, tmp)
        read_model_info(tmp)  # the runtime can load it, before it replaces anything
        atomic_write_bytes(output, Path(tmp).read_bytes())
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return QuantizeReport(source, output, tuple(op_types), source_bytes, output.stat().st_size)
