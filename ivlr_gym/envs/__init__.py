"""Suite adapters: one gymnasium interface over LIBERO, ManiSkill3 and SimplerEnv-WidowX.

Importing this package is cheap; each adapter module imports its simulator on first use.
"""

from ivlr_gym.envs.base import EpisodeSpec, SuiteEnv

__all__ = ["EpisodeSpec", "SuiteEnv"]
