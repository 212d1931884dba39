"""One episode of a suite's protocol, and the env a worker process plays it in: what the local
process pool (:mod:`ivlr_gym.evaluation.runner`) and Ray's actors (:mod:`ivlr_gym.evaluation.ray_pool`)
share."""

from __future__ import annotations

import pickle
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Callable

import gymnasium as gym
import numpy as np

from ivlr_gym.entry_points import TRACE_WRAPPER, load_entry_point
from ivlr_gym.envs.base import EpisodeSpec, SuiteEnv
from ivlr_gym.errors import IVLRError
from ivlr_gym.evaluation.config import EvalConfig, StressTest
from ivlr_gym.evaluation.oracle import (
    attach_oracle,
    record_fields,
    storyboard_rows,
)
from ivlr_gym.evaluation.results import EpisodeRecord
from ivlr_gym.trace import episode_storyboard, find_trace_hook


class EvaluationError(IVLRError, RuntimeError):
    """An episode failed with an exception and ``on_error="raise"``."""


def policy_name(policy: Any) -> str:
    return getattr(policy, "name", None) or type(policy).__name__


def prepare_env(env: gym.Env, policy: Any, stress: tuple[StressTest, ...] = (), trace_source: str = "self") -> gym.Env:
    """Attach the policy's trace generator when the env has none, the oracle-trace wrapper
    outside it (``trace_source`` other than ``self``), then the stress wrappers (which need the
    trace below them); bind privileged policies."""
    if find_trace_hook(env) is None and hasattr(policy, "generate_trace"):
        opts = {k: getattr(policy, k) for k in ("max_stages", "keyframe_size") if hasattr(policy, k)}
        wrapper = load_entry_point(TRACE_WRAPPER)
        env = wrapper(env, policy, **opts)  # the trace in obs at the policy's own resolution
    if trace_source != "self":
        env = attach_oracle(env, policy, trace_source)  # the expert's trace of the same episode
    for spec in stress:
        env = spec.wrap(env)
    if hasattr(policy, "bind"):
        policy.bind(env)
    return env


SUCCESS_KEYS = ("success", "success_once", "success_now")
"""What every adapter's step info must hold (``SuiteEnv.step`` writes them): the episode's
success under the suite's rule, whether any step succeeded, and the last step's success."""


def success_info(info: dict[str, Any], base: Any) -> dict[str, Any]:
    """The last step's success keys; an adapter (or a wrapper) that drops one is an error naming
    it — never a silent 0 in the table."""
    missing = [k for k in SUCCESS_KEYS if k not in info]
    if missing:
        raise KeyError(
            f"{type(base).__name__} (suite {getattr(base, 'suite', '?')!r}) returned step info without "
            f"{', '.join(missing)}; every ivlr_gym adapter's step() must report {', '.join(SUCCESS_KEYS)} "
            "(SuiteEnv.step does: does a wrapper replace info?)"
        )
    return {k: info[k] for k in SUCCESS_KEYS}


def run_episode(env: gym.Env, policy: Any, spec: EpisodeSpec, config: EvalConfig, env_id: str) -> EpisodeRecord:
    """Roll out one episode of the protocol; images are rendered only when someone reads them."""
    base: SuiteEnv = env.unwrapped
    start = time.perf_counter()
    policy.reset(seed=spec.seed)
    obs, info = env.reset(seed=spec.seed, options={"task_id": spec.task_id, "episode": spec.episode})
    reset_info = info
    trace, trace_seconds = info.get("trace"), info.get("trace_seconds")
    obs0 = np.array(obs["image"]) if config.storyboard else None
    wants = getattr(policy, "needs_images", lambda: True)
    frames = [_frame(obs)] if config.video else []
    policy_seconds, steps, done = 0.0, 0, False
    while not done:
        t0 = time.perf_counter()
        action = policy.act(obs)
        policy_seconds += time.perf_counter() - t0
        base.request_images(config.video or wants())
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        done = terminated or truncated
        if config.video:
            frames.append(_frame(obs))
    success_keys = success_info(info, base)
    record = EpisodeRecord(
        env_id=env_id,
        suite=base.suite,
        task_id=spec.task_id,
        task_name=base.task_name,
        episode=spec.episode,
        seed=spec.seed,
        success=bool(success_keys["success"]),
        length=steps,
        grasp=info.get("grasp"),
        success_once=bool(success_keys["success_once"]),
        success_at_end=bool(success_keys["success_now"]),
        success_rule=getattr(base, "success_rule", None),
        trace_seconds=trace_seconds,
        policy_ms_per_step=1000.0 * policy_seconds / max(steps, 1),
        wall_seconds=time.perf_counter() - start,
        finished_at=time.time(),
        trace_source=config.trace_source,
        **record_fields(reset_info),
    )
    if info.get("stress"):
        record.extra["stress"] = info["stress"]
    if reset_info.get("oracle_expert_extra"):  # the oracle's expert says why it failed
        record.extra["oracle_expert"] = reset_info["oracle_expert_extra"]
    extra = getattr(policy, "episode_extra", None)  # e.g. why a scripted expert's planner failed
    if extra is not None:
        record.extra.update(extra())
    torch = sys.modules.get("torch")  # a torch policy's closed loop can change with the thread count
    if torch is not None:
        record.extra["torch_threads"] = torch.get_num_threads()
    if config.out_dir is not None:
        stem = Path(config.out_dir) / f"task{spec.task_id:02d}_ep{spec.episode:03d}"
        if config.video and frames:
            import imageio.v2 as imageio

            imageio.mimsave(f"{stem}.mp4", frames, fps=base.control_freq, macro_block_size=1)  # real time
            record.video = f"{stem.name}.mp4"
        if config.storyboard and (trace is not None or "oracle_trace" in reset_info):
            rows = storyboard_rows(reset_info, config.trace_source)
            episode_storyboard(f"{stem}_trace.png", obs0, rows, base.render(), record.success, base.instruction)
            record.storyboard = f"{stem.name}_trace.png"
    return record


