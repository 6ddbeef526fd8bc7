"""The shared ending of the report tools' command lines (``diagnose``, ``generalisation``)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Callable

from m23d_infer.errors import M23DError


def run_report(compute: Callable[[], dict], format_report: Callable[[dict], str], out: str | None) -> int:
    """Compute a report, write it as JSON to ``out`` (if given) and print it: exit code 0. A user error
    (``M23DError``: bad checkpoint, bad data, bad count) prints one ``error:`` line, writes nothing: 2."""
    try:
        report = compute()
    except M23DError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if out:
        Path(out).write_text(json.dumps(report, indent=1))
    print(format_report(report))
    return 0
