"""`m23d eval METADATA --model M`: the published metrics over a metadata split."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from m23d.cli.choices import EvalProtocolName, value
from m23d.cli.common import fail, user_errors
from m23d_infer.protocols import EvalProtocol

#: The protocol sizes' defaults (one source: m23d_infer.protocols.EvalProtocol).
_P = EvalProtocol()
PROTOCOL_HELP = (
    "near: the pairs as stored (default, the paper's protocol); any: every cloud under a seeded random rigid "
    "transform (ground truth updated), no prior; prior: the registrar gets a seeded perturbation of the ground "
    "truth (sizes: the prior options) as a pose prior."
)


@user_errors
def eval_command(
    metadata: Path = typer.Argument(
        ..., help="2D3D-MATR metadata pickle of a split (e.g. data/synth-v1/metadata/test.pkl)."
    ),
    model: Optional[Path] = typer.Option(None, "--model", "-m", help="m23d ONNX model (default: the bundled one)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Write per-pair results and the summary as JSON here."),
    pairs: bool = typer.Option(
        True, "--pairs/--summary-only", help="With --out: include the per-pair records (default) or only the summary."
    ),
    depth: bool = typer.Option(False, "--depth/--no-depth", help="Give the registrar the image's depth (default: no)."),
    depth_pose: bool = typer.Option(
        False, "--depth-pose", help="The RGB-D pose: register the image's depth to the cloud (implies --depth)."
    ),
    color_pose: bool = typer.Option(
        False,
        "--color-pose",
        help="The colour pose: match the image to renderings of the coloured cloud (colours from m23d data colors).",
    ),
    cloud_colors: bool = typer.Option(
        False,
        "--cloud-colors",
        help="Pass the clouds' colours (m23d data colors) without --color-pose too: --depth-pose ends with a "
        "coloured ICP.",
    ),
    root: Optional[Path] = typer.Option(None, "--root", help="Data root (default: next to the metadata)."),
    limit: Optional[int] = typer.Option(None, "--limit", help="Only the first N pairs."),
    every: int = typer.Option(1, "--every", help="Only every K-th pair (an even subsample of all scenes)."),
    threads: Optional[int] = typer.Option(None, "--threads", help="ONNX Runtime intra-op threads."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Register on N local Ray workers (same metrics)."),
    address: Optional[str] = typer.Option(None, "--address", help="Register on the workers of this Ray cluster."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
    protocol: EvalProtocolName = typer.Option("near", "--protocol", help=PROTOCOL_HELP),
    protocol_seed: int = typer.Option(0, "--protocol-seed", help="Seed of the any/prior draws (per pair)."),
    any_rotation_deg: Optional[float] = typer.Option(
        None, "--any-rotation-deg", help=f"any: rotations up to this angle (default {_P.any_rotation_deg:g})."
    ),
    any_translation_m: Optional[float] = typer.Option(
        None, "--any-translation-m", help=f"any: translations up to this length, m (default {_P.any_translation_m:g})."
    ),
    prior_rotation_deg: Optional[float] = typer.Option(
        None, "--prior-rotation-deg", help=f"prior: its rotation error, degrees (default {_P.prior_rotation_deg:g})."
    ),
    prior_translation_m: Optional[float] = typer.Option(
        None,
        "--prior-translation-m",
        help=f"prior: its camera-centre error, m (default {_P.prior_translation_m:g}).",
    ),
    search: bool = typer.Option(False, "--search", help="any: the registrar searches the cloud's frame."),
    up_known: bool = typer.Option(
        False, "--up-known", help="any --search: tell it the image's up in the moved cloud's frame (IMU-like)."
    ),
) -> None:
    """Register every pair of a split and print IR / FMR / RR / RRE / RTE per scene and their mean."""
    chosen = make_protocol(
        value(protocol),
        protocol_seed,
        any_rotation_deg=any_rotation_deg,
        any_translation_m=any_translation_m,
        prior_rotation_deg=prior_rotation_deg,
        prior_translation_m=prior_translation_m,
        flags={"search": search, "up_known": up_known},
    )
    if depth_pose and search:
        raise fail("--depth-pose finds the cloud's frame by itself (a global registration): drop --search")
    from m23d_infer.dataset import check_files, metadata_root, read_metadata, subsample
    from m23d_infer.evaluate import evaluate

    # check the split first: a missing file is reported before the model is loaded
    entries = subsample(read_metadata(metadata), every, limit)
    check_files(entries, root if root is not None else metadata_root(metadata))

    from m23d_infer.registrar import Registrar

    options = dict(
        out_json=out,
        progress=not quiet,
        use_depth=depth,
        root=root,
        limit=limit,
        every=every,
        out_pairs=pairs,
        protocol=chosen,
    )
    if workers is not None or address is not None:  # registered by Ray workers, scored here by evaluate() itself
        from m23d.cli.batch_cmd import make_engine
        from m23d_infer.batch import evaluate_batch

        with make_engine(model, threads, 0, workers, address, depth_pose, color_pose, cloud_colors) as engine:
            report = evaluate_batch(
                metadata, engine, depth_pose=depth_pose, color_pose=color_pose, cloud_colors=cloud_colors, **options
            )
    else:
        report = evaluate(
            metadata,
            Registrar(model=model, num_threads=threads),
            depth_pose=depth_pose,
            color_pose=color_pose,
            cloud_colors=cloud_colors,
            **options,
        )
    if chosen.name != "near":
        sizes = ", ".join(f"{k} {v}" for k, v in chosen.to_dict().items() if k != "name")
        typer.echo(f"protocol {chosen.name}: {sizes}")
    typer.echo(report.table())
    if out is not None:
        typer.echo(f"{'per-pair results' if pairs else 'summary'} in {out}")


def make_protocol(name: str, seed: int, flags: dict[str, bool] | None = None, **sizes: Optional[float]) -> EvalProtocol:
    """The EvalProtocol of the options; a size given for another protocol than ``name`` is a user error, and so
    is a flag (``search``, ``up_known``) outside ``any``."""
    for option, size in sizes.items():
        if size is not None and not option.startswith(f"{name}_"):
            flag = "--" + option.replace("_", "-")
            raise fail(f"{flag} sizes the {option.split('_')[0]!r} protocol; add --protocol {option.split('_')[0]}")
    on = {k: True for k, v in (flags or {}).items() if v}
    if on and name != "any":
        raise fail(f"{', '.join('--' + k.replace('_', '-') for k in on)}: only with --protocol any")
    if on.get("up_known") and not on.get("search"):
        raise fail("--up-known tells the frame search the up axis: add --search")
    return EvalProtocol(name=name, seed=seed, **{k: float(v) for k, v in sizes.items() if v is not None}, **on)
