"""The `m23d` command line: register, info, export, quantize, train, eval, data, bench."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from m23d.cli.common import fail, user_errors

# rich_markup_mode=None: click's plain help, which wraps the help texts and never cuts an option name short at
# 80 columns (typer's rich tables do, e.g. `--rl-warmup-epo…`); tests/test_cli_defaults.py checks every command.
app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    rich_markup_mode=None,
    help="Register camera images to point clouds (M23D).",
)

#: What the picture of `m23d register --overlay` shows (m23d_infer.overlay.draw_overlay).
OVERLAY_HELP = (
    "Also write a picture of the result here (.png/.jpg): the image, dimmed; the cloud projected with the "
    "estimated pose, coloured by depth (red near, through yellow and green, to blue far); the inlier matches as "
    "green dots; at the top left, success or the failure reason and inliers/correspondences. Without a pose: "
    "the dimmed image and the reason only."
)


#: What `m23d register --init-pose` does with the prior (m23d_infer.prior).
INIT_POSE_HELP = (
    "A pose prior: a 4x4 T_cam_from_cloud guess as text (x_cam = R p + t, like the output's). The cloud is "
    "cropped to the prior's view (a room- or building-scale map in any frame becomes the part the camera sees) "
    "and the result says how far it moved from the prior. A camera pose in the cloud (cloud-from-camera, e.g. "
    "a 7-Scenes pose.txt) must be inverted first."
)


#: What `m23d register --search` does (m23d_infer.hypotheses).
SEARCH_HELP = (
    "The cloud's frame is unknown (a scan or map in its own frame, no prior): try guesses of the camera's "
    "heading about --up (about each axis without it; 6x the time), the cloud's centre ahead of the camera, "
    "and keep the best-supported pose. Costs one registration per guess; with --color-pose the guesses are "
    "the colour search's start cameras, in one pass (not with --time-budget)."
)


def _package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("m23d")
    except PackageNotFoundError:
        return "unknown (not installed; pip install -e .)"


def _print_version(show: bool) -> None:
    if show:
        typer.echo(f"m23d {_package_version()}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_print_version, is_eager=True, help="Print the m23d version and exit."
    ),
) -> None:
    pass


def _parse_distortion(text: Optional[str]):
    """'k1,k2,p1,p2[,k3...]' -> checked (n,) float64 coefficients (m23d_infer's own check), or None."""
    if text is None:
        return None
    from m23d_infer.preprocess.validate import validate_distortion

    try:
        values = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise fail(f"--distortion must be numbers like 'k1,k2,p1,p2[,k3]', got {text!r}") from None
    return validate_distortion(values)


def _check_overlay_path(path: Path) -> None:
    """Refuse an overlay path OpenCV cannot write before the registration runs, not after it."""
    import cv2

    if not cv2.haveImageWriter(str(path)):
        raise fail(
            f"--overlay {path}: OpenCV cannot write a picture with the extension {path.suffix!r}; use .png or .jpg"
        )


@app.command(short_help="Estimate the camera pose of an image in a cloud.")
@user_errors
def register(
    image: Path = typer.Argument(..., help="Image file (png/jpg)."),
    cloud: Path = typer.Argument(..., help="Point cloud (ply, pcd, xyz, npy), metres."),
    intrinsics: Path = typer.Option(..., "--intrinsics", "-k", help="3x3 K as text, or an Open3D camera JSON."),
    model: Optional[Path] = typer.Option(None, "--model", "-m", help="m23d ONNX model (default: the bundled one)."),
    depth: Optional[Path] = typer.Option(None, "--depth", help="Optional depth PNG of the image."),
    depth_scale: float = typer.Option(1000.0, "--depth-scale", help="Depth units per metre (1000 = mm)."),
    depth_pose: bool = typer.Option(
        False,
        "--depth-pose",
        help="With --depth: the RGB-D pose (the depth registered to the cloud, FPFH + ICP; with a coloured cloud "
        "it ends with a coloured ICP).",
    ),
    color_icp: bool = typer.Option(
        True,
        "--color-icp/--no-color-icp",
        help="With --depth-pose and a coloured cloud: end with the coloured ICP (default). Turn it off when the depth "
        "is not registered to the image (7-Scenes).",
    ),
    color_pose: bool = typer.Option(
        False,
        "--color-pose",
        help="The cloud's colours: match the image to renderings of the coloured cloud (XFeat keypoints + PnP); "
        "with --depth-pose too, the RGB-D pose is accepted only where the two agree.",
    ),
    distortion: Optional[str] = typer.Option(
        None, "--distortion", help="OpenCV distortion coefficients 'k1,k2,p1,p2[,k3]'."
    ),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the JSON result here."),
    overlay: Optional[Path] = typer.Option(None, "--overlay", help=OVERLAY_HELP),
    threads: Optional[int] = typer.Option(None, "--threads", help="ONNX Runtime intra-op threads."),
    seed: int = typer.Option(0, "--seed", help="RANSAC seed."),
    init_pose: Optional[Path] = typer.Option(None, "--init-pose", help=INIT_POSE_HELP),
    prior_margin_deg: Optional[float] = typer.Option(
        None,
        "--prior-margin-deg",
        help="With --init-pose: widen its view by this many degrees past each image edge (default: the model's).",
    ),
    prior_max_range: Optional[float] = typer.Option(
        None,
        "--prior-max-range",
        help="With --init-pose: keep the points up to this many metres from its camera (default: the model's).",
    ),
    search: bool = typer.Option(False, "--search", help=SEARCH_HELP),
    up: Optional[str] = typer.Option(
        None, "--up", help="With --search: the cloud's up axis, x|y|z|-x|-y|-z (e.g. z for a gravity-aligned map)."
    ),
    headings: Optional[int] = typer.Option(
        None, "--headings", help="With --search: headings tried per up axis (default: the model's)."
    ),
    time_budget: Optional[float] = typer.Option(
        None, "--time-budget", help="With --search: stop trying guesses after this many seconds."
    ),
) -> None:
    """Estimate the camera pose T_cam_from_cloud of IMAGE in the frame of CLOUD; prints JSON."""
    import warnings

    from m23d_infer import Registrar
    from m23d_infer.errors import IntrinsicsError
    from m23d_infer.io.readers import read_camera, read_cloud, read_cloud_colors, read_depth, read_image, read_pose

    dist = _parse_distortion(distortion)
    if overlay is not None:
        _check_overlay_path(overlay)
    img = read_image(image)
    pts = read_cloud(cloud)
    K, camera_hw = read_camera(intrinsics)
    if camera_hw is not None and min(camera_hw) > 0 and tuple(camera_hw) != img.shape[:2]:
        raise IntrinsicsError(
            f"{intrinsics} is the camera of a {camera_hw[1]}x{camera_hw[0]} image but {image} is "
            f"{img.shape[1]}x{img.shape[0]}; pass the intrinsics of this image's camera at this size"
        )
    dep = read_depth(depth, depth_scale) if depth is not None else None
    prior_settings = {
        k: v for k, v in (("prior_margin_deg", prior_margin_deg), ("prior_max_range", prior_max_range)) if v is not None
    }
    if prior_settings and init_pose is None:
        flag = "--" + next(iter(prior_settings)).replace("_", "-")
        raise fail(f"{flag} crops the cloud around a pose prior: add --init-pose")
    search_options = {"--up": up, "--headings": headings, "--time-budget": time_budget}
    if not search and any(v is not None for v in search_options.values()):
        flag = next(k for k, v in search_options.items() if v is not None)
        raise fail(f"{flag} steers the search of the cloud's frame: add --search")
    if depth_pose and depth is None:
        raise fail("--depth-pose registers the image's depth to the cloud: add --depth DEPTH.png")
    if depth_pose and search:
        raise fail("--depth-pose finds the cloud's frame by itself (a global registration): drop --search")
    colors = read_cloud_colors(cloud) if color_pose or (depth_pose and color_icp) else None  # --depth-pose: its ICP
    if color_pose and colors is None:
        raise fail(f"--color-pose needs a coloured cloud, and {cloud} has no colours (a PLY with red/green/blue)")
    if search and init_pose is not None:
        raise fail("--search and --init-pose do not go together: a prior already says where the camera is")
    T_init = read_pose(init_pose) if init_pose is not None else None
    registrar = Registrar(model=model, num_threads=threads, seed=seed)
    if prior_settings:
        registrar.config = registrar.config.with_matching(**prior_settings)
    if headings is not None:
        registrar.config = registrar.config.with_matching(search_headings=headings)
    if not color_icp:  # with --color-pose the colours still reach the registrar: switch the stage off there
        registrar.config = registrar.config.with_matching(depth_color_voxel_m=0.0)
    found = {"search": True, "up": up, "time_budget_s": time_budget} if search else {"T_init": T_init}
    if depth_pose:
        found["depth_pose"] = True
    if color_pose:
        found["color_pose"] = True
    if colors is not None:
        found["cloud_colors"] = colors
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UserWarning)
        result = registrar.register(img, pts, K, depth=dep, dist=dist, **found)
    for w in caught:  # one line each on stderr (e.g. dropped NaN points), not Python's two-line format
        typer.echo(f"warning: {w.message}", err=True)
    text = json.dumps(result.to_dict(), indent=2)
    typer.echo(text)
    if json_out is not None:
        _write_text(json_out, text + "\n")
    if overlay is not None:
        import cv2

        from m23d_infer.overlay import draw_overlay

        picture = draw_overlay(img, pts, K, result, dist=dist)
        try:
            written = cv2.imwrite(str(overlay), picture[:, :, ::-1])
        except cv2.error as exc:
            raise fail(f"could not write the overlay to {overlay}: {exc}") from None
        if not written:
            raise fail(f"could not write the overlay to {overlay} (is the folder there and writable?)")
    if not result.success:
        raise typer.Exit(code=1)


