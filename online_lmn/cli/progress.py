"""A small progress indicator on stderr (no dependency): a rewritten line on a terminal, plain lines elsewhere."""

from __future__ import annotations

import sys
import time


class Progress:
    """``with Progress(total, "fitting") as bar: bar.update(k)``; ``step(text)`` for staged work."""

    def __init__(self, total: int | None = None, label: str = "", stream=None, enabled: bool = True):
        self.total, self.label = total, label
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.t0 = time.perf_counter()
        self._last = 0.0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.enabled and self.tty and self.total:
            self.stream.write("\n")
            self.stream.flush()

    def update(self, k: int) -> None:
        if not (self.enabled and self.total):
            return
        now = time.perf_counter()
        if self.tty and (now - self._last > 0.1 or k >= self.total):
            self._last = now
            width = 30
            done = int(width * k / self.total)
            self.stream.write(f"\r{self.label} [{'#' * done}{'.' * (width - done)}] {k}/{self.total} "
                              f"{now - self.t0:5.1f} s")
            self.stream.flush()

    def step(self, text: str) -> None:
        if self.enabled:
            self.stream.write(f"[{time.perf_counter() - self.t0:6.1f} s] {text}\n")
            self.stream.flush()
