"""Shared output of the benchmark scripts: the JSON + table ending of a run, and the runtime's table writers."""
from __future__ import annotations

import json
from pathlib import Path

from m23d_infer.tables import markdown_table, text_table

__all__ = ["markdown_table", "text_table", "write_results"]


def write_results(results: dict, out: str | Path, table: str) -> None:
    """Write ``results`` as JSON to ``out`` (folders created), then print ``table`` and where the JSON went."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2, default=float))
    print(table)
    print(f"\nwrote {out}")
