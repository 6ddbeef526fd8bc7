"""`m23d bench`: the runtime benchmark (per-stage timings, ORT vs eager, FLOPs, ceiling, memory)."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from m23d.cli.choices import BenchMode, Preset, Spin, value
from m23d.cli.common import user_errors


@user_errors
def bench(
    mode: BenchMode = typer.Option(
        BenchMode.both, "--mode", help="real: one real input through the trained model; sweep: random weights."
    ),
    image: Optional[Path] = typer.Option(None, "--image", help="Real mode: the image (with --cloud, --intrinsics)."),
    cloud: Optional[Path] = typer.Option(None, "--cloud", help="Real mode: the cloud (m)."),
    intrinsics: Optional[Path] = typer.Option(None, "--intrinsics", help="Real mode: K of the image."),
    frame: Optional[Path] = typer.Option(
        None, "--frame", help="Real mode: an RGB-D folder (default: the real TUM frame, else the sample)."
    ),
    real_points: int = typer.Option(20000, "--real-points", help="Real mode: depth pixels in a frame's cloud."),
    compare_reference: bool = typer.Option(
        False, "--compare-reference", help="Real mode: also time the reference postprocess."
    ),
    depth: Optional[Path] = typer.Option(None, "--depth", help="Real mode: the image's depth (mm PNG), with --image."),
    depth_pose: bool = typer.Option(False, "--depth-pose", help="Real mode: time the RGB-D pose (needs depth)."),
    configs: List[Preset] = typer.Option(
        [Preset("small"), Preset("paper")],
        "--config",
        metavar="PRESET",
        help=f"Presets (random weights), of {', '.join(p.value for p in Preset)}; repeatable.",
    ),
    sizes: List[str] = typer.Option(["240x320", "480x640"], "--size", help="Image sizes HxW."),
    points: List[int] = typer.Option([20000, 50000], "--points", help="Stage-0 point counts."),
    threads: List[int] = typer.Option([1, 2], "--threads", help="Thread counts."),
    runs: int = typer.Option(10, "--runs", help="Timed runs per case (after warm-up)."),
    spin: List[Spin] = typer.Option([Spin.on], "--spin", help="ONNX Runtime thread spinning (both: compare)."),
    arena: List[Spin] = typer.Option(
        [Spin.on], "--arena", help="Real mode: ONNX Runtime's CPU memory arena (both: compare)."
    ),
    malloc: List[Spin] = typer.Option(
        [Spin.on], "--malloc", help="Real mode: the Registrar's glibc malloc thresholds (both: compare)."
    ),
    same_cloud: List[Spin] = typer.Option(
        [Spin.off],
        "--same-cloud",
        help="Real mode: on = the Registrar keeps the cloud between calls (its cloud cache: new frames, one map); "
        "off = every call prepares it (both: compare).",
    ),
    model: Optional[Path] = typer.Option(None, "--model", help="Benchmark this ONNX model instead."),
    no_eager: bool = typer.Option(False, "--no-eager", help="Skip the PyTorch eager comparison."),
    out: Path = typer.Option(Path("bench_results.json"), "--out", help="JSON results."),
) -> None:
    """Benchmark every runtime stage; prints a table and writes JSON."""
    from m23d.bench import runtime as bench_runtime

    argv = [
        "--mode",
        value(mode),
        "--real-points",
        str(real_points),
        "--configs",
        *map(value, configs),
        "--sizes",
        *sizes,
        "--points",
        *map(str, points),
        "--threads",
        *map(str, threads),
        "--runs",
        str(runs),
        "--out",
        str(out),
        "--spin",
        *map(value, spin),
        "--arena",
        *map(value, arena),
        "--malloc",
        *map(value, malloc),
        "--same-cloud",
        *map(value, same_cloud),
    ]
    paths = (
        ("--image", image),
        ("--cloud", cloud),
        ("--intrinsics", intrinsics),
        ("--frame", frame),
        ("--depth", depth),
    )
    for flag, path in paths:
        if path is not None:
            argv += [flag, str(path)]
    if compare_reference:
        argv.append("--compare-reference")
    if depth_pose:
        argv.append("--depth-pose")
    if model is not None:
        argv += ["--model", str(model)]
    if no_eager:
        argv.append("--no-eager")
    bench_runtime.main(argv)
