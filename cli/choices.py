"""The closed choices of the CLI's options, as Enums: ``--help`` lists them and click refuses other values.

The values are the library's own names. Presets and PnP methods come from ``m23d_infer.config`` (already
imported by the CLI); the others are spelled here so that ``m23d --help`` imports neither torch nor the
training and data code, and tests/test_cli_defaults.py checks them against their sources
(``m23d.export.onnx_export.EXPORTERS``, ``m23d.export.quantize.OP_SETS``, ``m23d.train.config.MASK_STRATEGIES``,
``m23d.data.benchmark.RECIPES``).
"""

from __future__ import annotations

from enum import Enum

from m23d_infer.config import PNP_METHOD_NAMES, PRESETS
from m23d_infer.protocols import PROTOCOLS

#: Matcher presets (``m23d_infer.config.PRESETS``).
Preset = Enum("Preset", {name: name for name in PRESETS}, type=str)
#: PnP solvers (``MatchingConfig.pnp_method``).
PnPMethod = Enum("PnPMethod", {name: name for name in PNP_METHOD_NAMES}, type=str)
#: Evaluation protocols of ``m23d eval`` (``m23d_infer.protocols.PROTOCOLS``).
EvalProtocolName = Enum("EvalProtocolName", {name: name for name in PROTOCOLS}, type=str)


class Exporter(str, Enum):
    """torch -> ONNX exporters (``m23d.export.onnx_export.EXPORTERS``)."""

    torchscript = "torchscript"
    dynamo = "dynamo"


class QuantOps(str, Enum):
    """Operator sets with int8 weights (``m23d.export.quantize.OP_SETS``)."""

    matmul = "matmul"
    all = "all"


class MaskStrategy(str, Enum):
    """Masking strategies of training, Table V (``m23d.train.config.MASK_STRATEGIES``)."""

    none = "none"
    random = "random"
    similarity = "similarity"
    rl = "rl"
    srlm = "srlm"


class BenchMode(str, Enum):
    """``m23d bench --mode`` (``bench/runtime.py``)."""

    both = "both"
    real = "real"
    sweep = "sweep"


class Spin(str, Enum):
    """An ONNX Runtime switch in ``m23d bench`` (thread spinning, the memory arena)."""

    off = "off"
    on = "on"


class Recipe(str, Enum):
    """Benchmark recipes of ``m23d data synth-v1`` (``m23d.data.benchmark.RECIPES``)."""

    synth_v1 = "synth-v1"
    synth_v1w = "synth-v1w"
    synth_v1x = "synth-v1x"
    synth_v1y = "synth-v1y"
    synth_v1z = "synth-v1z"
    synth_v1_600 = "synth-v1-600"
    synth_v1_720 = "synth-v1-720"


def value(choice) -> str | None:
    """The plain string of an Enum choice (None stays None)."""
    return None if choice is None else str(getattr(choice, "value", choice))
