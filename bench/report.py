"""Shared output of the benchmark scripts: the JSON + table ending of a run, and the runtime's table writers."""

from __future__ import annotations

import json
from pathlib import Path

from m23d_infer.dataset import atomic_write_bytes, check_writable
from m23d_infer.tables import markdown_table, text_table

__all__ = ["markdown_table", "text_table", "write_results", "check_writable"]


def write_results(results: dict, out: str | Path, table: str) -> None:
    """Write ``results`` as JSON to ``out`` (folders created, atomically), then print ``table`` and where the
    JSON went. A script checks ``out`` with :func:`check_writable` before its run, not after it."""
    out = Path(out)
    atomic_write_bytes(out, json.dumps(results, indent=2, default=float).encode())
    print(table)
    print(f"\nwrote {out}")
