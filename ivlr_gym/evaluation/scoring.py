"""Scoring a policy's own traces against oracle traces without acting (``ivlr-gym traces
score``): built on both the evaluator (:mod:`ivlr_gym.evaluation.runner`: episode specs, env
preparation) and the oracle wrapper (:mod:`ivlr_gym.evaluation.oracle`), which therefore do not
import each other."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Iterable

import gymnasium as gym

from ivlr_gym.evaluation.fidelity import EpisodeSpecificity, episode_specificity, fidelity_table, policy_encoder
from ivlr_gym.evaluation.oracle import check_oracle_support, release_oracle
from ivlr_gym.evaluation.runner import episode_specs, policy_name, prepare_env
from ivlr_gym.trace import find_trace_hook


@dataclass
class TraceScore:
    """One episode of :func:`score_traces`."""

    task_id: int
    episode: int
    seed: int
    expert_success: bool
    fidelity: dict[str, Any]
    self_seconds: float | None = None
    oracle_seconds: float | None = None


@dataclass
class TraceScores:
    """A checkpoint's self traces scored against the oracle traces of N episodes."""

    policy_name: str
    env_id: str
    scores: list[TraceScore] = field(default_factory=list)
    specificity: EpisodeSpecificity | None = None
    """Own-episode against other-episode keyframe error (two or more episodes with a self trace)."""

    def table(self) -> str:
        """Markdown: the means (the fidelity table), then one row per episode."""
        expert = sum(s.expert_success for s in self.scores) / len(self.scores) if self.scores else None
        lines = [fidelity_table([(self.policy_name, [s.fidelity for s in self.scores], expert)]), ""]
        if self.specificity is not None:
            lines += [self.specificity.sentence(), ""]
        lines += [
            "| Task | Episode | Seed | Self stages | Oracle stages | Caption acc. (%) | Keyframe PSNR (dB) "
            "| Latent MSE | Expert success |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for s in self.scores:
            f = s.fidelity
            acc = "–" if f["caption_accuracy"] is None else f"{100 * f['caption_accuracy']:.1f}"
            lines.append(
                f"| {s.task_id} | {s.episode} | {s.seed} | {f['self_stages']} | {f['oracle_stages']} | {acc} "
                f"| {_num(f['keyframe_psnr'], '.2f')} | {_num(f['keyframe_latent_mse'], '.4f')} | {s.expert_success} |"
            )
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        spec = None if self.specificity is None else self.specificity.to_dict()
        return {"policy": self.policy_name, "env_id": self.env_id, "specificity": spec,
                "episodes": [asdict(s) for s in self.scores]}  # fmt: skip


def _num(x: float | None, fmt: str) -> str:
    return "–" if x is None else format(x, fmt)


def score_traces(
    policy: Any,
    env: gym.Env | str,
    *,
    episodes: int = 5,
    seed: int = 0,
    tasks: Iterable[int] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    progress: bool = True,
) -> TraceScores:
    """Score ``policy``'s generated traces against oracle traces on the evaluation episodes
    ``evaluate(..., episodes, seed, tasks)`` would play, without acting: reset (the policy
    generates its trace from o_0), expert rollout, score; then every self trace against the
    other episodes' oracle traces (:func:`~ivlr_gym.evaluation.fidelity.episode_specificity`).

    Raises:
        ValueError: the suite has no scripted expert, or the policy generates no traces.
    """
    from tqdm.auto import tqdm

    own = isinstance(env, str)
    if own:
        from ivlr_gym.registration import make

        env = make(env, **(env_kwargs or {}))
    try:
        if find_trace_hook(env) is None and not hasattr(policy, "generate_trace"):
            raise ValueError(f"policy {policy_name(policy)} generates no traces (no generate_trace): nothing to score")
        check_oracle_support(env, "self+oracle")
        env_id = env.spec.id
        specs = episode_specs(env.unwrapped, episodes, tasks, seed)
        env = prepare_env(env, policy, (), "self+oracle")
        result = TraceScores(policy_name(policy), env_id)
        pairs = []
        for spec in tqdm(specs, disable=not progress, desc=f"score {env_id}"):
            policy.reset(seed=spec.seed)
            _, info = env.reset(seed=spec.seed, options={"task_id": spec.task_id, "episode": spec.episode})
            result.scores.append(
                TraceScore(spec.task_id, spec.episode, spec.seed, bool(info["oracle_expert_success"]),
                           info["trace_fidelity"], info.get("trace_seconds"), info.get("oracle_seconds"))
            )  # fmt: skip
            if info.get("self_trace") is not None:
                pairs.append((info["self_trace"], info["oracle_trace"]))
        if len(pairs) >= 2:
            mine, oracles = zip(*pairs)
            result.specificity = episode_specificity(mine, oracles, policy_encoder(policy))
    finally:
        release_oracle(env)
        if own:
            env.close()
    return result


__all__ = ["TraceScore", "TraceScores", "score_traces"]
