"""`m23d data ...`: synthetic scenes, pair preparation, the synth-v1 benchmark, the bundled sample."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from m23d.cli.choices import Recipe, value
from m23d.cli.common import fail, user_errors

data_app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    rich_markup_mode=None,
    help="Synthetic data, pair preparation (7-Scenes layout -> 2D3D-MATR metadata), the synth-v1 benchmark.",
)


FUSION_HELP = "How a block's depth frames become one fragment: voxel (centroids; default) or tsdf (one surface)."


def _parse_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise fail(f"--size must look like 480x640 (height x width), got {text!r}") from None
    if h < 8 or w < 8:
        raise fail(f"--size {text} is too small")
    return h, w


@data_app.command("synth", short_help="Render synthetic RGB-D sequences (7-Scenes layout).")
@user_errors
def synth(
    out: Path = typer.Argument(..., help="Output folder (7-Scenes raw layout)."),
    scenes: int = typer.Option(1, "--scenes", help="Number of scenes."),
    frames: Optional[int] = typer.Option(
        None,
        "--frames",
        help="Frames per sequence (30 fps-like spacing; default: SynthConfig.frames_per_sequence).",
        show_default=False,
    ),
    sequences: Optional[int] = typer.Option(
        None,
        "--sequences",
        help="Sequences per scene; the last one goes to TestSplit.txt (default: SynthConfig.sequences).",
        show_default=False,
    ),
    seed: int = typer.Option(0, "--seed", help="Run seed (same seed, same data)."),
    size: Optional[str] = typer.Option(
        None, "--size", help="Image size HEIGHTxWIDTH, e.g. 480x640 (default: SynthConfig's).", show_default=False
    ),
    no_shadows: bool = typer.Option(False, "--no-shadows", help="Skip the shadow rays (faster)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace scene folders that already exist."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Render synthetic indoor RGB-D sequences into OUT in the 7-Scenes raw layout."""
    from m23d.data.synth import SynthConfig, synthesize

    given = {"frames_per_sequence": frames, "sequences": sequences}
    kw = {k: v for k, v in given.items() if v is not None}
    if size is not None:
        kw["height"], kw["width"] = _parse_size(size)
    if sequences is not None and sequences < 2:
        kw["test_sequences"] = 0  # a single sequence is a training one
    cfg = SynthConfig(shadows=not no_shadows, **kw)
    info = synthesize(out, scenes, seed, cfg, progress=not quiet, overwrite=overwrite)
    typer.echo(
        f"wrote {len(info['scenes'])} scenes x {cfg.sequences} sequences x {cfg.frames_per_sequence} frames "
        f"({cfg.height}x{cfg.width}) to {out}"
    )


