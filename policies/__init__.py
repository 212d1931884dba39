"""Policies: the protocol, reference baselines and (later) the trace-conditioned IVLR policy.

Heavy policies are imported lazily so ``import policies`` stays cheap.
"""

from __future__ import annotations

from typing import Any

from policies.base import ChunkedPolicy, Policy
from policies.random_policy import RandomPolicy

_LAZY = {
    "ManiSkillExpert": "policies.maniskill_expert",
    "LiberoExpert": "policies.libero_expert",
    "SimplerExpert": "policies.simpler_expert",
    "IVLRPolicy": "policies.ivlr",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'policies' has no attribute {name!r}")


__all__ = ["ChunkedPolicy", "IVLRPolicy", "LiberoExpert", "ManiSkillExpert", "Policy", "RandomPolicy", "SimplerExpert"]
