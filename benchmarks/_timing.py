"""Timing helpers shared by the speed benchmarks: medians of interleaved repeats, one kernel path per case."""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import numpy as np


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    """The median wall time of ``repeats`` calls of ``fn``, in ms."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def on_path(path: str, fn: Callable[[], object]) -> Callable[[], None]:
    """``fn`` with ``BANDPREC_KERNELS=path`` (helper processes read it when they start: in the warm-up)."""
    def run() -> None:
        os.environ["BANDPREC_KERNELS"] = path
        fn()

    return run


def interleaved(cases: dict[str, Callable[[], object]], repeats: int, rounds: int = 5) -> dict[str, float]:
    """Medians over ``rounds`` interleaved rounds of per-round medians (after one warm-up call each), so that
    drifts in the machine's load hit all cases alike."""
    for fn in cases.values():
        fn()
    results: dict[str, list[float]] = {k: [] for k in cases}
    for _ in range(rounds):
        for name, fn in cases.items():
            results[name].append(median_ms(fn, max(1, repeats // rounds)))
    return {k: float(np.median(v)) for k, v in results.items()}
