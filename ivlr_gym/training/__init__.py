"""Training the trace-conditioned model (paper §3.5, Appendix B): data, augmentation,
optimiser, loop. ``ivlr-gym train --config FILE`` runs :func:`train`.

Submodules are imported where used; importing this package costs nothing.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ivlr_gym.training.config import TrainConfig
    from ivlr_gym.training.loop import TrainResult


def train(config: "TrainConfig", resume: bool = False, progress: bool = True) -> "TrainResult":
    """See :func:`ivlr_gym.training.loop.train`."""
    from ivlr_gym.training.loop import train as _train

    return _train(config, resume=resume, progress=progress)


__all__ = ["train"]
