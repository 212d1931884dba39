"""Demo collection by the scripted experts, each with a replay check.

* :mod:`~ivlr_gym.data.collect.collect` — ManiSkill demos from the scripted expert;
* :mod:`~ivlr_gym.data.collect.collect_libero` — LIBERO demos from the privileged scripted
  expert (acting without cameras, frames rendered afterwards from stored states).
"""
