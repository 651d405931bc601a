"""Timing helpers shared by the benchmark modules.

A benchmark is timed after warm-up (kernel compilation, module load and first allocations stay
out of the numbers), with the device synchronised before every clock read, as the median of
several runs.
"""

from __future__ import annotations

import statistics
import time
from typing import Callable

from cbct.device import seconds_since


def synchronize(device: str | None) -> None:
    """Wait for all queued work on ``device`` (a no-op on the CPU)."""
    if device is not None and str(device).startswith("cuda"):
        import warp as wp

        wp.synchronize_device(device)


def time_call(fn: Callable[[], object], *, device: str | None = None, warmup: int = 1, repeat: int = 5,
              min_seconds: float = 0.0) -> dict:
    """Median wall time of ``fn()`` in seconds, with synchronisation around each run.

    Runs ``warmup`` untimed calls, then at least ``repeat`` timed ones (more until
    ``min_seconds`` of timed work accumulated, up to 10x ``repeat``).  Returns
    ``{"seconds": median, "min": ..., "max": ..., "runs": n}``.
    """
    for _ in range(max(0, warmup)):
        fn()
    synchronize(device)
    times: list[float] = []
    while len(times) < repeat or (sum(times) < min_seconds and len(times) < 10 * repeat):
        synchronize(device)
        t0 = time.perf_counter()
        fn()
        synchronize(device)
        times.append(seconds_since(t0))  # a compile inside a timed run (warmup=0, a new size) is not counted
    return {"seconds": statistics.median(times), "min": min(times), "max": max(times), "runs": len(times)}