@app.command(short_help="Summarise an m23d ONNX model (default: the bundled one).")
@user_errors
def info(
    model: Optional[Path] = typer.Argument(
        None, help="m23d ONNX model (default: the bundled one).", show_default=False
    ),
    as_json: bool = typer.Option(
        False, "--json", help="Print the full metadata (config, neighbour limits, provenance) as JSON."
    ),
) -> None:
    """Summarise an m23d ONNX model: preset, input size, training, acceptance rule, file size."""
    from m23d_infer.graph import DEFAULT_MODEL_PATH, read_model_info

    if model is None:
        if not DEFAULT_MODEL_PATH.is_file():
            raise fail(f"no bundled model at {DEFAULT_MODEL_PATH}; name a model: m23d info MODEL.onnx")
        model = DEFAULT_MODEL_PATH
    meta = read_model_info(model)
    if not as_json:
        typer.echo(_summary(meta, model))
        return
    typer.echo(
        json.dumps(
            {
                "path": str(meta.path),
                "format_version": meta.format_version,
                "config": meta.config.to_dict(),
                "neighbor_limits": list(meta.neighbor_limits),
                "provenance": meta.provenance,
                "metadata_keys": sorted(meta.metadata),
            },
            indent=2,
        )
    )


def _rule_source(meta) -> str:
    """Where a model's acceptance rule comes from, in words."""
    from m23d.export.metadata import ACCEPTANCE_RULE_KEY, RULE_FIELDS
    from m23d_infer.config import PRESETS

    prov, cfg = meta.provenance, meta.config
    overridden = [f for f in RULE_FIELDS if f in prov.get("matching_overrides", {})]
    if overridden:
        return "calibrated or --set after training (provenance: matching_overrides)"
    if isinstance(prov.get(ACCEPTANCE_RULE_KEY), dict):
        by = prov[ACCEPTANCE_RULE_KEY].get("calibration", {}).get("by", "the calibration")
        return f"calibrated, carried by the checkpoint ({by})"
    preset = PRESETS.get(cfg.name)
    if preset is not None and all(getattr(preset().matching, f) == getattr(cfg.matching, f) for f in RULE_FIELDS):
        return f"the {cfg.name!r} preset's defaults, not calibrated"
    return "from the model's config"


