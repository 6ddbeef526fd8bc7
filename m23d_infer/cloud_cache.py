"""What a Registrar keeps of the clouds it has prepared, so that one cloud registered against many images is
voxelised, put in a neighbour pyramid and run through the graph's cloud part once.

A cloud is known by its content: a hash of its validated (N, 3) float64 points, so an array changed in place
is a new cloud. An entry holds everything ``Registrar.register`` derives from the cloud alone (stage-0
points, re-centring, pyramid, point patches) and, from its second use on, the graph's cloud part
(:mod:`m23d_infer.graph_parts`). Its arrays are made read-only. The entries of the least recently used
clouds are dropped beyond the cache's size.
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from m23d_infer.preprocess.patches import PointPatches
from m23d_infer.preprocess.pyramid import PointPyramid

__all__ = ["CLOUD_CACHE_SIZE", "CloudCache", "PreparedCloud", "cloud_key"]

#: Clouds a Registrar keeps by default. An entry holds ~7 MB at 4,600 stage-0 points (the real TUM frame: 5.6 MB of
#: pyramid and patches, 1.5 MB of the graph's cloud part), ~45 MB at the 30,000-point cap.
CLOUD_CACHE_SIZE = 4


@dataclass
class PreparedCloud:
    """A cloud as ``Registrar.register`` prepares it without a prior (every array read-only).

    Attributes:
        points0: (N0, 3) float32 stage-0 points (cloud frame, re-centred when ``centre`` is set, m).
        centre: (3,) float64 subtracted from the cloud before voxelisation, or None.
        pyramid: the neighbour pyramid (the graph's cloud inputs).
        patches: the stage-0 points grouped by node.
        features: the graph's cloud part on ``pyramid`` (name -> array), filled when the cloud is used again.
    """

    points0: np.ndarray
    centre: np.ndarray | None
    pyramid: PointPyramid
    patches: PointPatches
    features: dict | None = None

    def freeze(self) -> "PreparedCloud":
        for value in (self.points0, self.centre, *vars(self.pyramid).values(), *vars(self.patches).values()):
            _read_only(value)
        return self


def _read_only(value) -> None:
    if isinstance(value, np.ndarray):
        value.flags.writeable = False
    elif isinstance(value, (list, tuple)):
        for v in value:
            _read_only(v)


def cloud_key(points: np.ndarray, context: str = "") -> bytes:
    """A digest of (N, 3) points' shape, dtype and values and of ``context`` (what else the preparation depends on:
    the Registrar's cap, seed and configs), BLAKE2b, 16 bytes."""
    points = np.ascontiguousarray(points)
    h = hashlib.blake2b(digest_size=16)
    h.update(repr((points.shape, points.dtype.str, context)).encode())
    h.update(memoryview(points).cast("B"))
    return h.digest()


class CloudCache:
    """A thread-safe LRU map from :func:`cloud_key` to :class:`PreparedCloud` (``size`` 0: keeps nothing)."""

    def __init__(self, size: int = CLOUD_CACHE_SIZE):
        self.size = int(size)
        self._entries: OrderedDict[bytes, PreparedCloud] = OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._entries)

    def entries(self) -> list[PreparedCloud]:
        """The entries kept, least recently used first."""
        with self._lock:
            return list(self._entries.values())

    def get(self, key: bytes) -> PreparedCloud | None:
        with self._lock:
            entry = self._entries.get(key)
            if entry is not None:
                self._entries.move_to_end(key)
            return entry

    def put(self, key: bytes, entry: PreparedCloud) -> None:
        if self.size <= 0:
            return
        with self._lock:
            self._entries[key] = entry.freeze()
            self._entries.move_to_end(key)
            while len(self._entries) > self.size:
                self._entries.popitem(last=False)
