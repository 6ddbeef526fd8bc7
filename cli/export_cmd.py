"""``m23d export``: checkpoint -> verified ONNX model (registered by cli/app.py).

torch is imported inside the command only, so ``m23d --help`` and the
runtime commands work without it.
"""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from m23d.cli.common import fail, user_errors


@user_errors
def export(
    ckpt: Path = typer.Argument(
        ..., help="Checkpoint written by training (m23d.models.save_checkpoint), or an m23d .onnx model to copy "
        "with new --set matching settings (metadata only, no re-export)."
    ),
    output: Path = typer.Option(Path("model.onnx"), "-o", "--output", help="ONNX file to write."),
    verify: bool = typer.Option(
        True, "--verify/--no-verify", help="Compare ONNX Runtime with PyTorch at two image and two cloud sizes."
    ),
    opset: Optional[int] = typer.Option(
        None, "--opset", help="ONNX opset (default: 17 for the TorchScript exporter, 18 for dynamo).", show_default=False
    ),
    exporter: Optional[str] = typer.Option(
        None, "--exporter", help="'torchscript' (default) or 'dynamo'.", show_default=False
    ),
    settings: Optional[List[str]] = typer.Option(
        None, "--set", metavar="FIELD=VALUE",
        help="A runtime matching setting (MatchingConfig field, e.g. fine_topk=2 from bench/tune_matching.py) to "
        "store instead of the checkpoint's; repeatable.", show_default=False,
    ),
) -> None:
    """Export a matcher checkpoint to ONNX with m23d metadata; print the verification table."""
    from m23d_infer.config import parse_matching_settings
    from m23d_infer.errors import ConfigError, M23DError

    try:
        from m23d.export import copy_with_matching
        if ckpt.suffix != ".onnx":
            from m23d.export import export_checkpoint
    except ImportError as exc:  # torch/onnx missing
        raise fail(f"`m23d export` needs torch and onnx (pip install 'm23d[export]'): {exc}") from None
    try:
        matching = {}
        for name, values in parse_matching_settings(settings or []).items():
            if len(values) != 1:
                raise ConfigError(f"--set {name}: give one value (a grid of values is for bench/tune_matching.py)")
            matching[name] = values[0]
        if ckpt.suffix == ".onnx":
            if not matching:
                raise ConfigError(f"{ckpt} is already an ONNX model: give --set FIELD=VALUE to copy it with new settings")
            copy_with_matching(ckpt, output, matching)
            typer.echo(f"wrote {output}: {ckpt.name} with " + ", ".join(f"{k}={v}" for k, v in matching.items()))
            return
        report = export_checkpoint(
            ckpt, output, verify=verify, opset=opset, exporter=exporter, log=lambda m: typer.echo(m, err=True),
            matching=matching,
        )
    except M23DError as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise fail(first) from None
    typer.echo(report.table())


@user_errors
def quantize(
    model: Path = typer.Argument(..., help="An fp32 m23d ONNX model (written by `m23d export`)."),
    output: Path = typer.Option(..., "-o", "--output", help="int8 ONNX file to write."),
    ops: Optional[str] = typer.Option(
        None, "--ops", help="Operators with int8 weights: 'matmul' (MatMul, Gemm; the default) or 'all' (+ Conv).",
        show_default=False,
    ),
) -> None:
    """Write an int8 (ONNX Runtime dynamic quantisation) copy of a model; see README "Precision modes"."""
    from m23d.export.quantize import DEFAULT_OPS, quantize_model

    typer.echo(quantize_model(model, output, ops=ops or DEFAULT_OPS).summary())
