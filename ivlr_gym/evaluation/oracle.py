"""Oracle traces: the suite's scripted expert plays the evaluation's episode, and its rollout
becomes the trace — the ceiling a perfect planner would give the action decoder.

Why this exists: a trace-conditioned policy fails either because its generated trace is wrong
or because its decoder cannot use a right one. Acting on the pseudo-trace of the *same*
episode (what training taught the planner to produce) separates the two.

How an oracle trace is made, before the policy's episode starts (:class:`OracleTracer`):

1. a second env of the same kind (the evaluation env's id and make kwargs, the trace
   generator left out) is pinned to the episode's seed and ``task_id``/``episode`` options;
2. the suite's scripted expert (:data:`ivlr_gym.entry_points.DEFAULT_EXPERTS`) plays it
   through the demo collectors' own rollout (:func:`ivlr_gym.data.collect.collect.rollout`,
   :func:`ivlr_gym.data.collect.collect_libero.record_episode`; SimplerEnv, a ManiSkill backend, goes
   through the former, untested here) — frames, actions, proprio and privileged state, ending
   at the first success as a demo does;
3. the demo goes through the code ``ivlr-gym traces build`` runs
   (:func:`ivlr_gym.data.annotate.pseudotrace.trace_line`: UVD, the privileged captioner, the filters)
   and :func:`~ivlr_gym.data.annotate.pseudotrace.trace_from_line`, with ``traces build``'s defaults;
4. keyframes are resized to the trace wrapper's keyframe size.

:class:`OracleTraceWrapper` sits right outside the trace hook: at reset the hook generates the
policy's own trace as usual, then the wrapper builds the oracle trace and — when acting on it
— replaces the cached trace with it (``set_trace``), so stress wrappers above see the oracle
trace. Either way it scores the self trace against the oracle one
(:mod:`ivlr_gym.evaluation.fidelity`) and reports both traces in ``info``.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

from ivlr_gym.entry_points import DEFAULT_EXPERTS, TRACE_WRAPPER, load_entry_point, make_expert
from ivlr_gym.envs.base import EpisodeSpec
from ivlr_gym.evaluation.config import TRACE_SOURCES
from ivlr_gym.evaluation.fidelity import ImageEncoder, policy_encoder, score_trace
from ivlr_gym.trace import Trace, find_trace_hook, find_wrapper, resize_image

if TYPE_CHECKING:
    from ivlr_gym.data.io.demo import Demo


SPEC_ONLY_KWARGS = ("kind", "key", "trace_generator", "max_stages", "keyframe_size")
"""Make kwargs the expert's env does not take: the registry's own, and the trace hook's."""


def expert_kind(env: gym.Env) -> str | None:
    """The :data:`DEFAULT_EXPERTS` key of ``env``'s suite (``maniskill``, ``libero``), else None."""
    kind = env.spec.kwargs.get("kind") if env.spec is not None else None
    if kind is None:
        kind = type(env.unwrapped).__module__.rpartition(".")[2]
    return kind if kind in DEFAULT_EXPERTS else None


def check_oracle_support(env: gym.Env, trace_source: str = "oracle") -> str:
    """The expert kind of ``env``; a clear error when oracle traces cannot be made for it."""
    kind = expert_kind(env)
    if kind is None:
        suite = getattr(env.unwrapped, "suite", type(env.unwrapped).__name__)
        raise ValueError(
            f"trace_source={trace_source!r} needs a scripted expert, and {suite} has none "
            f"(experts exist for: {', '.join(sorted(DEFAULT_EXPERTS))}); use trace_source='self' "
            "(`--trace self`) on this suite"
        )
    if env.spec is None:
        raise ValueError(
            f"trace_source={trace_source!r} builds the expert's env from env.spec: make the env "
            "with gym.make(id, ...) or pass evaluate() its id"
        )
    return kind


