"""A small terminal progress bar (stderr, only on a terminal)."""

from __future__ import annotations

import sys
import time


class Progress:
    """Progress bar over a quantity running from 0 to ``total``.

    Draws only when ``enabled`` and stderr is a terminal, at most ten times a
    second, so that it costs nothing in batch runs and tests.
    """

    def __init__(self, total: float, label: str, *, enabled: bool = True):
        self.total = max(float(total), 1e-12)
        self.label = label
        self.enabled = enabled and sys.stderr.isatty()
        self._last = 0.0
        self._t0 = time.perf_counter()

    def update(self, done: float) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self._last < 0.1 and done < self.total:
            return
        self._last = now
        frac = min(max(done / self.total, 0.0), 1.0)
        width = 30
        fill = int(round(frac * width))
        sys.stderr.write(f"\r{self.label} [{'#' * fill}{'.' * (width - fill)}] "
                         f"{100 * frac:5.1f} %  {now - self._t0:6.1f} s")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()
