"""`m23d register-batch MANIFEST -o results.jsonl`: many pairs, resumable, in this process or on Ray."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from m23d.cli.common import fail, user_errors


def make_engine(
    model: Optional[Path],
    threads: Optional[int],
    seed: int,
    workers: Optional[int],
    address: Optional[str],
    depth_pose: bool = False,
    color_pose: bool = False,
    cloud_colors: bool = False,
):
    """The engine the options ask for: sequential (neither --workers nor --address) or Ray."""
    from m23d_infer.batch import RegistrarSpec, SequentialEngine

    if model is not None and not model.is_file() and address is None:  # on a cluster the workers' file system decides
        from m23d_infer.errors import InputFileError

        raise InputFileError(f"model file {model} does not exist")
    spec = RegistrarSpec(
        model=None if model is None else str(model.resolve() if address is None else model),
        num_threads=threads,
        seed=seed,
        depth_pose=depth_pose,
        color_pose=color_pose,
        cloud_colors=cloud_colors,
    )
    if workers is None and address is None:
        return SequentialEngine(spec)
    from m23d.scale import RayEngine

    return RayEngine(spec, workers=workers, address=address, threads=threads)


@user_errors
def register_batch_command(
    manifest: Path = typer.Argument(
        ...,
        help="CSV or JSONL (image, cloud, intrinsics[, id, depth, depth_scale, init_pose]), or a metadata .pkl.",
    ),
    out: Path = typer.Option(..., "--out", "-o", help="JSONL results, one line per pair; an existing file is resumed."),
    model: Optional[Path] = typer.Option(None, "--model", "-m", help="m23d ONNX model (default: the bundled one)."),
    workers: Optional[int] = typer.Option(
        None, "--workers", help="Run N Ray workers on a local Ray instance (needs m23d[scale])."
    ),
    address: Optional[str] = typer.Option(
        None, "--address", help="Attach to this Ray cluster (e.g. auto); paths must be readable by its workers."
    ),
    threads: Optional[int] = typer.Option(
        None, "--threads", help="ONNX Runtime threads per worker (default: cores // workers)."
    ),
    seed: int = typer.Option(0, "--seed", help="RANSAC seed."),
    depth: bool = typer.Option(True, "--depth/--no-depth", help="Pass the depth maps the manifest names."),
    depth_scale: float = typer.Option(1000.0, "--depth-scale", help="Depth units per metre where a row gives none."),
    depth_pose: bool = typer.Option(
        False, "--depth-pose", help="The RGB-D pose of every pair (its depth registered to the cloud; needs --depth)."
    ),
    color_pose: bool = typer.Option(
        False, "--color-pose", help="The colour pose of every pair (each cloud must be a coloured PLY)."
    ),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Register every pair of MANIFEST, streaming one JSON line per pair to --out (the keys of `register --json`
    plus id, error and warnings). A failed pair records its error; a rerun skips the ids already in --out."""
    from m23d_infer.batch import read_manifest, register_batch

    if depth_pose and not depth:
        raise fail("--depth-pose registers each pair's depth to its cloud: drop --no-depth")
    items = read_manifest(manifest, use_depth=depth, depth_scale=depth_scale)
    with make_engine(model, threads, seed, workers, address, depth_pose, color_pose) as engine:
        summary = register_batch(items, out, engine, progress=not quiet)
    typer.echo(summary.line(), err=True)
    typer.echo(f"results in {out}", err=True)
