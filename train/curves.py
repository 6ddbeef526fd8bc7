"""Training curves of one or more runs as a PNG (OpenCV drawing; no plotting library needed).

    python -m m23d.train.curves runs/lite-srlm runs/lite-none -o docs/training/curves.png

Three panels, x = optimiser step: the coarse and the fine circle loss (``train_log.jsonl``, moving
average over ``--smooth`` steps) and the validation Inlier Ratio (``val_log.jsonl``, %, once per epoch).
A run's records folder (``docs/training/<run>``, its training log gzipped as ``train_log.jsonl.gz``) works as well.
"""

from __future__ import annotations

import argparse
import gzip
import json
from pathlib import Path

import numpy as np

from m23d_infer.errors import DataError

#: BGR line colours, one per run (cycled).
COLOURS = ((200, 90, 30), (40, 130, 240), (60, 170, 60), (160, 60, 170), (30, 30, 200), (120, 120, 120))
PANELS = (("L_coarse", "coarse loss"), ("L_fine", "fine loss"), ("IR", "val IR (%)"))
#: Height (px) of the legend row under the panels.
LEGEND_HEIGHT = 30


def _read_jsonl(path: Path) -> list[dict]:
    """The rows of ``path``, or of ``path.gz`` (a run's committed records) when only that is there."""
    gzipped = path.with_name(path.name + ".gz")
    if path.is_file():
        text = path.read_text()
    elif gzipped.is_file():
        text = gzip.decompress(gzipped.read_bytes()).decode()
    else:
        raise DataError(f"{path} does not exist: pass a run folder written by `m23d train` (or its records folder)")
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def step_offset(run: str | Path) -> int:
    """Steps before this run's own: the init checkpoint's step for a run started with ``--init-from``, else 0."""
    from m23d.train.trainer import init_steps

    cfg = Path(run) / "train_config.json"
    return init_steps(json.loads(cfg.read_text())) if cfg.is_file() else 0


