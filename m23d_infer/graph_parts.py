"""The matcher graph cut in three by its data flow: a cloud part, an image part and the head that joins them.

Most of the graph depends on the cloud alone (on the real TUM frame the point backbone and the points' first
self-attention are ~70 % of its kernel time), so when one cloud is registered against many images its part
needs to run once (:class:`m23d_infer.registrar.Registrar`'s cloud cache). The parts are cut from the exported
ONNX file when first needed (with the ``onnx`` package) by what each node reads:

- the cloud part: every node that depends on the cloud's inputs (``points_i``, ``neighbors_i``, ...) and not on
  the image;
- the image part: every node that depends on the image and not on the cloud;
- the head: the nodes that depend on both; its inputs are the two parts' tensors it reads.

Constant nodes go with whichever part reads them. The same ONNX Runtime kernels run on the same tensors, so the
three parts give the whole graph's outputs to the bit (tests/test_graph_parts.py checks it on the bundled model).
"""

from __future__ import annotations

import threading
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from m23d_infer import graph_io
from m23d_infer.errors import ModelFormatError

__all__ = ["GraphParts", "split_model"]

IMAGE_INPUT = "image"


@dataclass(frozen=True)
class PartSpecs:
    """The three parts as serialised ONNX models with the tensor names that connect them."""

    cloud: bytes
    image: bytes
    head: bytes
    #: graph inputs of the whole model that the head reads directly (cloud inputs; fed from the cached feed)
    head_graph_inputs: tuple[str, ...]


def split_model(path: str | Path) -> PartSpecs:
    """Cut the m23d ONNX file at ``path`` into its cloud, image and head parts (see the module docstring).

    Raises ModelFormatError when the graph cannot be cut this way (a node with a sub-graph, or the image and the
    cloud never meet)."""
    import onnx
    from onnx.utils import Extractor

    model = onnx.load(str(path))
    g = model.graph
    inputs = [i.name for i in g.input]
    if IMAGE_INPUT not in inputs:
        raise ModelFormatError(f"{path}: no {IMAGE_INPUT!r} input to cut the graph at")
    depends: dict[str, frozenset] = {i.name: frozenset() for i in g.initializer}
    for name in inputs:
        depends[name] = frozenset({"image" if name == IMAGE_INPUT else "cloud"})
    parts: dict[frozenset, list] = {}
    for node in g.node:
        if any(a.type in (onnx.AttributeProto.GRAPH, onnx.AttributeProto.GRAPHS) for a in node.attribute):
            raise ModelFormatError(f"{path}: node {node.name!r} ({node.op_type}) holds a sub-graph; not cut")
        d = frozenset().union(*(depends.get(x, frozenset()) for x in node.input if x))
        for y in node.output:
            depends[y] = d
        parts.setdefault(d, []).append(node)
    both = frozenset({"image", "cloud"})
    head_nodes = parts.get(both, [])
    if not head_nodes:
        raise ModelFormatError(f"{path}: the image and the cloud never meet in the graph; not cut")
    head_reads = {x for n in head_nodes for x in n.input if x}
    outputs = list(graph_io.OUTPUT_NAMES)

    def boundary(side: str) -> list[str]:
        produced = {y for n in parts.get(frozenset({side}), []) for y in n.output}
        return sorted(t for t in produced if t in head_reads or t in outputs)

    cloud_out, image_out = boundary("cloud"), boundary("image")
    head_graph_inputs = tuple(sorted(x for x in head_reads if x in inputs))
    if IMAGE_INPUT in head_graph_inputs:
        raise ModelFormatError(f"{path}: the head reads the image itself; not cut")
    head_out = [o for o in outputs if o not in cloud_out and o not in image_out]
    extractor = Extractor(onnx.shape_inference.infer_shapes(model))
    cloud_inputs = [i for i in inputs if i != IMAGE_INPUT]

    def cut(ins, outs) -> bytes:
        return extractor.extract_model(list(ins), list(outs)).SerializeToString()

    return PartSpecs(
        cloud=cut(cloud_inputs, cloud_out),
        image=cut([IMAGE_INPUT], image_out),
        head=cut(sorted(set(cloud_out + image_out) & head_reads) + list(head_graph_inputs), head_out),
        head_graph_inputs=head_graph_inputs,
    )


class GraphParts:
    """ONNX Runtime sessions over the three parts of one m23d model (thread-safe, as :class:`MatcherGraph`).

    ``run_cloud`` gives a cloud's feed (its part's outputs, plus the graph inputs the head reads), ``run_image``
    the image's; ``run_head`` joins them into the whole graph's outputs (``graph_io.OUTPUT_NAMES``)."""

    def __init__(self, path: str | Path, make_session):
        specs = split_model(path)
        self.head_graph_inputs = specs.head_graph_inputs
        self.sessions = {name: make_session(getattr(specs, name)) for name in ("cloud", "image", "head")}
        self.names = {k: [o.name for o in s.get_outputs()] for k, s in self.sessions.items()}
        self.head_inputs = [i.name for i in self.sessions["head"].get_inputs()]

    def run_cloud(self, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The cloud part on the graph's cloud inputs -> name -> array (what ``run_head`` needs of the cloud)."""
        feed = {k: v for k, v in inputs.items() if k != IMAGE_INPUT}
        out = dict(zip(self.names["cloud"], self.sessions["cloud"].run(None, feed)))
        out.update({k: feed[k] for k in self.head_graph_inputs})
        return out

    def run_image(self, image: np.ndarray) -> dict[str, np.ndarray]:
        return dict(zip(self.names["image"], self.sessions["image"].run(None, {IMAGE_INPUT: image})))

    def run_head(self, cloud: Mapping[str, np.ndarray], image: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The whole graph's outputs from a cloud's and an image's feeds."""
        both = {**cloud, **image}
        out = dict(zip(self.names["head"], self.sessions["head"].run(None, {k: both[k] for k in self.head_inputs})))
        return {name: out[name] if name in out else both[name] for name in graph_io.OUTPUT_NAMES}


class LazyParts:
    """:class:`GraphParts` built on first use, once, under a lock (None when the graph cannot be cut)."""

    def __init__(self, path: str | Path, make_session):
        self._path, self._make = path, make_session
        self._lock = threading.Lock()
        self._parts: GraphParts | None = None
        self._tried = False

    def get(self) -> GraphParts | None:
        with self._lock:
            if not self._tried:
                self._tried = True
                try:
                    self._parts = GraphParts(self._path, self._make)
                except (ImportError, ModelFormatError) as exc:  # the whole graph still runs, as fast as before
                    warnings.warn(f"the graph's cloud part is not reused ({exc})", RuntimeWarning, stacklevel=3)
            return self._parts
