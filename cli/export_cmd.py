"""``m23d export``: checkpoint -> verified ONNX model (registered by cli/app.py).

torch is imported inside the command only, so ``m23d --help`` and the
runtime commands work without it.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from m23d.cli.choices import Exporter, PnPMethod, QuantOps, value
from m23d.cli.common import fail, refuse_existing, user_errors


@user_errors
def export(
    ckpt: Path = typer.Argument(
        ...,
        help="Checkpoint written by training (m23d.models.save_checkpoint), or an m23d .onnx model to copy "
        "with new --set matching settings (metadata only, no re-export).",
    ),
    output: Optional[Path] = typer.Option(
        None,
        "-o",
        "--output",
        help="ONNX file to write (default: CKPT with the suffix .onnx, beside it).",
        show_default=False,
    ),
    force: bool = typer.Option(False, "--force", help="Replace the output file if it exists."),
    verify: bool = typer.Option(
        True, "--verify/--no-verify", help="Compare ONNX Runtime with PyTorch at two image and two cloud sizes."
    ),
    opset: Optional[int] = typer.Option(
        None,
        "--opset",
        help="ONNX opset (default: 17 for the TorchScript exporter, 18 for dynamo).",
        show_default=False,
    ),
    exporter: Optional[Exporter] = typer.Option(
        None, "--exporter", help="torch exporter (default: torchscript).", show_default=False
    ),
    pnp_method: Optional[PnPMethod] = typer.Option(
        None,
        "--pnp-method",
        metavar="METHOD",
        show_default=False,
        help="PnP solver to store (same as --set pnp_method=...): " + " | ".join(m.value for m in PnPMethod) + ".",
    ),
    settings: Optional[List[str]] = typer.Option(
        None,
        "--set",
        metavar="FIELD=VALUE",
        help="A runtime matching setting (MatchingConfig field, e.g. fine_topk=2 from bench/tune_matching.py) to "
        "store instead of the checkpoint's; repeatable.",
        show_default=False,
    ),
) -> None:
    """Export a matcher checkpoint to ONNX with m23d metadata; print the verification table.

    The model gets the acceptance rule the checkpoint carries (stored by bench/calibrate_acceptance.py
    --write-checkpoint); without one, a warning on stderr names the rule it gets.
    """
    from m23d_infer.config import parse_matching_settings
    from m23d_infer.errors import ConfigError, InputFileError, M23DError

    try:
        from m23d.export import copy_with_matching
        from m23d.export.metadata import check_output_path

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
        if pnp_method is not None:
            matching["pnp_method"] = value(pnp_method)
        if ckpt.suffix == ".onnx":
            if not matching:
                raise ConfigError(
                    f"{ckpt} is already an ONNX model: give --set FIELD=VALUE to copy it with new settings"
                )
            if output is None:
                raise ConfigError(f"{ckpt} is an ONNX model: name its copy with -o OUT.onnx")
            check_output_path(output, ckpt)
            refuse_existing(output, force)
            copy_with_matching(ckpt, output, matching)
            typer.echo(f"wrote {output}: {ckpt.name} with " + ", ".join(f"{k}={v}" for k, v in matching.items()))
            return
        if not ckpt.is_file():
            raise InputFileError(f"checkpoint {ckpt} does not exist" if not ckpt.exists() else f"{ckpt} is not a file")
        if output is None:
            output = ckpt.with_suffix(".onnx")
        check_output_path(output, ckpt)
        refuse_existing(output, force)
        report = export_checkpoint(
            ckpt,
            output,
            verify=verify,
            opset=opset,
            exporter=value(exporter),
            log=lambda m: typer.echo(m, err=True),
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
    ops: Optional[QuantOps] = typer.Option(
        None,
        "--ops",
        help="Operators with int8 weights: matmul (MatMul, Gemm; the default) or all (+ Conv).",
        show_default=False,
    ),
    force: bool = typer.Option(False, "--force", help="Replace the output file if it exists."),
) -> None:
    """Write an int8 (ONNX Runtime dynamic quantisation) copy of a model; see docs/BENCHMARKS.md "Precision modes"."""
    from m23d.export.metadata import check_output_path
    from m23d.export.quantize import DEFAULT_OPS, quantize_model

    check_output_path(output, model)  # "the file it is made from" before "it exists"
    refuse_existing(output, force)
    typer.echo(quantize_model(model, output, ops=value(ops) or DEFAULT_OPS).summary())
