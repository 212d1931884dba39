"""Self-generated keyframes in action rows (issue 18, remedy (b)).

The action decoder is trained on the demos' clean pseudo-trace keyframes but acts on keyframes
its own flow head sampled at reset; the gap costs successes (PushCube: 14/20 on the expert's
trace, 7/20 on its own). Here, once the planner has trained for a while, the model generates
the trace of every demo from that demo's o_0 exactly as at evaluation (``generate_trace``:
captions decoded greedily, keyframes by the ODE sampler, decoded to uint8 and encoded again as
the policy does with the trace it finds in obs), and a fraction of the action rows condition on
those samples instead of the clean frames. The bank is refreshed every ``every`` steps, saved
with each checkpoint and restored on resume, so a resumed run sees the rows it would have seen.

Samples are matched to the pseudo-trace's stages by index; a stage the model did not generate
keeps its clean keyframe. Variants that read no keyframes ignore the switch.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np
import torch

if TYPE_CHECKING:
    from ivlr_gym.model.ivlr import IVLRModel
    from ivlr_gym.training.data import Episode

BANK_FILE = "self_keyframes.npz"
"""The bank's file inside a checkpoint's ``training_state/``."""


@dataclass
class SelfKeyframeConfig:
    """When and how often action rows see the model's own keyframes instead of the clean ones."""

    fraction: float = 0.0
    """Fraction of action rows (of the episodes the bank holds) whose keyframes are the model's
    samples (0: off, the clean/noised pseudo-trace keyframes only)."""
    start: int = 500
    """First optimiser step at which the bank is sampled (the flow head needs training first)."""
    every: int = 250
    """Refresh the bank every this many steps after ``start``."""
    samples: int = 2
    """Traces generated per demo at each refresh; a row draws one of them."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.fraction <= 1.0:
            raise ValueError(f"self_keyframes.fraction must be in [0, 1], got {self.fraction}")
        for name in ("start", "every", "samples"):
            if getattr(self, name) < 1:
                raise ValueError(f"self_keyframes.{name} must be >= 1, got {getattr(self, name)}")

    @property
    def enabled(self) -> bool:
        return self.fraction > 0.0

    def due(self, step: int) -> bool:
        """Whether the bank is (re)sampled after optimiser step ``step``."""
        return self.enabled and step >= self.start and (step - self.start) % self.every == 0


class SelfKeyframeBank:
    """Per episode, ``samples`` lists of per-stage latent tokens (float16) of generated keyframes."""

    def __init__(self) -> None:
        self.tokens: dict[int, list[list[np.ndarray | None]]] = {}
        self.step: int | None = None

    def __bool__(self) -> bool:
        return bool(self.tokens)

    def draw(self, episode: int, rng: np.random.Generator) -> list[np.ndarray | None] | None:
        """One of the episode's sampled traces (per-stage tokens), or None if it has none."""
        samples = self.tokens.get(episode)
        if not samples:
            return None
        return samples[int(rng.integers(len(samples)))]

    @torch.no_grad()
    def refresh(
        self,
        model: "IVLRModel",
        episodes: Sequence["Episode"],
        first_frames: np.ndarray,
        clean: Sequence[list[np.ndarray | None]],
        step: int,
        seed: int,
        samples: int,
    ) -> dict[str, float]:
        """Generate ``samples`` traces of every episode from its o_0 with the current weights.

        ``first_frames``: (N, H, W, 3) uint8 o_0 of each episode; ``clean``: each episode's
        clean keyframe tokens per stage (for the error the samples carry, logged). Returns
        statistics: stage-count agreement with the pseudo-traces and the latent MSE.
        """
        was_training = model.training
        model.eval()
        tokens: dict[int, list[list[np.ndarray | None]]] = {}
        same_count, errors = [], []
        try:
            for i, ep in enumerate(episodes):
                tokens[i] = []
                for s in range(samples):
                    generator = torch.Generator().manual_seed(_seed(seed, step, i, s))
                    trace, _ = model.generate_trace(ep.instruction, first_frames[i], generator=generator)
                    same_count.append(float(len(trace.stages) == len(ep.keyframes)))
                    keyframes = [st.keyframe for st in trace.stages[: len(ep.keyframes)]]
                    present = [k for k in keyframes if k is not None]
                    encoded = iter(model.encode_images(np.stack(present)).float().cpu().numpy() if present else [])
                    stage_tokens: list[np.ndarray | None] = [None] * len(ep.keyframes)
                    for j, k in enumerate(keyframes):
                        if k is not None:
                            stage_tokens[j] = next(encoded).astype(np.float16)
                            if clean[i][j] is not None:
                                errors.append(float(np.mean((stage_tokens[j].astype(np.float32) - clean[i][j]) ** 2)))
                    tokens[i].append(stage_tokens)
        finally:
            model.train(was_training)
        self.tokens, self.step = tokens, int(step)
        return {
            "stage_count_match": float(np.mean(same_count)) if same_count else float("nan"),
            "latent_mse": float(np.mean(errors)) if errors else float("nan"),
        }

    # ---- persistence (inside a checkpoint's training_state/) -------------------------------
    def save(self, folder: Path) -> None:
        arrays: dict[str, np.ndarray] = {"step": np.array(-1 if self.step is None else self.step)}
        for i, samples in self.tokens.items():
            for s, stages in enumerate(samples):
                for j, t in enumerate(stages):
                    if t is not None:
                        arrays[f"{i}/{s}/{j}"] = t
            arrays[f"{i}/n"] = np.array([len(samples), len(samples[0]) if samples else 0])
        np.savez(folder / BANK_FILE, **arrays)

    @classmethod
    def load(cls, folder: Path) -> "SelfKeyframeBank":
        bank = cls()
        path = folder / BANK_FILE
        if not path.is_file():
            return bank
        with np.load(path) as data:
            step = int(data["step"])
            bank.step = None if step < 0 else step
            for key in data.files:
                if key.endswith("/n"):
                    i = int(key.split("/")[0])
                    n_samples, n_stages = (int(v) for v in data[key])
                    bank.tokens[i] = [
                        [data[f"{i}/{s}/{j}"] if f"{i}/{s}/{j}" in data.files else None for j in range(n_stages)]
                        for s in range(n_samples)
                    ]
        return bank


def _seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1, dtype=np.uint64)[0] % (2**63))
