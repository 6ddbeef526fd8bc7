"""The README's results tables from `m23d eval --out` JSON files, as Markdown.

    python -m m23d.bench.results_table "M23D (srlm)=docs/training/lite-srlm-c/test.json" \
        "2D3D-MATR (none)=docs/training/lite-none-c/test.json" [--per-scene]

One row per ``LABEL=RESULTS.json``: the mean over scenes of IR / FMR / RR (%), RRE (°), RTE (m),
and the training steps behind the model (its exported provenance: ``total_steps`` for a fine-tuned
run, else ``steps``; "–" when the JSON does not record its model). ``--per-scene`` prints, for each
file, the per-scene table with a Mean column instead (the layout of ``m23d eval``'s table).
The numbers are the ones ``m23d eval`` computed; nothing is re-evaluated.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Sequence

from m23d.bench.report import markdown_table
from m23d_infer.errors import DataError
from m23d_infer.evaluate import METRIC_ROWS
from m23d_infer.metrics import SummaryRow

__all__ = ["load_results", "model_steps", "mean_table", "per_scene_table", "main"]

_SUMMARY_FIELDS = tuple(f.name for f in dataclasses.fields(SummaryRow))


def _row(d: dict, where: str) -> SummaryRow:
    try:
        return SummaryRow(**{k: d[k] for k in _SUMMARY_FIELDS})
    except (KeyError, TypeError):
        raise DataError(f"{where}: not an `m23d eval --out` summary row (needs {', '.join(_SUMMARY_FIELDS)})") from None


def load_results(path: str | Path) -> dict:
    """Read an `m23d eval --out` JSON: ``{"mean": SummaryRow, "per_scene": {scene: SummaryRow}, "model": {...}}``
    (null metrics, i.e. no registered pair, read as None)."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(f"{path}: no such results file (write one with `m23d eval ... --out {path.name}`)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"{path}: not a JSON file ({exc})") from None
    if not isinstance(d, dict) or not isinstance(d.get("mean"), dict) or not isinstance(d.get("per_scene"), dict):
        raise DataError(f"{path}: no 'mean' / 'per_scene' entries; is it written by `m23d eval --out`?")
    return {
        "mean": _row(d["mean"], f"{path} mean"),
        "per_scene": {k: _row(v, f"{path} {k}") for k, v in d["per_scene"].items()},
        "model": d.get("model") or {},
        "metadata": d.get("metadata", ""),
    }


def model_steps(model: dict) -> int | None:
    """Training steps behind a recorded model (``total_steps`` of a fine-tuned run, else ``steps``)."""
    prov = model.get("provenance") or {}
    steps = prov.get("total_steps", prov.get("steps"))
    return int(steps) if steps is not None else None


_MEAN_COLUMNS = [(name.replace("(deg)", "(°)"), attr, fmt) for name, attr, fmt in METRIC_ROWS if attr != "pairs"]


def mean_table(rows: Sequence[tuple[str, dict]]) -> str:
    """One Markdown row per (label, results): steps, then the mean metrics."""
    head = ["", "steps"] + [name for name, _, _ in _MEAN_COLUMNS]
    body = []
    for label, res in rows:
        steps = model_steps(res["model"])
        body.append([label, "–" if steps is None else f"{steps:,}"]
                    + [fmt(getattr(res["mean"], attr)) for _, attr, fmt in _MEAN_COLUMNS])
    return markdown_table(head, body)


def per_scene_table(res: dict) -> str:
    """The per-scene table of one results file (scenes as columns, then Mean), in Markdown."""
    cols = list(res["per_scene"]) + ["Mean"]
    src = list(res["per_scene"].values()) + [res["mean"]]
    return markdown_table([""] + cols, [[name] + [fmt(getattr(r, attr)) for r in src] for name, attr, fmt in METRIC_ROWS])


def _parse_row(arg: str) -> tuple[str, Path]:
    label, sep, path = arg.rpartition("=")
    if not sep or not label or not path:
        raise DataError(f"row {arg!r}: write it as LABEL=RESULTS.json")
    return label, Path(path)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m m23d.bench.results_table", description=__doc__.split("\n\n")[0])
    ap.add_argument("rows", nargs="+", metavar="LABEL=RESULTS.json", help="an `m23d eval --out` file and its row label")
    ap.add_argument("--per-scene", action="store_true", help="per-scene tables (one per file) instead of one mean row each")
    args = ap.parse_args(argv)
    try:
        rows = [(label, load_results(path)) for label, path in map(_parse_row, args.rows)]
    except DataError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.per_scene:
        print("\n\n".join(f"{label}\n\n{per_scene_table(res)}" for label, res in rows))
    else:
        print(mean_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
