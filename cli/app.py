"""The `m23d` command line: register, info, export, quantize, train, eval, data, bench."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from m23d.cli.common import fail, user_errors

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Register camera images to point clouds (M23D).")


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
        raise fail(f"--overlay {path}: OpenCV cannot write a picture with the extension {path.suffix!r}; use .png or .jpg")


@app.command()
@user_errors
def register(
    image: Path = typer.Argument(..., help="Image file (png/jpg)."),
    cloud: Path = typer.Argument(..., help="Point cloud (ply, pcd, xyz, npy), metres."),
    intrinsics: Path = typer.Option(..., "--intrinsics", "-k", help="3x3 K as text, or an Open3D camera JSON."),
    model: Optional[Path] = typer.Option(None, "--model", "-m", help="m23d ONNX model (default: the bundled one)."),
    depth: Optional[Path] = typer.Option(None, "--depth", help="Optional depth PNG of the image."),
    depth_scale: float = typer.Option(1000.0, "--depth-scale", help="Depth units per metre (1000 = mm)."),
    distortion: Optional[str] = typer.Option(None, "--distortion", help="OpenCV distortion coefficients 'k1,k2,p1,p2[,k3]'."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the JSON result here."),
    overlay: Optional[Path] = typer.Option(None, "--overlay", help="Write a picture of the reprojected cloud here."),
    threads: Optional[int] = typer.Option(None, "--threads", help="ONNX Runtime intra-op threads."),
    seed: int = typer.Option(0, "--seed", help="RANSAC seed."),
) -> None:
    """Estimate the camera pose T_cam_from_cloud of IMAGE in the frame of CLOUD; prints JSON."""
    from m23d_infer import Registrar
    from m23d_infer.errors import IntrinsicsError
    from m23d_infer.io.readers import read_camera, read_cloud, read_depth, read_image

    import warnings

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
    registrar = Registrar(model=model, num_threads=threads, seed=seed)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UserWarning)
        result = registrar.register(img, pts, K, depth=dep, dist=dist)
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


@app.command()
@user_errors
def info(model: Path = typer.Argument(..., help="m23d ONNX model.")) -> None:
    """Print an m23d ONNX model's metadata (config, neighbour limits, provenance) as JSON."""
    from m23d_infer.graph import read_model_info

    meta = read_model_info(model)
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


def _write_text(path: Path, text: str) -> None:
    try:
        path.write_text(text)
    except OSError as exc:
        raise fail(f"could not write {path}: {exc.strerror}") from None


def _register_area_commands() -> None:
    """Commands of the other areas, each defined in its own module (torch is imported inside them)."""
    from m23d.cli.bench_cmd import bench
    from m23d.cli.data_cmds import data_app
    from m23d.cli.eval_cmd import eval_command
    from m23d.cli.export_cmd import export, quantize
    from m23d.cli.train_cmd import train

    app.command(name="export")(export)
    app.command(name="quantize")(quantize)
    app.command(name="train")(train)
    app.command(name="eval")(eval_command)
    app.command(name="bench")(bench)
    app.add_typer(data_app, name="data", help="Synthetic data, pair preparation, the synth-v1 benchmark.")


_register_area_commands()


def main() -> None:
    app()
