"""How the benchmarks time an operation, and the row they report it in.

Imported by ``run.py`` and by the rows it gathers (``replan.py``, ``replan_online.py``,
``replan_velocity.py``), which used to import ``run`` for this and were imported by it: a
loop, and ``run.py`` loaded a second time as ``run`` under ``python benchmarks/run.py``.
It imports no other benchmark.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

#: A table row: the operation, its median [s], and a baseline ``(label, median [s])`` or None.
Row = tuple[str, float, tuple[str, float] | None]


def median_seconds(fn: Callable[[], object], repeat: int = 7, min_time: float = 0.05) -> float:
    """Median over ``repeat`` batches of the time of one call."""
    fn()
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < min_time / 5:
        fn()
        calls += 1
    per_batch = max(calls, 1)
    samples = []
    for _ in range(repeat):
        start = time.perf_counter()
        for _ in range(per_batch):
            fn()
        samples.append((time.perf_counter() - start) / per_batch)
    return statistics.median(samples)
