"""Ray as the engine under :func:`ivlr_gym.evaluate` (``backend="ray"``).

Each of ``workers`` Ray actors builds one env from the evaluated env's spec (as a local worker
process does: :func:`~ivlr_gym.evaluation.runner.build_worker_env`) and runs one episode at a
time, so an env is built once per actor, on whichever node of the cluster has a free CPU. The
driver keeps the records, the folder and the resume logic of a local run: the same
``finish`` callback writes every record, so a folder begun by one backend is resumed by the
other. An actor that dies costs only its episode, which is run once more on a fresh actor and
then recorded failed; an episode past ``episode_timeout`` has its actor killed and is recorded
failed at once. Every episode is recorded exactly once.
"""

from __future__ import annotations

import collections
import os
import sys
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ivlr_gym.distributed import import_ray, ray_session
from ivlr_gym.envs.base import EpisodeSpec
from ivlr_gym.evaluation.episode import (
    EpisodePool,
    EvaluationError,
    build_worker_env,
    describe_exception,
    fatal_worker_error,
    run_episode,
)
from ivlr_gym.evaluation.results import EpisodeRecord

ATTEMPTS = 2
"""Runs an episode gets when its actor dies under it: the first and one retry."""

DIE_IN_EPISODE_ENV = "IVLR_EVAL_TEST_RAY_DIE_IN_EPISODE"
"""Tests only, read by the actors (set it where the Ray workers start): ``"<episode seed>:<marker
file>"`` — the actor running the episode of that seed exits in the middle of it, the first time
only (the marker file says it happened)."""


class EpisodeActor:
    """One env in one Ray worker process; ``run`` plays one episode and returns its record."""

    def __init__(self, env_id: str, payload: bytes, rebind: bool, sys_path: list[str]) -> None:
        self.env_id = env_id
        # the driver's import path, as a spawned local worker gets it (the policy's module may
        # live beside the driver's script): the folders that exist on this node
        sys.path.extend(p for p in sys_path if p not in sys.path and os.path.isdir(p))
        try:
            self.env, self.policy, self.config = build_worker_env(payload, rebind)
            self.error = None
        except Exception as exc:  # reported by ready(), so the driver stops the run
            self.error = (describe_exception(exc), traceback.format_exc())

    def ready(self) -> tuple[str, str] | None:
        return self.error

    def run(self, spec: dict[str, Any]) -> tuple:
        _maybe_die(spec)
        try:
            rec = run_episode(self.env, self.policy, EpisodeSpec(**spec), self.config, self.env_id)
            return ("ok", asdict(rec))
        except Exception as exc:
            return ("error", describe_exception(exc), traceback.format_exc())


def _maybe_die(spec: dict[str, Any]) -> None:
    hook = os.environ.get(DIE_IN_EPISODE_ENV)
    if not hook:
        return
    seed, _, marker = hook.partition(":")
    if str(spec["seed"]) == seed and not Path(marker).exists():
        Path(marker).write_text("died once\n")
        os._exit(3)


@dataclass
class _Running:
    actor: Any
    spec: EpisodeSpec
    since: float


class RayPool(EpisodePool):
    """Episodes of one evaluation on ``config.workers`` Ray actors (see the module docstring).
    The cluster is :func:`~ivlr_gym.distributed.ray_session`'s: the Ray this process already
    joined, else ``config.ray_address``, else ``RAY_ADDRESS``, else a fresh local one for the
    evaluation (never the cluster a killed run left recorded in Ray's temp folder)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:  # EpisodePool's arguments
        self.ray = import_ray()
        super().__init__(*args, **kwargs)
        self.pending = collections.deque(self.todo)
        self.attempts: collections.Counter = collections.Counter()
        self.booting: dict[Any, Any] = {}  # ready() ref -> actor
        self.idle: list[Any] = []
        self.running: dict[Any, _Running] = {}  # run() ref -> what it runs

    # ---- actors -------------------------------------------------------------------------------
    def spawn(self) -> None:
        actor = self.actor_class.remote(self.env_id, self.payload_ref, self.rebind, list(sys.path))
        self.booting[actor.ready.remote()] = actor

    def dispatch(self) -> None:
        while self.idle and self.pending:
            actor, spec = self.idle.pop(), self.pending.popleft()
            self.running[actor.run.remote(asdict(spec))] = _Running(actor, spec, time.monotonic())
        while self.pending and not self.idle and len(self.booting) + len(self.running) < self.workers:
            self.spawn()  # a replacement for an actor that died or was killed

    def retire(self, actor: Any) -> None:
        try:
            self.ray.kill(actor)
        except Exception:  # noqa: BLE001  (already gone)
            pass

    # ---- results ------------------------------------------------------------------------------
    def booted(self, ref: Any) -> None:
        actor = self.booting.pop(ref)
        try:
            error = self.ray.get(ref)
        except self.ray.exceptions.RayActorError as exc:
            raise EvaluationError(f"a Ray worker died while building the env: {exc}") from None
        if error is not None:
            raise fatal_worker_error(*error)
        self.idle.append(actor)

    def ran(self, ref: Any) -> None:
        job = self.running.pop(ref)
        try:
            result = self.ray.get(ref)
        except self.ray.exceptions.RayActorError:
            self.attempts[job.spec] += 1
            if self.attempts[job.spec] < ATTEMPTS:
                self.pending.appendleft(job.spec)  # its retry, on a fresh actor
            else:
                self.record_failed(job.spec, f"Ray worker died running it ({ATTEMPTS} attempts)")
            return
        self.idle.append(job.actor)
        if result[0] == "ok":
            self.finish(EpisodeRecord.from_dict(result[1]))
        elif self.config.on_error == "raise":
            raise EvaluationError(f"episode {asdict(job.spec)} failed in a Ray worker:\n{result[2]}")
        else:
            self.record_failed(job.spec, result[1])

    def check_timeouts(self) -> None:
        timeout = self.config.episode_timeout
        if timeout is None:
            return
        for ref, job in list(self.running.items()):
            if time.monotonic() - job.since > timeout:
                ready, _ = self.ray.wait([ref], timeout=0)  # it may have finished just now
                if ready:
                    continue
                del self.running[ref]
                self.retire(job.actor)
                self.record_failed(job.spec, f"episode timed out after {timeout:g} s (Ray worker killed)")

    # ---- the loop -----------------------------------------------------------------------------
    def run(self) -> None:
        with ray_session(self.config.ray_address) as ray:
            try:
                self.actor_class = ray.remote(num_cpus=1, max_restarts=0)(EpisodeActor)
                self.payload_ref = ray.put(self.payload)
                for _ in range(self.workers):
                    self.spawn()
                while self.pending or self.running:
                    self.dispatch()
                    refs = list(self.booting) + list(self.running)
                    if not refs:
                        continue
                    done, _ = ray.wait(refs, num_returns=1, timeout=0.5)
                    for ref in done:
                        (self.booted if ref in self.booting else self.ran)(ref)
                    self.check_timeouts()
            finally:
                for actor in [*self.booting.values(), *self.idle, *(j.actor for j in self.running.values())]:
                    self.retire(actor)
