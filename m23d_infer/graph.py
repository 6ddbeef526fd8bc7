"""The ONNX matcher graph: loading, metadata validation and running it with ONNX Runtime."""

from __future__ import annotations

import json
import os
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from m23d_infer import graph_io
from m23d_infer.config import FORMAT_VERSION, MatcherConfig
from m23d_infer.errors import ConfigError, InputFileError, ModelFormatError
from m23d_infer.graph_parts import LazyParts

#: Where the bundled default model lives inside the package.
DEFAULT_MODEL_PATH = Path(__file__).resolve().parent / "assets" / "m23d_lite.onnx"


@dataclass(frozen=True)
class ModelInfo:
    """What an m23d ONNX file says about itself (its ``metadata_props``)."""

    path: Path
    config: MatcherConfig
    neighbor_limits: tuple[int, ...]
    format_version: int
    provenance: dict[str, Any] = field(default_factory=dict)
    metadata: dict[str, str] = field(default_factory=dict)


def parse_metadata(metadata: Mapping[str, str], path: Path) -> ModelInfo:
    """Validate an ONNX file's m23d metadata; raise ModelFormatError naming what is wrong."""
    if graph_io.META_FORMAT not in metadata:
        raise ModelFormatError(
            f"{path} is an ONNX file without m23d metadata (no {graph_io.META_FORMAT!r} key): "
            "export the model with `m23d export CKPT`"
        )
    try:
        version = int(metadata[graph_io.META_FORMAT])
    except ValueError:
        raise ModelFormatError(f"{path}: format version {metadata[graph_io.META_FORMAT]!r} is not an integer") from None
    if version != FORMAT_VERSION:
        raise ModelFormatError(
            f"{path} has m23d format version {version}; this m23d reads version {FORMAT_VERSION}: "
            "re-export the checkpoint with this version of `m23d export`"
        )
    for key in (graph_io.META_CONFIG, graph_io.META_NEIGHBOR_LIMITS):
        if key not in metadata:
            raise ModelFormatError(f"{path}: metadata key {key!r} is missing; re-export the model")
    try:
        config = MatcherConfig.from_json(metadata[graph_io.META_CONFIG])
    except ConfigError as exc:
        raise ModelFormatError(f"{path}: {exc}") from None
    try:
        limits = tuple(int(k) for k in json.loads(metadata[graph_io.META_NEIGHBOR_LIMITS]))
        provenance = json.loads(metadata.get(graph_io.META_PROVENANCE, "{}"))
    except (ValueError, TypeError):
        raise ModelFormatError(f"{path}: neighbour limits / provenance metadata are not valid JSON") from None
    if len(limits) != config.points.num_stages or min(limits) <= 0:
        raise ModelFormatError(
            f"{path}: {len(limits)} neighbour limits {limits} for {config.points.num_stages} stages; "
            "re-export the model"
        )
    return ModelInfo(path, config, limits, version, provenance, dict(metadata))


def available_providers(requested: Sequence[str] | None = None) -> list[str]:
    """Execution providers to use: the requested ones that exist, else TensorRT/CUDA when present, then CPU."""
    import onnxruntime as ort

    have = ort.get_available_providers()
    if requested:
        missing = [p for p in requested if p not in have]
        if missing:
            raise ConfigError(f"execution providers {missing} are not available; available: {have}")
        return list(requested)
    preferred = ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"]
    return [p for p in preferred if p in have] or have


#: ONNX Runtime's intra-op thread spinning (on, ORT's default). Measured with ``m23d bench --config small
#: --size 240x320 --points 20000 --threads 1 --threads 2 --spin off --spin on`` (bench/results/spin_small.json):
#: switching it off made the graph slower (258 vs 210 ms on 2 threads, 428 vs 397 ms on 1) and did not
#: speed up the neighbour search that follows (82 vs 81 ms).
ALLOW_SPINNING = True

#: ONNX Runtime's CPU memory arena (on). Without it every intermediate tensor is a fresh allocation, and the
#: large ones (the KPConv influence tensors, ~13 MB each at stage 0) are fresh pages that fault on first touch:
#: on the real TUM frame (4,584 stage-0 points) the bundled model's graph took 155 ms with the arena off and
#: 122 ms with it on (1 thread; 105 / 76 ms on 2), for 25-40 MiB more resident memory. The arena keeps its
#: peak between calls: after calls on 16-24k-point clouds (``bench/bench_memory.py --points 20000``) the
#: process holds 973 MiB instead of 556 MiB (``Registrar(max_points=...)`` bounds it). ``memory_arena=False``
#: (or this flag) gives memory back after every call instead.
MEMORY_ARENA = True


#: Spinning for the graph's three parts (off). Run one after the other, each part's threads spun while the next
#: part and the postprocess ran: on the real TUM frame with its cloud reused (2 threads, two runs each) the image
#: part and head took 29-30 ms with spinning and 23-27 ms without, and the postprocess 153 against 112 ms.
PARTS_ALLOW_SPINNING = False