def _summary(meta, path: Path) -> str:
    """A few lines a person reads: what the model is, what it was trained on, when it accepts a pose."""
    from m23d.export.metadata import describe_rule

    cfg, prov = meta.config, meta.provenance
    h, w = cfg.image_size()
    rows = [("model", f"{path} ({path.stat().st_size / 2**20:.1f} MiB)")]
    precision = meta.metadata.get("m23d_precision")
    rows.append(
        ("preset", f"{cfg.name} (m23d format {meta.format_version}{', ' + precision if precision else ', fp32'})")
    )
    rows.append(
        (
            "input",
            f"image {h}x{w} (resized to it), cloud voxel {cfg.points.voxel_sizes()[0]:g} m, "
            f"{cfg.points.num_stages} stages",
        )
    )
    data = prov.get("train_data", prov.get("training_data"))
    steps = prov.get("total_steps", prov.get("steps"))
    trained = [str(data) if data else "unknown data"]
    if steps is not None:
        trained.append(f"{int(steps):,} steps")
    if prov.get("mask_strategy"):
        trained.append(f"masks {prov['mask_strategy']}")
    rows.append(("training", ", ".join(trained)))
    val = prov.get("validation")
    if isinstance(val, dict) and "RR" in val:
        pairs = f" on {int(val['pairs'])} val pairs" if "pairs" in val else ""
        rows.append(("validation", f"RR {100 * float(val['RR']):.1f} %{pairs} at step {val.get('step', '?')}"))
    rows.append(("acceptance", f"{describe_rule(cfg.matching)}"))
    rows.append(("", _rule_source(meta)))
    m = cfg.matching
    rows.append(
        ("rgb-d rule", f"depth_min_fitness={m.depth_min_fitness:g}, depth_min_stability={m.depth_min_stability:g}")
    )
    rows.append(("colour rule", f"color_min_inliers={m.color_min_inliers}"))
    exp = prov.get("export")
    if isinstance(exp, dict):
        rows.append(
            (
                "exported",
                ", ".join(
                    str(v)
                    for v in (
                        exp.get("exporter"),
                        exp.get("opset") and f"opset {exp['opset']}",
                        exp.get("torch") and f"torch {exp['torch']}",
                        exp.get("date"),
                    )
                    if v
                ),
            )
        )
    rows.append(("more", "m23d info --json"))
    return "\n".join(f"{k:<11} {v}" for k, v in rows)


