"""`m23d eval METADATA --model M`: the published metrics over a metadata split."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from m23d.cli.common import user_errors


@user_errors
def eval_command(
    metadata: Path = typer.Argument(..., help="2D3D-MATR metadata pickle of a split (e.g. data/synth-v1/metadata/test.pkl)."),
    model: Optional[Path] = typer.Option(None, "--model", "-m", help="m23d ONNX model (default: the bundled one)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Write per-pair results and the summary as JSON here."),
    pairs: bool = typer.Option(True, "--pairs/--summary-only", help="With --out: include the per-pair records (default) or only the summary."),
    depth: bool = typer.Option(False, "--depth/--no-depth", help="Give the registrar the image's depth (default: no)."),
    root: Optional[Path] = typer.Option(None, "--root", help="Data root (default: next to the metadata)."),
    limit: Optional[int] = typer.Option(None, "--limit", help="Only the first N pairs."),
    every: int = typer.Option(1, "--every", help="Only every K-th pair (an even subsample of all scenes)."),
    threads: Optional[int] = typer.Option(None, "--threads", help="ONNX Runtime intra-op threads."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Register every pair of a split and print IR / FMR / RR / RRE / RTE per scene and their mean."""
    from m23d_infer.dataset import check_files, metadata_root, read_metadata, subsample
    from m23d_infer.evaluate import evaluate

    # check the split first: a missing file is reported before the model is loaded
    entries = subsample(read_metadata(metadata), every, limit)
    check_files(entries, root if root is not None else metadata_root(metadata))

    from m23d_infer.registrar import Registrar

    registrar = Registrar(model=model, num_threads=threads)
    report = evaluate(metadata, registrar, out_json=out, progress=not quiet, use_depth=depth, root=root, limit=limit,
                      every=every, out_pairs=pairs)
    typer.echo(report.table())
    if out is not None:
        typer.echo(f"{'per-pair results' if pairs else 'summary'} in {out}")