@data_app.command("prepare", short_help="Fuse fragments and pair them with images.")
@user_errors
def prepare_cmd(
    raw: Path = typer.Argument(..., help="A 7-Scenes-layout folder (real 7-Scenes or `m23d data synth` output)."),
    out: Path = typer.Argument(..., help="Output data root (metadata/*.pkl, fragments, paired images)."),
    frames_per_fragment: Optional[int] = typer.Option(
        None,
        "--frames-per-fragment",
        help="Depth frames fused per fragment (default: PrepareConfig's).",
        show_default=False,
    ),
    min_overlap: Optional[float] = typer.Option(
        None,
        "--min-overlap",
        help="Keep pairs with at least this overlap (default: PrepareConfig's; 7-Scenes: 0.5).",
        show_default=False,
    ),
    voxel: Optional[float] = typer.Option(
        None, "--voxel", help="Fragment voxel size (m; default: the matcher's stage-0 voxel).", show_default=False
    ),
    fusion: Optional[str] = typer.Option(None, "--fusion", help=FUSION_HELP, show_default=False),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Fuse fragments, pick image-fragment pairs by overlap, write 2D3D-MATR metadata per split."""
    from m23d.data.prepare import PrepareConfig, prepare

    given = {"frames_per_fragment": frames_per_fragment, "min_overlap": min_overlap, "voxel_size": voxel}
    given["fusion"] = fusion
    cfg = PrepareConfig(**{k: v for k, v in given.items() if v is not None})
    report = prepare(raw, out, cfg, progress=not quiet)
    typer.echo(report.summary())
    typer.echo(f"metadata in {out / 'metadata'}; report in {out / 'metadata' / 'prepare-report.json'}")


@data_app.command("synth-v1", short_help="Rebuild the synth-v1 benchmark (or a wider recipe).")
@user_errors
def synth_v1(
    out: Path = typer.Argument(..., help="Output folder of the benchmark."),
    recipe: Recipe = typer.Option(
        Recipe.synth_v1,
        "--recipe",
        metavar="RECIPE",
        help="Train/val/test scenes (the wider recipes keep synth-v1's val/test): synth-v1 "
        "(40/5/10) | synth-v1w (120/5/10) | synth-v1x (240/5/10) | synth-v1y (360/5/10) "
        "| synth-v1z (480/5/10) | synth-v1-600 (600/5/10) | synth-v1-720 (720/5/10).",
    ),
    reuse: Optional[Path] = typer.Option(
        None, "--reuse", help="A complete build (e.g. synth-v1) whose scenes this recipe shares: linked, not rendered."
    ),
    keep_raw: bool = typer.Option(False, "--keep-raw", help="Keep the raw rendered frames (OUT/raw)."),
    max_scenes_per_split: Optional[int] = typer.Option(
        None, "--max-scenes-per-split", help="Partial build for timing (not the benchmark)."
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Rebuild into a folder that holds a build."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Rebuild the fixed-seed synth-v1 benchmark (240x320), or with --recipe one with a wider train split, into OUT."""
    from m23d.data.benchmark import RECIPES, build_benchmark
    from m23d_infer.errors import ConfigError

    recipe = value(recipe)
    if recipe not in RECIPES:
        raise ConfigError(f"unknown recipe {recipe!r}; choose one of {sorted(RECIPES)}")
    info = build_benchmark(
        out,
        RECIPES[recipe],
        keep_raw=keep_raw,
        progress=not quiet,
        max_scenes_per_split=max_scenes_per_split,
        overwrite=overwrite,
        reuse=reuse,
    )
    pairs = ", ".join(f"{k} {v}" for k, v in info["pairs"].items())
    typer.echo(
        f"{info['name']}{' (partial)' if info['partial'] else ''}: pairs {pairs}; "
        f"{info['bytes'] / 1e6:.0f} MB; {info['seconds']['total']:.0f} s"
    )


@data_app.command("mix", short_help="Mix prepared datasets (links, no copies).")
@user_errors
def mix(
    out: Path = typer.Argument(..., help="Output folder (metadata/ and one link per source)."),
    source: list[str] = typer.Option(
        ..., "--source", help="NAME=FOLDER[:REPEAT], a prepared dataset; REPEAT weighs its training pairs up."
    ),
) -> None:
    """Mix prepared datasets into one: training on synthetic and real pairs at once."""
    from m23d.data.mix import MixSource, mix_datasets

    counts = mix_datasets(out, [MixSource.parse(s) for s in source])
    typer.echo(f"wrote {out}/metadata: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))


@data_app.command("real", short_help="Real RGB-D pairs: RedKitchen (train, val_kitchen), TUM fr1/rpy (val).")
@user_errors
def real(
    out: Path = typer.Argument(..., help="Output data root (metadata/{train,val,val_kitchen}.pkl, raw/, fragments)."),
    shared: Path = typer.Option(
        Path("../shared/realdata"), "--shared", help="The realdata folder (7scenes-redkitchen/, tum-fr1-rpy/)."
    ),
    frames_per_fragment: Optional[int] = typer.Option(
        None,
        "--frames-per-fragment",
        help="Converted frames fused per fragment (default: RealDataConfig's, 25).",
        show_default=False,
    ),
    images_per_fragment: Optional[int] = typer.Option(
        None, "--images-per-fragment", help="Images per block (default: RealDataConfig's, 5).", show_default=False
    ),
    max_frames: Optional[int] = typer.Option(
        None,
        "--max-frames",
        help="Convert only the first N frames of each set (a quick look; not the real data build).",
        show_default=False,
    ),
    no_val_kitchen: bool = typer.Option(
        False, "--no-val-kitchen", help="All of RedKitchen is train (no held-out tail)."
    ),
    fusion: Optional[str] = typer.Option(None, "--fusion", help=FUSION_HELP, show_default=False),
    drop_raw: bool = typer.Option(False, "--drop-raw", help="Delete OUT/raw (the converted frames) when done."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Rebuild into a folder that holds a build."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Real RGB-D pairs: 7-Scenes RedKitchen (train + a held-out val_kitchen tail) and TUM fr1/rpy (val) -> OUT."""
    from m23d.data.realdata import RealDataConfig, build_real

    given = {
        "frames_per_fragment": frames_per_fragment,
        "images_per_fragment": images_per_fragment,
        "max_frames": max_frames,
        "fusion": fusion,
    }
    cfg = RealDataConfig(val_kitchen=not no_val_kitchen, **{k: v for k, v in given.items() if v is not None})
    info = build_real(shared, out, cfg, progress=not quiet, overwrite=overwrite, keep_raw=not drop_raw)
    pairs = ", ".join(f"{k} {v}" for k, v in info["pairs"].items())
    typer.echo(f"real: pairs {pairs}; {info['seconds']['total']:.0f} s; record in {out / 'metadata' / 'realdata.json'}")


@data_app.command("own-depth", short_help="Pair every image of a split with its own depth frame.")
@user_errors
def own_depth(
    root: Path = typer.Argument(..., help="A prepared data root (holding metadata/<split>.pkl)."),
    split: list[str] = typer.Option(["train"], "--split", help="Split(s) to copy as <split>_own (repeatable)."),
    raw: Optional[Path] = typer.Option(
        None, "--raw", help="The 7-Scenes layout the pairs were prepared from (default: ROOT/raw).", show_default=False
    ),
) -> None:
    """Own-depth pairs: every frame of a split's scenes with its own depth as the cloud (metadata/<split>_own.pkl)."""
    from m23d.data.own_depth import build_own_depth
    from m23d_infer.dataset import read_metadata

    for name in split:
        path = build_own_depth(root, name, raw)
        typer.echo(f"wrote {path}: {len(read_metadata(path))} pairs")


@data_app.command("colors", short_help="Colour the fragments of real splits (for --color-pose).")
@user_errors
def colors(
    root: Path = typer.Argument(..., help="A prepared real data root (holding metadata/<split>.pkl)."),
    split: list[str] = typer.Option(["val"], "--split", help="Split(s) whose fragments to colour (repeatable)."),
    raw: Optional[Path] = typer.Option(
        None, "--raw", help="The 7-Scenes layout the pairs were prepared from (default: ROOT/raw).", show_default=False
    ),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Colour every fragment of the splits from its block's frames, never from a frame a split shows as an image
    (or its neighbours): <cloud>.colors.npy beside each cloud, read by m23d eval --color-pose."""
    from m23d.data.fragment_colors import build_fragment_colors

    info = build_fragment_colors(root, list(split), raw, progress=not quiet)
    typer.echo(
        f"coloured {info['fragments']} fragments ({100 * info['coloured_fraction']:.1f} % of their points; "
        f"{info['excluded_frames']} frames left out as images or their neighbours)"
    )


@data_app.command("sample", short_help="Render the bundled sample pair.")
@user_errors
def sample(
    out: Path = typer.Argument(Path("examples/synth-sample"), help="Output folder."),
    preview: Optional[Path] = typer.Option(None, "--preview", help="Also write the colour | depth preview PNG here."),
) -> None:
    """Render the bundled sample pair (image.png, cloud.ply, K.txt, gt_pose.txt) from a held-out seed."""
    from m23d.data.make_sample import make_sample

    info = make_sample(out, preview)
    typer.echo(
        f"wrote {out}: overlap {info['overlap']}, rotation {info['rotation_deg']} deg, {info['cloud_points']} points"
    )
