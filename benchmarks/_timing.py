"""Shared helpers for the benchmarks: medians of repeated, interleaved measurements."""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable

import torch as th


def machine() -> str:
    """A one-line description of the machine, for the printed tables."""
    cpu = platform.processor() or platform.machine()
    return f"{cpu}, {os.cpu_count()} cores, {th.get_num_threads()} torch threads, Python {platform.python_version()}"


def rate(work: Callable[[], int]) -> float:
    """Run ``work`` once; it returns how many units it did. Returns units per second."""
    start = time.perf_counter()
    units = work()
    return units / (time.perf_counter() - start)


def interleaved_rates(works: dict[str, Callable[[], int]], repeats: int) -> dict[str, list[float]]:
    """Measure every candidate once per round, ``repeats`` rounds, so that machine noise hits all of them alike."""
    results: dict[str, list[float]] = {name: [] for name in works}
    for _ in range(repeats):
        for name, work in works.items():
            results[name].append(rate(work))
    return results


def median(values: list[float]) -> float:
    return statistics.median(values)
