"""Plain-text and Markdown tables (the runtime's eval report and the bench scripts print these)."""

from __future__ import annotations

from typing import Sequence

__all__ = ["column_widths", "text_table", "markdown_table"]


def column_widths(head: Sequence[str], rows: Sequence[Sequence[str]]) -> list[int]:
    """Length of each column's widest cell, header included."""
    return [max([len(h)] + [len(r[i]) for r in rows]) for i, h in enumerate(head)]


def text_table(head: Sequence[str], rows: Sequence[Sequence[str]], left_columns: int = 0) -> str:
    """Columns aligned to their widest cell (the first ``left_columns`` left, the rest right),
    separated by ' | ', a rule under the header."""
    widths = column_widths(head, rows)

    def line(cells: Sequence[str]) -> str:
        return " | ".join(c.ljust(w) if i < left_columns else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    return "\n".join([line(head), "-+-".join("-" * w for w in widths)] + [line(r) for r in rows])


def markdown_table(head: Sequence[str], rows: Sequence[Sequence[str]], align: bool = False) -> str:
    """A Markdown table: the header, a ``---`` rule, one line per row; cells unpadded, or with ``align``
    right-aligned to their column's widest cell (readable as plain text too)."""
    if not align:
        lines = ["| " + " | ".join(head) + " |", "| " + " | ".join("---" for _ in head) + " |"]
        return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])
    widths = column_widths(head, rows)
    line = lambda cells: "| " + " | ".join(c.rjust(w) for c, w in zip(cells, widths)) + " |"  # noqa: E731
    return "\n".join([line(head), "|" + "|".join("-" * (w + 2) for w in widths) + "|"] + [line(r) for r in rows])
