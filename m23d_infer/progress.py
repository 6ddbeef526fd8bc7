"""A minimal progress bar: tqdm when it is installed, else a plain stderr printer.

    with progress_bar(total=120, desc="render", unit="frame", enabled=True) as bar:
        for ...: bar.update(1)

The fallback prints at most once a second (carriage return on a terminal, one
line per ~10 % otherwise), so logs stay short.
"""

from __future__ import annotations

import sys
import time
from contextlib import contextmanager
from typing import Iterator


class _Printer:
    def __init__(self, total: int | None, desc: str, unit: str, stream) -> None:
        self.total, self.desc, self.unit, self.stream = total, desc, unit, stream
        self.n = 0
        self.t0 = time.perf_counter()
        self._last = 0.0
        self._last_frac = -1.0
        self._tty = bool(getattr(stream, "isatty", lambda: False)())
        self.postfix = ""

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.perf_counter()
        if self._tty and now - self._last >= 1.0:
            self._print(end="\r")
            self._last = now
        elif not self._tty and self.total:
            frac = self.n / self.total
            if frac - self._last_frac >= 0.1 and now - self._last >= 1.0:
                self._print(end="\n")
                self._last, self._last_frac = now, frac

    def set_postfix_str(self, s: str) -> None:
        self.postfix = s

    def _print(self, end: str) -> None:
        dt = time.perf_counter() - self.t0
        rate = self.n / dt if dt > 0 else 0.0
        tot = f"/{self.total}" if self.total else ""
        extra = f" {self.postfix}" if self.postfix else ""
        self.stream.write(f"{self.desc}: {self.n}{tot} {self.unit}s [{dt:.0f}s, {rate:.1f} {self.unit}/s]{extra}{end}")
        self.stream.flush()

    def close(self) -> None:
        self._print(end="\n")


class _Null:
    n = 0

    def update(self, n: int = 1) -> None:
        self.n += n

    def set_postfix_str(self, s: str) -> None:
        pass

    def close(self) -> None:
        pass


@contextmanager
def progress_bar(total: int | None = None, desc: str = "", unit: str = "it", enabled: bool = True) -> Iterator:
    """A context manager yielding an object with ``update(n)`` and ``set_postfix_str(s)``."""
    if not enabled:
        bar = _Null()
    else:
        try:
            from tqdm import tqdm

            tty = bool(getattr(sys.stderr, "isatty", lambda: False)())
            bar = tqdm(
                total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True, mininterval=0.5 if tty else 10.0
            )
        except ImportError:
            bar = _Printer(total, desc, unit, sys.stderr)
    try:
        yield bar
    finally:
        bar.close()
