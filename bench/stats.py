"""Latency samples and their summary (median, p95, p99, min, max) for benchmark rows.

A benchmark here never asserts on time: it measures, summarises and reports.
"""

from __future__ import annotations

import gc
import logging
import time
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["Latency", "summarise", "time_calls", "TimingPlan"]


@dataclass
class Latency:
    """Summary of one row's samples, in milliseconds."""

    median: float
    p95: float
    p99: float
    min: float
    max: float
    mean: float
    runs: int

    def as_dict(self) -> dict[str, float]:
        return {"median": self.median, "p95": self.p95, "p99": self.p99, "min": self.min,
                "max": self.max, "mean": self.mean, "runs": self.runs}


def summarise(samples_ms: Sequence[float]) -> Latency:
    """samples (ms) -> Latency. Percentiles by linear interpolation (numpy's default). Empty input
    is a ValueError (a row without samples is a bug in the benchmark, not a zero)."""
    a = np.asarray(samples_ms, np.float64)
    if a.size == 0:
        raise ValueError("no samples to summarise")
    p50, p95, p99 = np.percentile(a, [50, 95, 99])
    return Latency(median=float(p50), p95=float(p95), p99=float(p99), min=float(a.min()),
                   max=float(a.max()), mean=float(a.mean()), runs=int(a.size))


@dataclass(frozen=True)
class TimingPlan:
    """How often to call a function: ``warmup`` untimed calls, then timed calls until ``runs`` calls
    or ``max_seconds`` of timed calls, whichever comes first, but at least ``min_runs``."""

    warmup: int = 2
    runs: int = 30
    min_runs: int = 3
    max_seconds: float = 10.0

    def scaled(self, factor: float) -> "TimingPlan":
        """The same plan with ``runs`` and ``max_seconds`` multiplied (e.g. for microsecond stages)."""
        return TimingPlan(self.warmup, max(self.min_runs, int(self.runs * factor)), self.min_runs,
                          self.max_seconds)


def time_calls(fn: Callable[[], object], plan: TimingPlan,
               setup: Optional[Callable[[], None]] = None) -> list[float]:
    """Call ``fn`` per ``plan``; returns the timed calls' durations in ms.

    ``setup`` (untimed) runs before every call. The garbage collector is disabled around each
    timed call so a collection does not land inside one sample (it runs between samples).
    """
    for _ in range(plan.warmup):
        if setup is not None:
            setup()
        fn()
    samples: list[float] = []
    spent = 0.0
    enabled = gc.isenabled()
    try:
        while len(samples) < plan.runs and (spent < plan.max_seconds or len(samples) < plan.min_runs):
            if setup is not None:
                setup()
            gc.collect(0)
            gc.disable()
            t0 = time.perf_counter()
            fn()
            dt = time.perf_counter() - t0
            if enabled:
                gc.enable()
            samples.append(dt * 1e3)
            spent += dt
    finally:
        if enabled:
            gc.enable()
    return samples

