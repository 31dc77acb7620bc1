"""Hypothesis profiles of the test run (loaded by ``tests/conftest.py``).

``ci`` (the default, ``make test``): derandomised, so that every run and every machine draws the same
examples, and without the example database, so that a suite gives one verdict everywhere. Examples that
once failed are pinned with ``@example`` beside their test.

``explore`` (``make explore``): a fresh random search with :data:`EXPLORE_SCALE` times each test's
examples, to find new failures; pin what it finds with ``@example``.
"""

import os

from hypothesis import settings

PROFILE = os.environ.get("HYPOTHESIS_PROFILE", "ci")
if PROFILE not in ("ci", "explore"):
    raise ValueError(f"HYPOTHESIS_PROFILE must be 'ci' or 'explore', got {PROFILE!r}")
EXPLORE_SCALE = 10

settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("explore", derandomize=False, print_blob=True)


def examples(n: int) -> int:
    """A property test's example count: ``n`` in CI, :data:`EXPLORE_SCALE` times more when exploring."""
    return n * EXPLORE_SCALE if PROFILE == "explore" else n
