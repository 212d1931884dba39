"""``ivlr-gym bench …``: benchmarks that print side-by-side ratios (the dispatcher is
:func:`ivlr_gym.bench.env.main`)."""

from ivlr_gym.bench.env import main

__all__ = ["main"]
