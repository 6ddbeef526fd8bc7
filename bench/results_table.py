"""The README's results tables from `m23d eval --out` JSON files, as Markdown.

    python -m m23d.bench.results_table "M23D (srlm)=docs/training/lite-srlm-c/test.json" \
        "2D3D-MATR (none)=docs/training/lite-none-c/test.json" [--per-scene] \
        [--real-frame "M23D (srlm)=docs/training/lite-srlm-c/realdata_tum.txt"]

One row per ``LABEL=RESULTS.json``: the mean over scenes of IR / FMR / RR (%), RRE (°), RTE (m),
and the training steps behind the model (its exported provenance: ``total_steps`` for a fine-tuned
run, else ``steps``; "–" when the JSON does not record its model). ``--per-scene`` prints, for each
file, the per-scene table with a Mean column instead (the layout of ``m23d eval``'s table).
``--real-frame LABEL=FILE`` adds a column for the real TUM frame from the output of
``bench/eval_realdata.py`` for the row of that label: how many of its transforms were accepted,
and how many of those were right (RMSE below the Registration Recall threshold).
The numbers are the ones ``m23d eval`` and ``bench/eval_realdata.py`` computed; nothing is re-evaluated.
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
from m23d_infer.metrics import MetricConfig, SummaryRow

__all__ = ["load_results", "load_realdata", "model_steps", "mean_table", "per_scene_table", "main"]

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


def load_realdata(path: str | Path) -> list[tuple[bool, float]]:
    """(accepted, RMSE in m) per transform from the output of ``bench/eval_realdata.py``."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise DataError(f"{path}: no such file (write it with `python bench/eval_realdata.py > {path.name}`)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: not a text file ({exc})") from None
    head = next((i for i, line in enumerate(lines) if line.replace(" ", "").startswith("transform|success|")), None)
    if head is None:
        raise DataError(f"{path}: no 'transform | success | ...' header; is it written by bench/eval_realdata.py?")
    names = [c.strip() for c in lines[head].split("|")]
    records = []
    for line in lines[head + 1 :]:
        cells = [c.strip() for c in line.split("|")]
        if len(cells) < len(names) - 1 or cells[1] not in ("True", "False"):
            continue
        try:
            records.append((cells[1] == "True", float(cells[names.index("RMSE (m)")])))
        except ValueError:
            raise DataError(f"{path}: bad RMSE in {line!r}") from None
    if not records:
        raise DataError(f"{path}: no transform rows under the header")
    return records


def real_frame_cell(records: Sequence[tuple[bool, float]], rmse_threshold: float = MetricConfig.rmse_threshold) -> str:
    """ "A (R) of N": A of the N transforms accepted, R of those right (RMSE < ``rmse_threshold``)."""
    accepted = [rmse for ok, rmse in records if ok]
    right = sum(1 for rmse in accepted if rmse < rmse_threshold)
    return f"{len(accepted)} ({right}) of {len(records)}"


def model_steps(model: dict) -> int | None:
    """Training steps behind a recorded model (``total_steps`` of a fine-tuned run, else ``steps``)."""
    prov = model.get("provenance") or {}
    steps = prov.get("total_steps", prov.get("steps"))
    return int(steps) if steps is not None else None


_MEAN_COLUMNS = [(name.replace("(deg)", "(°)"), attr, fmt) for name, attr, fmt in METRIC_ROWS if attr != "pairs"]


#: Header of the real-frame column (``--real-frame``).
REAL_FRAME_COLUMN = "real TUM frame: accepted (right)"


def mean_table(rows: Sequence[tuple[str, dict]], real: dict[str, list] | None = None) -> str:
    """One Markdown row per (label, results): steps, then the mean metrics; with ``real`` (label ->
    ``load_realdata`` records) a last column for the real frame ("–" for a label without records)."""
    head = ["", "steps"] + [name for name, _, _ in _MEAN_COLUMNS] + ([REAL_FRAME_COLUMN] if real else [])
    body = []
    for label, res in rows:
        steps = model_steps(res["model"])
        body.append(
            [label, "–" if steps is None else f"{steps:,}"]
            + [fmt(getattr(res["mean"], attr)) for _, attr, fmt in _MEAN_COLUMNS]
            + ([real_frame_cell(real[label]) if label in real else "–"] if real else [])
        )
    return markdown_table(head, body)


def per_scene_table(res: dict) -> str:
    """The per-scene table of one results file (scenes as columns, then Mean), in Markdown."""
    cols = list(res["per_scene"]) + ["Mean"]
    src = list(res["per_scene"].values()) + [res["mean"]]
    return markdown_table(
        [""] + cols, [[name] + [fmt(getattr(r, attr)) for r in src] for name, attr, fmt in METRIC_ROWS]
    )


def _parse_row(arg: str) -> tuple[str, Path]:
    label, sep, path = arg.rpartition("=")
    if not sep or not label or not path:
        raise DataError(f"row {arg!r}: write it as LABEL=RESULTS.json")
    return label, Path(path)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m m23d.bench.results_table", description=__doc__.split("\n\n")[0])
    ap.add_argument("rows", nargs="+", metavar="LABEL=RESULTS.json", help="an `m23d eval --out` file and its row label")
    ap.add_argument(
        "--per-scene", action="store_true", help="per-scene tables (one per file) instead of one mean row each"
    )
    ap.add_argument(
        "--real-frame",
        action="append",
        default=[],
        metavar="LABEL=REALDATA.txt",
        help="bench/eval_realdata.py output for the row LABEL: adds the real-frame column",
    )
    args = ap.parse_args(argv)
    try:
        rows = [(label, load_results(path)) for label, path in map(_parse_row, args.rows)]
        real = {label: load_realdata(path) for label, path in map(_parse_row, args.real_frame)}
        unknown = sorted(set(real) - {label for label, _ in rows})
        if unknown:
            raise DataError(f"--real-frame labels {unknown} name no row")
    except DataError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.per_scene:
        print("\n\n".join(f"{label}\n\n{per_scene_table(res)}" for label, res in rows))
    else:
        print(mean_table(rows, real))
    return 0


if __name__ == "__main__":
    sys.exit(main())
