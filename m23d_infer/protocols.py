"""Evaluation protocols: what :func:`m23d_infer.evaluate.evaluate` does to each pair before registering it.

* ``near`` (default): the pair as stored, the cloud in the frame of one of its own depth frames, near the
  image's camera (the paper's protocol). Nothing is changed and the registrar gets no prior.
* ``any``: the cloud under a random rigid transform ``G`` (``p' = R_G p + t_G``: a rotation by an angle drawn
  uniformly in ``[0, any_rotation_deg]`` about a uniformly random axis, then a translation of a length drawn
  uniformly in ``[0, any_translation_m]`` in a uniformly random direction); the ground truth becomes
  ``T_gt @ G^-1``. The registrar gets no prior: the cloud's frame is unknown, as for a user's scan or map.
  With ``search``, the registrar searches the cloud's frame (``register(..., search=True)``,
  :mod:`m23d_infer.hypotheses`); with ``up_known`` too, it is told the up axis: the image's up (the camera's
  -y) expressed in the moved cloud's frame, as a gravity-aligned map and an IMU would give it, leaving only the
  heading and the position unknown.
* ``prior``: the stored pair, and the registrar gets a prior ``T_init`` (``register(..., T_init=...)``) that is
  the ground truth perturbed by exactly ``prior_rotation_deg`` (the angle of ``R_init R_gt^T``, about a
  uniformly random axis) and ``prior_translation_m`` (the distance between the two camera centres, in a
  uniformly random direction).

Every draw is seeded by ``seed`` and the pair's own name (scene, image and cloud files), so a pair gets the
same transform in every run, in any subsample (``--every``, ``--limit``) and on any worker.

The metrics are computed by the same code for every protocol, against the transformed ground truth and cloud.
RMSE (hence RR), IR and RRE do not depend on the cloud's frame; RTE (``||t_est - t_gt||``) does, so the
RTE of ``any`` is not comparable with that of ``near``.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from m23d_infer.errors import ConfigError
from m23d_infer.hypotheses import IMAGE_UP
from m23d_infer.prior import axis_angle_matrix, camera_centre

__all__ = ["PROTOCOLS", "EvalProtocol", "ProtocolPair", "random_rigid_transform", "perturb_pose", "invert"]

#: The names of ``m23d eval --protocol``.
PROTOCOLS = ("near", "any", "prior")


@dataclass(frozen=True)
class ProtocolPair:
    """What a protocol makes of one pair: the cloud to register, its ground truth, the prior (or None), the
    rigid transform applied to the cloud (identity but for ``any``), and the frame search's arguments."""

    cloud: np.ndarray
    T_gt: np.ndarray
    T_init: np.ndarray | None
    G: np.ndarray
    search: bool = False
    up: np.ndarray | None = None

    def register_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of ``Registrar.register`` beyond image, cloud, K and depth."""
        if self.T_init is not None:
            return {"T_init": self.T_init}
        return {"search": True, "up": self.up} if self.search else {}


@dataclass(frozen=True)
class EvalProtocol:
    """One protocol and its sizes (see the module docstring); ``EvalProtocol()`` is ``near``."""

    name: str = "near"
    seed: int = 0
    any_rotation_deg: float = 180.0
    any_translation_m: float = 2.0
    prior_rotation_deg: float = 15.0
    prior_translation_m: float = 0.5
    search: bool = False
    up_known: bool = False

    def __post_init__(self) -> None:
        if self.name not in PROTOCOLS:
            raise ConfigError(f"unknown protocol {self.name!r}; choose one of {list(PROTOCOLS)}")
        if (self.search or self.up_known) and self.name != "any":
            raise ConfigError("search and up_known belong to the any protocol (--protocol any)")
        if self.up_known and not self.search:
            raise ConfigError("up_known tells the frame search the up axis: it needs search")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ConfigError(f"the protocol seed must be a non-negative integer, got {self.seed!r}")
        for name, high in (
            ("any_rotation_deg", 180.0),
            ("prior_rotation_deg", 180.0),
            ("any_translation_m", math.inf),
            ("prior_translation_m", math.inf),
        ):
            v = getattr(self, name)
            if (
                isinstance(v, bool)
                or not isinstance(v, (int, float, np.integer, np.floating))
                or not 0 <= v <= high
                or not math.isfinite(v)
            ):
                raise ConfigError(f"protocol setting {name} must be a finite number in [0, {high:g}], got {v!r}")

    def to_dict(self) -> dict[str, Any]:
        """The protocol as the eval report records it: its name, seed and the sizes it uses."""
        d = asdict(self)
        if self.name == "near":
            return {"name": "near"}
        keep = ("any_", "search", "up_known") if self.name == "any" else ("prior_",)
        return {k: v for k, v in d.items() if k in ("name", "seed") or k.startswith(keep)}

    def rng(self, key: str) -> np.random.Generator:
        """The generator of the pair named ``key`` (the same in every process and run)."""
        return np.random.default_rng([int(self.seed), zlib.crc32(key.encode("utf-8"))])

    def apply(self, cloud: np.ndarray, T_gt: np.ndarray, key: str) -> ProtocolPair:
        """The pair (cloud (N, 3), ground-truth T_cam_from_cloud 4x4) under this protocol; ``key`` names it.

        ``near`` returns the very arrays it was given."""
        if self.name == "near":
            return ProtocolPair(cloud, T_gt, None, np.eye(4))
        T_gt = np.asarray(T_gt, np.float64)
        rng = self.rng(key)
        if self.name == "any":
            G = random_rigid_transform(rng, self.any_rotation_deg, self.any_translation_m)
            moved = np.asarray(cloud, np.float64) @ G[:3, :3].T + G[:3, 3]
            T_moved = T_gt @ invert(G)
            up = T_moved[:3, :3].T @ np.array(IMAGE_UP) if self.up_known else None
            return ProtocolPair(moved, T_moved, None, G, self.search, up)
        return ProtocolPair(
            cloud, T_gt, perturb_pose(T_gt, self.prior_rotation_deg, self.prior_translation_m, rng), np.eye(4)
        )


def _unit(rng: np.random.Generator) -> np.ndarray:
    while True:
        v = rng.normal(size=3)
        n = float(np.linalg.norm(v))
        if n > 1e-9:
            return v / n


def random_rigid_transform(rng: np.random.Generator, max_rotation_deg: float, max_translation_m: float) -> np.ndarray:
    """A 4x4 rigid transform: a rotation by U(0, max_rotation_deg) about a random axis, a translation of length
    U(0, max_translation_m) in a random direction."""
    G = np.eye(4)
    G[:3, :3] = axis_angle_matrix(_unit(rng), rng.uniform(0.0, max_rotation_deg))
    G[:3, 3] = _unit(rng) * rng.uniform(0.0, max_translation_m)
    return G


def perturb_pose(T: np.ndarray, rotation_deg: float, translation_m: float, rng: np.random.Generator) -> np.ndarray:
    """``T`` (camera-from-cloud) with its orientation turned by exactly ``rotation_deg`` about a random axis
    and its camera centre moved by exactly ``translation_m`` in a random direction."""
    T = np.asarray(T, np.float64)
    R = axis_angle_matrix(_unit(rng), rotation_deg) @ T[:3, :3]
    c = camera_centre(T) + _unit(rng) * float(translation_m)
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = -R @ c
    return out


def invert(T: np.ndarray) -> np.ndarray:
    """The inverse of a 4x4 rigid transform."""
    T = np.asarray(T, np.float64)
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out