def _write_text(path: Path, text: str) -> None:
    try:
        path.write_text(text)
    except OSError as exc:
        raise fail(f"could not write {path}: {exc.strerror}") from None


def _register_area_commands() -> None:
    """Commands of the other areas, each defined in its own module (torch is imported inside them)."""
    from m23d.cli.batch_cmd import register_batch_command
    from m23d.cli.bench_cmd import bench
    from m23d.cli.data_cmds import data_app
    from m23d.cli.eval_cmd import eval_command
    from m23d.cli.export_cmd import export, quantize
    from m23d.cli.train_cmd import train

    app.command(name="export", short_help="Export a checkpoint to a verified ONNX model.")(export)
    app.command(name="quantize", short_help="Write an int8 copy of an ONNX model.")(quantize)
    app.command(name="train", short_help="Train the matcher.")(train)
    app.command(name="eval", short_help="IR / FMR / RR / RRE / RTE of a model over a split.")(eval_command)
    app.command(name="bench", short_help="Benchmark every runtime stage.")(bench)
    app.command(name="register-batch", short_help="Register many pairs (resumable; on Ray with --workers).")(
        register_batch_command
    )
    app.add_typer(
        data_app,
        name="data",
        help="Synthetic data, pair preparation, the synth-v1 benchmark.",
        short_help="Synthetic data, pairs, the synth-v1 benchmark.",
    )


_register_area_commands()


def main() -> None:
    app()
