"""Timing helpers the benchmarks share (``ivlr-gym bench …``): the lowest layer of
:mod:`ivlr_gym.bench`, so every benchmark module imports it without importing another."""

from __future__ import annotations

import statistics
from typing import Callable


def paired(a: Callable[[], float], b: Callable[[], float], pairs: int = 12) -> tuple[float, float, float]:
    """Median of ``a``, median of ``b`` and the median of the per-pair ratios b/a.

    Pairs alternate their order (ab, ba, ab, ...) so drift in machine load cancels, and the
    ratio is taken within each pair, where both sides saw nearly the same machine.
    """
    ta, tb, ratios = [], [], []
    for i in range(pairs):
        if i % 2 == 0:
            x, y = a(), b()
        else:
            y, x = b(), a()
        ta.append(x)
        tb.append(y)
        ratios.append(y / x)
    return statistics.median(ta), statistics.median(tb), statistics.median(ratios)
