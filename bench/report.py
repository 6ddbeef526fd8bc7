"""Shared output of the benchmark scripts: a right-aligned text table, and the JSON + table ending of a run."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence


def _column_widths(head: Sequence[str], rows: Sequence[Sequence[str]]) -> list[int]:
    """Length of each column's widest cell, header included."""
    return [max([len(h)] + [len(r[i]) for r in rows]) for i, h in enumerate(head)]


def text_table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """Columns right-aligned to their widest cell, separated by ' | ', a rule under the header."""
    widths = _column_widths(head, rows)
    line = lambda cells: " | ".join(c.rjust(w) for c, w in zip(cells, widths))  # noqa: E731
    return "\n".join([line(head), "-+-".join("-" * w for w in widths)] + [line(r) for r in rows])


def markdown_table(head: Sequence[str], rows: Sequence[Sequence[str]], align: bool = False) -> str:
    """A Markdown table: the header, a ``---`` rule, one line per row; cells unpadded, or with ``align``
    right-aligned to their column's widest cell (readable as plain text too)."""
    if not align:
        lines = ["| " + " | ".join(head) + " |", "| " + " | ".join("---" for _ in head) + " |"]
        return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])
    widths = _column_widths(head, rows)
    line = lambda cells: "| " + " | ".join(c.rjust(w) for c, w in zip(cells, widths)) + " |"  # noqa: E731
    return "\n".join([line(head), "|" + "|".join("-" * (w + 2) for w in widths) + "|"] + [line(r) for r in rows])


def write_results(results: dict, out: str | Path, table: str) -> None:
    """Write ``results`` as JSON to ``out`` (folders created), then print ``table`` and where the JSON went."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2, default=float))
    print(table)
    print(f"\nwrote {out}")