def _frame(obs: dict[str, np.ndarray]) -> np.ndarray:
    parts = [obs["image"]] + ([obs["wrist_image"]] if "wrist_image" in obs else [])
    return np.concatenate(parts, axis=1)


def failed_record(env_id: str, suite: str, task_names: list[str], spec: EpisodeSpec, error: str) -> EpisodeRecord:
    return EpisodeRecord(
        env_id=env_id,
        suite=suite,
        task_id=spec.task_id,
        task_name=task_names[spec.task_id],
        episode=spec.episode,
        seed=spec.seed,
        success=False,
        length=0,
        error=error,
    )


def describe_exception(exc: BaseException) -> str:
    return "".join(traceback.format_exception_only(type(exc), exc)).strip()


def build_worker_env(payload: bytes, rebind: bool) -> tuple[gym.Env, Any, EvalConfig]:
    """The env, policy and config a worker runs episodes with, from the pickled (env spec,
    policy, config): the env rebuilt from its full spec (kwargs, TimeLimit and wrappers
    included), prepared as in this process and warmed up; with ``rebind`` the policy is the
    env's trace generator, so the copy in the spec is replaced by it."""
    from ivlr_gym.registration import register_envs

    register_envs()  # the ids, in this fresh interpreter
    env_spec, policy, config = pickle.loads(payload)
    env = gym.make(env_spec)
    if rebind:
        find_trace_hook(env).trace_generator = policy
    env = prepare_env(env, policy, config.stress, config.trace_source)
    getattr(env.unwrapped, "warm_up", lambda: None)()  # simulator start-up is not an episode's time
    return env, policy, config


class EpisodePool:
    """What a pool of worker processes (:class:`~ivlr_gym.evaluation.runner.WorkerPool`) and one
    of Ray actors (:class:`~ivlr_gym.evaluation.ray_pool.RayPool`) share: the pickled payload
    every worker rebuilds its env from (:func:`build_worker_env`), how many workers the episodes
    need, and how a failed episode is recorded (through ``finish``, which writes every record).
    Subclasses take the same arguments, may give the workers stand-ins (:meth:`for_workers`) and
    add their own state after ``super().__init__``."""

    def __init__(
        self,
        env_id: str,
        env_spec: Any,
        policy: Any,
        rebind: bool,
        todo: list[EpisodeSpec],
        config: EvalConfig,
        base: SuiteEnv,
        finish: Callable[[EpisodeRecord], None],
    ) -> None:
        self.env_id, self.rebind, self.config, self.base, self.finish = env_id, rebind, config, base, finish
        env_spec, policy = self.for_workers(env_spec, policy)
        # plain pickle bytes, made once: multiprocessing's pickler would hand torch tensors over as
        # shared file descriptors, which a spawned worker fails to map ("unable to resize file");
        # the config travels here too, for a generator among its env_kwargs
        self.payload = pickle.dumps((env_spec, policy, config))
        self.todo = list(todo)
        """The episodes to run, in order."""
        self.workers = min(config.workers, len(todo))

    def for_workers(self, env_spec: Any, policy: Any) -> tuple[Any, Any]:
        """The env spec and policy the workers get (a subclass may hand them stand-ins)."""
        return env_spec, policy

    def record_failed(self, spec: EpisodeSpec, error: str) -> None:
        self.finish(failed_record(self.env_id, self.base.suite, self.base.task_names, spec, error))


def fatal_worker_error(message: str, tb: str) -> "EvaluationError":
    """A worker could not build its env: the same failure would repeat in every worker."""
    return EvaluationError(
        f"a worker could not build the env from env.spec ({message}). Make the env with "
        f"gym.make(id, ...) (a hand-applied TraceWrapper cannot be rebuilt: pass "
        f"trace_generator= to gym.make, or let evaluate() attach the policy's).\n{tb}"
    )