@dataclass(frozen=True)
class PseudoTraceSettings:
    """How an expert rollout becomes a trace: ``ivlr-gym traces build``'s defaults, i.e. how
    the shipped training traces were made."""

    captioner: str | None = None
    """A :func:`ivlr_gym.data.annotate.captioners.make_captioner` name (None: privileged state)."""
    min_interval: int | None = None
    """UVD minimum stage length (None: :data:`ivlr_gym.data.annotate.pseudotrace.DEFAULT_MIN_INTERVAL`)."""
    camera: str | None = None
    view_transform: str = "none"

    def describe(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class OracleRollout:
    """The expert's play of one episode and the trace made from it."""

    trace: Trace
    expert_success: bool
    expert_steps: int
    seconds: float
    expert_extra: dict[str, Any] = field(default_factory=dict)
    """What the expert says about its episode (``episode_extra()``, e.g. ``expert_failure``)."""


class _PinnedReset(gym.Wrapper):
    """Every reset plays ``episode`` (its seed and its ``task_id``/``episode`` options) whatever
    the caller passes: the demo collectors reset with a seed (ManiSkill) or with options
    (LIBERO), and the evaluation's episode needs both to be reproduced exactly."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.episode: EpisodeSpec | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        ep = self.episode
        if ep is None:
            raise RuntimeError("_PinnedReset: set .episode before resetting")
        return self.env.reset(seed=ep.seed, options={"task_id": ep.task_id, "episode": ep.episode})


class OracleTracer:
    """Owns the expert and its env (built on first use, in whichever process uses it: every
    evaluation worker gets its own) and turns an episode into its oracle trace."""

    def __init__(
        self, env_id: str, make_kwargs: dict[str, Any], kind: str, settings: PseudoTraceSettings | None = None
    ) -> None:
        self.env_id, self.kind = env_id, kind
        # a demo ends at its success (as collect does): the traces training saw ended there too
        own = {k: v for k, v in make_kwargs.items() if k not in SPEC_ONLY_KWARGS}
        self.make_kwargs = {**own, "success_rule": "first"}
        self.settings = settings or PseudoTraceSettings()
        self._env: _PinnedReset | None = None
        self._expert: Any = None

    @classmethod
    def for_env(cls, env: gym.Env, settings: PseudoTraceSettings | None = None) -> "OracleTracer":
        kind = check_oracle_support(env)
        return cls(env.spec.id, dict(env.spec.kwargs), kind, settings)

    def _ready(self) -> tuple[_PinnedReset, Any]:
        if self._env is None:
            from ivlr_gym.registration import make, register_envs

            register_envs()
            self._env = _PinnedReset(make(self.env_id, **self.make_kwargs))
            self._expert = make_expert(self.kind)
            self._expert.bind(self._env)
        return self._env, self._expert

    def rollout(self, episode: EpisodeSpec) -> tuple["Demo", bool]:
        """The expert's demo of ``episode`` (frames of every camera, privileged state)."""
        env, expert = self._ready()
        env.episode = episode
        if self.kind == "libero":
            from ivlr_gym.data.collect.collect_libero import record_episode

            demo, ok = record_episode(env, expert, episode.task_id, episode.episode, live_images=True)
        else:
            from ivlr_gym.data.collect.collect import rollout

            demo, ok = rollout(env, expert, episode.seed)
        demo.env_id = self.env_id  # the captioner names objects by the env's task
        demo.demo_id = f"oracle_task{episode.task_id}_ep{episode.episode}"
        return demo, ok

    def trace(self, episode: EpisodeSpec, keyframe_size: tuple[int, int] | None = None) -> OracleRollout:
        """Play ``episode`` with the expert and annotate the rollout like ``traces build``."""
        from ivlr_gym.data.annotate.captioners import make_captioner
        from ivlr_gym.data.annotate.pseudotrace import DEFAULT_MIN_INTERVAL, trace_from_line, trace_line
        from ivlr_gym.data.annotate.uvd import UVDConfig

        start = time.perf_counter()
        demo, ok = self.rollout(episode)
        s = self.settings
        uvd = UVDConfig(min_interval=s.min_interval or DEFAULT_MIN_INTERVAL)
        line = trace_line(demo, make_captioner(s.captioner), uvd=uvd, camera=s.camera, view_transform=s.view_transform)
        trace = trace_from_line(line, demo, where=f"oracle trace of {demo.demo_id}")
        if keyframe_size is not None:
            for stage in trace.stages:
                if stage.keyframe is not None:
                    stage.keyframe = resize_image(stage.keyframe, keyframe_size)
        trace.metadata.update(
            {"source": "oracle", "expert": DEFAULT_EXPERTS[self.kind], "expert_success": ok,
             "expert_steps": demo.num_steps, "boundaries": line["boundaries"]}
        )  # fmt: skip
        extra = getattr(self._expert, "episode_extra", dict)()  # e.g. why the planner failed
        return OracleRollout(trace, ok, demo.num_steps, time.perf_counter() - start, dict(extra))

    def close(self) -> None:
        if self._expert is not None:
            getattr(self._expert, "close", lambda: None)()
        if self._env is not None:
            self._env.close()
        self._env = self._expert = None


def oracle_identity(env: gym.Env, trace_source: str, settings: PseudoTraceSettings | None = None) -> dict[str, Any]:
    """What an oracle trace depends on beyond the env (part of the evaluation identity)."""
    return {
        "expert": DEFAULT_EXPERTS[check_oracle_support(env, trace_source)],
        **(settings or PseudoTraceSettings()).describe(),
    }


class _NoSelfTrace:
    """The trace hook's generator when the policy generates none: oracle mode still needs the
    hook to carry the oracle trace in obs."""

    def generate_trace(self, obs: dict[str, np.ndarray]) -> Trace:
        return Trace([])


class OracleTraceWrapper(gym.Wrapper):
    """Builds the episode's oracle trace at every reset (see the module docstring).

    ``info`` of the reset gains ``oracle_trace``, ``self_trace`` (None when the policy made
    none), ``oracle_expert_success``, ``oracle_seconds`` and ``trace_fidelity`` (a
    :class:`~ivlr_gym.evaluation.fidelity.TraceFidelity` dict, None without a self trace).
    With ``act=True`` the cached trace — ``info["trace"]`` and the ``trace_*`` obs entries —
    is the oracle one.
    """

    def __init__(
        self,
        env: gym.Env,
        act: bool,
        tracer: OracleTracer | None = None,
        encode: ImageEncoder | None = None,
        self_trace: bool = True,
    ) -> None:
        super().__init__(env)
        hook = find_trace_hook(env)
        if hook is None or not hasattr(hook, "trace_obs"):
            raise TypeError(
                "OracleTraceWrapper goes outside a trace wrapper (wrappers.TraceWrapper) with set_trace and trace_obs"
            )
        self.hook, self.act, self.encode, self.has_self_trace = hook, bool(act), encode, self_trace
        self.tracer = tracer or OracleTracer.for_env(env)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        size = getattr(self.hook, "keyframe_size", None)
        oracle = self.tracer.trace(self.env.unwrapped.episode, size)
        mine = info.get("trace") if self.has_self_trace else None
        info.update(
            oracle_trace=oracle.trace,
            self_trace=mine,
            oracle_expert_success=oracle.expert_success,
            oracle_expert_extra=oracle.expert_extra,
            oracle_seconds=oracle.seconds,
            trace_fidelity=None if mine is None else score_trace(mine, oracle.trace, self.encode).to_dict(),
        )
        if self.act:
            self.hook.set_trace(oracle.trace)
            info["trace"] = oracle.trace
            if hasattr(self.hook, "max_stages"):
                info["trace_dropped_stages"] = max(len(oracle.trace) - self.hook.max_stages, 0)
            obs = {**obs, **self.hook.trace_obs()}
        return obs, info

    def close(self) -> None:
        self.tracer.close()
        super().close()


def attach_oracle(env: gym.Env, policy: Any, trace_source: str) -> gym.Env:
    """``env`` (already carrying the policy's trace hook, if it has one) with the oracle
    wrapper outside it; a hook is added when there is none, so obs carry the oracle trace."""
    if trace_source not in TRACE_SOURCES or trace_source == "self":
        raise ValueError(f"attach_oracle needs trace_source 'oracle' or 'self+oracle', got {trace_source!r}")
    tracer = OracleTracer.for_env(env)
    has_self = find_trace_hook(env) is not None
    if not has_self:
        opts = {k: getattr(policy, k) for k in ("max_stages", "keyframe_size") if hasattr(policy, k)}
        env = load_entry_point(TRACE_WRAPPER)(env, _NoSelfTrace(), **opts)
    return OracleTraceWrapper(
        env, act=trace_source == "oracle", tracer=tracer, encode=policy_encoder(policy), self_trace=has_self
    )


def release_oracle(env: gym.Env) -> None:
    """Close the expert's env of ``env``'s oracle wrapper, leaving the evaluated env open (it
    belongs to the caller)."""
    wrapper = find_wrapper(env, OracleTraceWrapper)
    if wrapper is not None:
        wrapper.tracer.close()


def record_fields(info: dict[str, Any]) -> dict[str, Any]:
    """The episode-record fields an oracle wrapper's reset info gives."""
    if "oracle_trace" not in info:
        return {}
    return {"oracle_expert_success": bool(info["oracle_expert_success"]), "fidelity": info.get("trace_fidelity")}


def storyboard_rows(info: dict[str, Any], trace_source: str) -> list[tuple[str, Trace]]:
    """The storyboard's trace rows: the one the policy acted on, then the other one."""
    acted = info.get("trace")
    rows: list[tuple[str, Trace]] = []
    if acted is not None:
        rows.append(
            (f"acted on: {'oracle (expert) trace' if trace_source == 'oracle' else 'self-generated trace'}", acted)
        )
    other = info.get("self_trace") if trace_source == "oracle" else info.get("oracle_trace")
    if other is not None:
        rows.append(
            ("self-generated trace (not acted on)" if trace_source == "oracle" else "oracle (expert) trace", other)
        )
    return rows


__all__ = [
    "OracleRollout",
    "OracleTraceWrapper",
    "OracleTracer",
    "PseudoTraceSettings",
    "TRACE_SOURCES",
    "attach_oracle",
    "check_oracle_support",
]
