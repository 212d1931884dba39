"""AdamW over the paper's module-specific learning rates, and its schedule as a plain function.

Why a function of the step and not a scheduler object: the learning rate at any step is then
obvious from the config, identical after a resume (the step is in the checkpoint), and the same
whatever the number of processes (accelerate would step a prepared scheduler once per process).
"""

from __future__ import annotations

import math

import torch

from ivlr_gym.training.config import OptimConfig

GROUP_LR = {"backbone": "backbone_lr", "action": "action_lr", "other": "lr"}
"""Parameter group → the OptimConfig field holding its peak learning rate."""


def lr_at(step: int, peak: float, cfg: OptimConfig, total_steps: int) -> float:
    """Linear warm-up from 0 to ``peak`` over ``warmup_steps``, then cosine from ``peak`` down to
    ``min_lr`` at ``total_steps`` (held there after)."""
    if cfg.warmup_steps > 0 and step < cfg.warmup_steps:
        return peak * (step + 1) / cfg.warmup_steps
    span = max(1, total_steps - cfg.warmup_steps)
    progress = min(1.0, (step - cfg.warmup_steps) / span)
    return cfg.min_lr + 0.5 * (peak - cfg.min_lr) * (1.0 + math.cos(math.pi * progress))


def make_optimizer(model: torch.nn.Module, cfg: OptimConfig) -> torch.optim.AdamW:
    """AdamW with one group per entry of :data:`GROUP_LR` (empty groups are left out)."""
    groups = []
    for name, params in model.param_groups().items():
        if params:
            groups.append({"params": params, "name": name, "peak_lr": getattr(cfg, GROUP_LR[name])})
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=tuple(cfg.betas), eps=cfg.eps, weight_decay=cfg.weight_decay)


def set_lr(optimizer: torch.optim.Optimizer, step: int, cfg: OptimConfig, total_steps: int) -> dict[str, float]:
    """Write each group's learning rate for ``step``; returns them by group name."""
    out = {}
    for group in optimizer.param_groups:
        group["lr"] = lr_at(step, group["peak_lr"], cfg, total_steps)
        out[group["name"]] = group["lr"]
    return out
