"""`m23d bench`: the runtime benchmark (per-stage timings, ORT vs eager, FLOPs, ceiling, memory)."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from m23d.cli.common import user_errors


@user_errors
def bench(
    configs: List[str] = typer.Option(["small", "paper"], "--config", help="Presets (random weights)."),
    sizes: List[str] = typer.Option(["240x320", "480x640"], "--size", help="Image sizes HxW."),
    points: List[int] = typer.Option([20000, 50000], "--points", help="Stage-0 point counts."),
    threads: List[int] = typer.Option([1, 2], "--threads", help="Thread counts."),
    runs: int = typer.Option(10, "--runs", help="Timed runs per case (after warm-up)."),
    spin: List[str] = typer.Option(["on"], "--spin", help="ONNX Runtime thread spinning: off | on (both: compare)."),
    model: Optional[Path] = typer.Option(None, "--model", help="Benchmark this ONNX model instead."),
    no_eager: bool = typer.Option(False, "--no-eager", help="Skip the PyTorch eager comparison."),
    out: Path = typer.Option(Path("bench_results.json"), "--out", help="JSON results."),
) -> None:
    """Benchmark every runtime stage; prints a table and writes JSON."""
    from m23d.bench import runtime as bench_runtime

    argv = ["--configs", *configs, "--sizes", *sizes, "--points", *map(str, points), "--threads", *map(str, threads),
            "--runs", str(runs), "--out", str(out), "--spin", *spin]
    if model is not None:
        argv += ["--model", str(model)]
    if no_eager:
        argv.append("--no-eager")
    bench_runtime.main(argv)
