"""ivlr-gym: Interleaved Vision–Language Reasoning traces on standard manipulation suites.

Importing registers every ``IVLR-*`` env id with gymnasium (entry-point strings, so no
simulator is imported until an env is made)::

    import gymnasium as gym, ivlr_gym
    env = gym.make("IVLR-LiberoLong-v0", trace_generator=my_policy)
"""

from __future__ import annotations

from ivlr_gym.contract import decode_text, encode_text
from ivlr_gym.errors import (
    IVLRError,
    MissingAssetsError,
    SetupError,
    TraceFormatError,
    TraceGeneratorError,
    UnknownEnvError,
)
from ivlr_gym.evaluation import EvalConfig, evaluate
from ivlr_gym.registration import ENV_IDS, list_envs, make, register_envs
from ivlr_gym.trace import Stage, Trace

__version__ = "0.1.0"

register_envs()

__all__ = [
    "ENV_IDS",
    "EvalConfig",
    "IVLRError",
    "MissingAssetsError",
    "SetupError",
    "Stage",
    "Trace",
    "TraceFormatError",
    "TraceGeneratorError",
    "UnknownEnvError",
    "decode_text",
    "encode_text",
    "evaluate",
    "list_envs",
    "make",
    "register_envs",
]
