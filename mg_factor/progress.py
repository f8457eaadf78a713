"""Minimal progress reporting to stderr (long work shows progress)."""
from __future__ import annotations

import sys
import time
from contextlib import contextmanager


class Progress:
    """Prints one line per stage with its wall time; ``quiet`` silences it (tests)."""

    def __init__(self, quiet: bool = False, stream=None):
        self.quiet = quiet
        self.stream = stream or sys.stderr
        self._t0 = time.perf_counter()

    def log(self, msg: str) -> None:
        if not self.quiet:
            print(f"[mg-factor {time.perf_counter() - self._t0:7.2f}s] {msg}", file=self.stream, flush=True)

    @contextmanager
    def stage(self, name: str, timings: dict | None = None):
        """Time a stage; store seconds into ``timings[name]`` when given."""
        self.log(f"{name} ...")
        t = time.perf_counter()
        yield
        dt = time.perf_counter() - t
        if timings is not None:
            timings[name] = dt
        self.log(f"{name} done in {dt:.2f}s")

    def iterate(self, items, label: str, n: int | None = None):
        """Wrap an iterable, logging 'label k/n' as it goes (``n`` given: items is consumed lazily, e.g. the
        results of a thread pool as they arrive)."""
        if n is None:
            items = list(items)
            n = len(items)
        for k, it in enumerate(items):
            if not self.quiet and (n <= 20 or k % max(1, n // 10) == 0):
                self.log(f"{label} {k + 1}/{n}")
            yield it
