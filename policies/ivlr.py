"""IVLRPolicy: the trace generator the env calls at reset and the closed-loop policy after it.

It acts on the trace it finds in the observation (``trace_*`` keys), not on the one it
generated: a masked or perturbed trace in obs is what the action decoder sees, which is what
the stress tests measure. The prefix cache (instruction, o_0, trace) is built on the first
decode of an episode and rebuilt only if the trace in obs changes; every K steps one chunk is
decoded against it, and the env is asked for images only on those steps.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ivlr_gym.contract import decode_text
from ivlr_gym.model.generation import check_keyframe_sampling
from ivlr_gym.model.sequence import Context
from ivlr_gym.trace import OBS_KEYS, Trace
from policies.base import ChunkedPolicy


class IVLRPolicy(ChunkedPolicy):
    """Wraps an :class:`ivlr_gym.model.ivlr.IVLRModel` in the harness's policy protocol."""

    uses_images = True

    def __init__(
        self,
        model,
        temperature: float = 0.0,
        seed: int = 0,
        n_action_steps: int | None = None,
        temporal_ensemble: float | None = None,
        flow_steps: int | None = None,
        keyframe_noise: float = 1.0,
    ) -> None:
        """``n_action_steps``: actions executed from each decoded chunk of K before decoding
        again (default K; fewer re-plans more often against the live observation).
        ``temporal_ensemble``: decode every step and execute the weighted mean of the live
        chunks' predictions (ACT's m, e.g. 0.01; :class:`ChunkedPolicy`); excludes ``n_action_steps``.
        ``flow_steps`` / ``keyframe_noise``: the keyframe sampler's ODE steps (default: the
        model config's) and the scale of its starting noise (``IVLRModel.generate_trace``)."""
        k = model.config.chunk_size
        if n_action_steps is not None and not 1 <= n_action_steps <= k:
            raise ValueError(f"n_action_steps must be in [1, {k}] (the model's chunk size), got {n_action_steps}")
        if n_action_steps is not None and temporal_ensemble is not None:
            raise ValueError("temporal_ensemble decodes on every step: leave n_action_steps unset with it")
        super().__init__(chunk_size=n_action_steps or k, temporal_ensemble=temporal_ensemble)
        self._binary_dims = list(model.config.binary_action_dims)
        self.model = model.eval()
        if isinstance(temperature, bool) or not isinstance(temperature, (int, float)) or temperature < 0:
            raise ValueError(f"temperature must be a number >= 0 (0: greedy), got {temperature!r}")
        self.temperature = temperature
        check_keyframe_sampling(flow_steps, keyframe_noise)
        self.flow_steps = flow_steps
        self.keyframe_noise = keyframe_noise
        self.seed = seed
        self.n_action_steps = n_action_steps
        """As given (None: the chunk size); with ``temperature`` and ``seed`` part of the evaluation identity."""
        self.name = f"IVLR-{model.config.variant}"
        self.keyframe_size = (model.config.image_size, model.config.image_size)
        self.max_stages = model.config.max_stages
        self.checkpoint: str | None = None
        self._reset_episode(None)

    @classmethod
    def from_pretrained(cls, folder: str | os.PathLike, variant: str | None = None, **kwargs) -> "IVLRPolicy":
        """Load a ``save_pretrained`` folder, a training checkpoint or a training run's folder
        (its best evaluated model, else its last checkpoint)."""
        from ivlr_gym.model.ivlr import IVLRModel
        from ivlr_gym.training.checkpoint import resolve_model_dir

        folder = resolve_model_dir(folder)
        policy = cls(IVLRModel.from_pretrained(folder, variant=variant), **kwargs)
        policy.checkpoint = str(Path(folder).resolve())  # recorded by evaluate() in config.json
        return policy

    def _reset_episode(self, seed: int | None) -> None:
        self._contexts: dict[int, _Context] = {}
        self._generator = torch.Generator().manual_seed(self.seed if seed is None else int(seed) % (2**63))

    def _reset_slot(self, slot: int) -> None:
        self._contexts.pop(slot, None)

    # ---- trace generator (called by TraceWrapper at reset) ---------------------------------
    def generate_trace(self, obs: dict[str, np.ndarray]) -> Trace:
        instruction = _instruction(obs)
        trace, _ = self.model.generate_trace(
            instruction,
            obs["image"],
            temperature=self.temperature,
            generator=self._generator,
            flow_steps=self.flow_steps,
            keyframe_noise=self.keyframe_noise,
        )
        return trace

    # ---- closed loop ------------------------------------------------------------------------
    def predict_chunk(self, obs: dict[str, np.ndarray], slot: int = 0) -> np.ndarray:
        ctx = self._contexts.get(slot)
        if ctx is None:  # the first decode of an episode sees the reset observation o_0
            ctx = self._contexts[slot] = _Context(obs0=np.array(obs["image"]))
        key = _trace_fingerprint(obs)
        if ctx.cache is None or key != ctx.trace_key:
            trace = Trace.from_obs(obs) if self.model.config.uses_trace else Trace([])
            ctx.cache = self.model.build_prefix(Context.from_trace(_instruction(obs), ctx.obs0, trace))
            ctx.trace_key = key
        return self.model.decode_actions(ctx.cache, obs, obs["state"])

    def _ensembled_act(self, obs: dict[str, np.ndarray], slot: int) -> np.ndarray:
        """A two-way output (``binary_action_dims``) stays ±1: the sign of the weighted mean."""
        action = super()._ensembled_act(obs, slot)
        action[self._binary_dims] = np.where(action[self._binary_dims] > 0, 1.0, -1.0)
        return action


@dataclass
class _Context:
    """Per env slot: o_0 of the episode and the prefix cache built from the trace in obs."""

    obs0: np.ndarray
    cache: object = None
    trace_key: str | None = None


def _instruction(obs: dict[str, np.ndarray]) -> str:
    if "instruction" not in obs:
        raise KeyError("observation has no 'instruction': IVLRPolicy needs an ivlr-gym env")
    return decode_text(obs["instruction"])


def _trace_fingerprint(obs: dict[str, np.ndarray]) -> str | None:
    """Digest of the trace arrays in obs (None when the env carries no trace)."""
    if not all(k in obs for k in OBS_KEYS):
        return None
    digest = hashlib.blake2b(digest_size=16)
    for k in OBS_KEYS:
        digest.update(np.ascontiguousarray(obs[k]).tobytes())
    return digest.hexdigest()