def session_options(
    num_threads: int | None = None, allow_spinning: bool | None = None, memory_arena: bool | None = None
):
    """The ``onnxruntime.SessionOptions`` of :class:`MatcherGraph`: all graph optimisations, ``num_threads``
    intra-op threads and one inter-op thread (None: ORT's default), spinning and the memory arena as given
    (None: ``ALLOW_SPINNING``, ``MEMORY_ARENA``)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.enable_cpu_mem_arena = MEMORY_ARENA if memory_arena is None else bool(memory_arena)
    options.log_severity_level = 3
    # Spinning intra-op threads busy-wait between kernels (and briefly after a run); see ALLOW_SPINNING.
    spin = ALLOW_SPINNING if allow_spinning is None else bool(allow_spinning)
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
    if num_threads is not None:
        if num_threads < 1:
            raise ConfigError(f"num_threads must be >= 1, got {num_threads}")
        options.intra_op_num_threads = int(num_threads)
        options.inter_op_num_threads = 1
    return options


class MatcherGraph:
    """An ONNX Runtime session over an exported m23d matcher.

    Thread-safe: ONNX Runtime's ``InferenceSession.run`` may be called from several threads.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        providers: Sequence[str] | None = None,
        num_threads: int | None = None,
        allow_spinning: bool | None = None,
        memory_arena: bool | None = None,
    ):
        import onnxruntime as ort

        path = Path(path)
        if path.is_dir():
            raise InputFileError(f"model file {path} is a directory, expected an .onnx file")
        if not path.is_file():
            raise InputFileError(f"model file {path} does not exist")
        options = session_options(num_threads, allow_spinning, memory_arena)
        chosen = available_providers(providers)
        try:
            self.session = ort.InferenceSession(str(path), sess_options=options, providers=chosen)
        except Exception as exc:  # ORT raises its own untyped errors for corrupt files
            raise ModelFormatError(
                f"{path} is not a loadable ONNX model ({type(exc).__name__}: {str(exc)[:200]})"
            ) from None
        meta = self.session.get_modelmeta().custom_metadata_map
        self.info = parse_metadata(meta, path)
        expected = graph_io.input_names(self.info.config.points.num_stages)
        got = [i.name for i in self.session.get_inputs()]
        if got != expected:
            raise ModelFormatError(f"{path}: graph inputs {got} differ from the m23d layout {expected}")
        outs = [o.name for o in self.session.get_outputs()]
        if tuple(outs) != graph_io.OUTPUT_NAMES:
            raise ModelFormatError(f"{path}: graph outputs {outs} differ from {list(graph_io.OUTPUT_NAMES)}")

        part_options = session_options(num_threads, PARTS_ALLOW_SPINNING, memory_arena)

        def part_session(model: bytes):
            return ort.InferenceSession(model, sess_options=part_options, providers=chosen)

        #: the graph's cloud, image and head parts, cut when first asked for (:mod:`m23d_infer.graph_parts`)
        self.parts = LazyParts(path, part_session)

    @property
    def providers(self) -> list[str]:
        return self.session.get_providers()

    def run(self, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Run the graph. ``inputs``: name -> array per graph_io; returns name -> array for OUTPUT_NAMES."""
        with self._ort_errors():
            outputs = self.session.run(list(graph_io.OUTPUT_NAMES), dict(inputs))
        return dict(zip(graph_io.OUTPUT_NAMES, outputs))

    def run_cloud(self, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray] | None:
        """The cloud part alone on the graph's cloud inputs (``image`` is ignored): the cloud's feed for
        :meth:`run_with_cloud`, or None when the graph cannot be cut (then run the whole graph)."""
        parts = self.parts.get()
        if parts is None:
            return None
        with self._ort_errors():
            return parts.run_cloud(inputs)

    def run_with_cloud(self, image: np.ndarray, cloud: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The graph's outputs from the image tensor and a cloud's feed from :meth:`run_cloud`: the same arrays,
        to the bit, as :meth:`run` on the same inputs, for the image part and the head's time only."""
        parts = self.parts.get()
        with self._ort_errors():
            return parts.run_head(cloud, parts.run_image(image))

    @contextmanager
    def _ort_errors(self):
        try:
            yield
        except MemoryError:
            raise
        except Exception as exc:  # ORT's untyped Fail/InvalidArgument/RuntimeException
            text = str(exc).strip().splitlines()
            raise ModelFormatError(
                f"{self.info.path}: ONNX Runtime could not run the graph on valid inputs "
                f"({type(exc).__name__}: {(text[-1] if text else '')[:300]}); is it an m23d model of this version?"
            ) from None


def read_model_info(path: str | os.PathLike) -> ModelInfo:
    """Read and validate an m23d ONNX file's metadata (loads it on the CPU provider)."""
    return MatcherGraph(path, providers=["CPUExecutionProvider"], num_threads=1).info