def run_series(run: str | Path, smooth: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{panel key: (steps, values)} of one run folder; losses moving-averaged over ``smooth`` steps.

    Steps are total steps: a run started from another's weights (``--init-from``) continues at
    the init checkpoint's step, so that it is drawn after the run it came from.
    """
    run = Path(run)
    train = _read_jsonl(run / "train_log.jsonl")
    offset = step_offset(run)
    out = {}
    steps = offset + np.array([r["step"] for r in train], float)
    for key in ("L_coarse", "L_fine"):
        v = np.array([r[key] for r in train], float)
        if len(v) >= smooth > 1:
            v = np.convolve(v, np.ones(smooth) / smooth, mode="valid")
            out[key] = (steps[smooth - 1 :], v)
        else:
            out[key] = (steps, v)
    val_path = run / "val_log.jsonl"
    val = _read_jsonl(val_path) if val_path.is_file() else []
    out["IR"] = (offset + np.array([r["step"] for r in val], float), 100 * np.array([r["IR"] for r in val], float))
    return out


def _panel(canvas, box, series, title):
    import cv2

    x0, y0, w, h = box
    pad_l, pad_b, pad_t = 60, 28, 24
    px0, py0, pw, ph = x0 + pad_l, y0 + pad_t, w - pad_l - 12, h - pad_t - pad_b
    cv2.rectangle(canvas, (px0, py0), (px0 + pw, py0 + ph), (0, 0, 0), 1)
    cv2.putText(canvas, title, (px0, y0 + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    pts = [s for s in series if len(s[0])]
    if not pts:
        return
    xs = np.concatenate([s[0] for s in pts])
    ys = np.concatenate([s[1] for s in pts])
    ys = ys[np.isfinite(ys)]
    xmin, xmax = float(xs.min()), float(xs.max()) or 1.0
    ymin, ymax = (float(ys.min()), float(ys.max())) if len(ys) else (0.0, 1.0)
    if ymax - ymin < 1e-9:
        ymin, ymax = ymin - 0.5, ymax + 0.5
    span_x = max(xmax - xmin, 1.0)
    to_px = lambda x, y: (int(px0 + (x - xmin) / span_x * pw), int(py0 + ph - (y - ymin) / (ymax - ymin) * ph))  # noqa
    for t in np.linspace(ymin, ymax, 5):
        _, y = to_px(xmin, t)
        cv2.line(canvas, (px0 - 4, y), (px0, y), (0, 0, 0), 1)
        cv2.putText(canvas, f"{t:.3g}", (x0 + 4, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    for t in np.linspace(xmin, xmax, 5):
        x, _ = to_px(t, ymin)
        cv2.line(canvas, (x, py0 + ph), (x, py0 + ph + 4), (0, 0, 0), 1)
        cv2.putText(
            canvas, f"{t:.0f}", (x - 14, py0 + ph + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA
        )
    for k, (sx, sy) in enumerate(series):
        colour = COLOURS[k % len(COLOURS)]
        ok = np.isfinite(sy)
        line = np.array([to_px(a, b) for a, b in zip(sx[ok], sy[ok])], np.int32)
        if len(line) > 1:
            cv2.polylines(canvas, [line.reshape(-1, 1, 2)], False, colour, 2, cv2.LINE_AA)
        elif len(line) == 1:
            cv2.circle(canvas, tuple(int(v) for v in line[0]), 3, colour, -1)


def _legend_layout(names: list[str], width: int) -> list[tuple[int, int]]:
    """(x, row) of each name's entry: left to right, wrapping onto a new row where the next would not fit."""
    import cv2

    left = 60
    places, x, row = [], left, 0
    for name in names:
        (tw, _), _ = cv2.getTextSize(name, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
        if x > left and x + 30 + tw > width:
            x, row = left, row + 1
        places.append((x, row))
        x += 30 + tw + 28
    return places


def _legend(canvas, y: int, names: list[str], places: list[tuple[int, int]]) -> None:
    """Rows under the panels, from y, at ``_legend_layout``'s places: a line in each run's colour and its name
    (never over the curves)."""
    import cv2

    for k, (name, (x, row)) in enumerate(zip(names, places)):
        colour = COLOURS[k % len(COLOURS)]
        yr = y + row * LEGEND_HEIGHT
        cv2.line(canvas, (x, yr), (x + 24, yr), colour, 3, cv2.LINE_AA)
        cv2.putText(canvas, name, (x + 30, yr + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)


def draw_curves(
    runs: list[str | Path], names: list[str] | None = None, smooth: int = 250, panel_size: tuple[int, int] = (420, 300)
) -> np.ndarray:
    """(H + R LEGEND_HEIGHT, 3 W, 3) uint8 BGR picture of the runs' curves: the panels (W x H each) side by
    side, R legend rows under them (as many as the names need)."""
    names = names or [Path(r).name for r in runs]
    data = [run_series(r, smooth) for r in runs]
    w, h = panel_size
    places = _legend_layout(names, w * len(PANELS))
    rows = 1 + max(row for _, row in places)
    canvas = np.full((h + rows * LEGEND_HEIGHT, w * len(PANELS), 3), 255, np.uint8)
    for i, (key, title) in enumerate(PANELS):
        label = title + (f" (mean of {smooth} steps)" if key != "IR" else "")
        _panel(canvas, (i * w, 0, w, h), [d[key] for d in data], label)
    _legend(canvas, h + LEGEND_HEIGHT // 2, names, places)
    return canvas


def main(argv=None) -> None:
    import cv2

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="run folders (train_log.jsonl[.gz], val_log.jsonl)")
    p.add_argument("-o", "--out", required=True, help="PNG to write")
    p.add_argument("--names", nargs="+", default=None, help="legend names (default: folder names)")
    p.add_argument("--smooth", type=int, default=250, help="moving average of the losses, in steps")
    args = p.parse_args(argv)
    if args.names and len(args.names) != len(args.runs):
        p.error("give one --names entry per run")
    picture = draw_curves(args.runs, args.names, args.smooth)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(args.out), picture):
        raise DataError(f"could not write {args.out} (use a .png name in a writable folder)")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
