"""Parameter count and FLOPs of the matcher for a config (used by the benchmark)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch

from m23d_infer import graph_io
from m23d_infer.config import MatcherConfig


@dataclass(frozen=True)
class Complexity:
    """Size and cost of one matcher forward pass.

    Attributes:
        config: config name.
        params: number of parameters (buffers such as kernel points excluded).
        gflops: 1e9 floating-point operations, counted by ``torch.utils.flop_counter.FlopCounterMode``
            (matmul/conv/linear only; one multiply-add = 2 FLOPs; KPConv counts as its two matmuls;
            gathers, norms and element-wise ops are not counted).
        gmacs: gflops / 2 (what thop/fvcore-style tables often call "FLOPs").
        by_module: GFLOPs per top-level module of the matcher.
        height, width, num_points: the input size counted.
        num_points_per_stage: N_i of the synthetic pyramid.
    """

    config: str
    params: int
    gflops: float
    gmacs: float
    by_module: dict
    height: int
    width: int
    num_points: int
    num_points_per_stage: tuple

    def summary(self) -> str:
        return (
            f"{self.config}: {self.params / 1e6:.2f} M params, {self.gflops:.1f} GFLOPs "
            f"({self.gmacs:.1f} GMACs) at {self.height}x{self.width}, {self.num_points} points"
        )


def count_parameters(module: torch.nn.Module) -> int:
    """Number of parameters (not buffers)."""
    return sum(p.numel() for p in module.parameters())


def model_complexity(
    cfg: MatcherConfig,
    num_points: int = 20000,
    height: int | None = None,
    width: int | None = None,
    neighbor_limits: Sequence[int] | None = None,
    seed: int = 0,
) -> Complexity:
    """Params and FLOPs of a randomly initialised matcher for ``cfg`` on a synthetic input.

    Args:
        cfg: the config; the image defaults to its native size.
        num_points: stage-0 points of the synthetic cloud (``models.example_inputs.synthetic_cloud``).
        neighbor_limits: default: calibrated on the synthetic cloud (80th percentile, capped).
    """
    from torch.utils.flop_counter import FlopCounterMode

    from .example_inputs import example_inputs
    from .matcher import build_matcher

    matcher = build_matcher(cfg).eval()
    inputs = example_inputs(cfg, height, width, num_points, neighbor_limits, seed)
    names = graph_io.input_names(cfg.points.num_stages)
    args = [torch.from_numpy(inputs[n]) for n in names]
    counter = FlopCounterMode(display=False, depth=2)
    with torch.no_grad(), counter:
        matcher(*args)
    total = counter.get_total_flops()
    by_module = {}
    for key, ops in counter.get_flop_counts().items():
        parts = key.split(".")
        if len(parts) == 2:  # "Matcher.<child>"
            by_module[parts[1]] = sum(ops.values()) / 1e9
    h, w = inputs["image"].shape[2:]
    return Complexity(
        config=cfg.name,
        params=count_parameters(matcher),
        gflops=total / 1e9,
        gmacs=total / 2e9,
        by_module=by_module,
        height=int(h),
        width=int(w),
        num_points=int(num_points),
        num_points_per_stage=tuple(len(inputs[f"points_{i}"]) for i in range(cfg.points.num_stages)),
    )
