"""Shared helpers for the benchmarks: medians of repeated, interleaved measurements."""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from typing import Any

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


def parse_changes(items: list[str]) -> dict[str, Any]:
    """``--set`` values: ``key=value`` pairs, each value JSON (``n_steps=3``, ``learning_rate=0.001``,
    ``policy_kwargs={...}``); SystemExit with the bad item otherwise."""
    changes = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"--set takes key=value (a constructor argument and a JSON value), got {item!r}")
        try:
            changes[key] = json.loads(value)
        except json.JSONDecodeError:
            raise SystemExit(
                f"--set {key}: the value must be JSON (a number, true/false, a list or an object), got {value!r}"
            ) from None
    return changes
