"""Shared timing helper of the benchmarks (run them as scripts: ``python benchmarks/bench_*.py``)."""
from __future__ import annotations

import time


def best_of(fn, repeats: int = 3):
    """(shortest wall time in s over ``repeats`` calls of ``fn()``, the last result)."""
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out
