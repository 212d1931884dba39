"""One policy for every simulator process of an evaluation (``evaluate(..., workers=N,
policy_server=True)``): the design vla-eval and openpi's policy server use, so that N envs share
one model (one GPU) instead of loading N copies.

The evaluating process keeps the policy. Each env worker gets a :class:`ServedPolicy` in its place,
which keeps the action queue itself and sends the server only what needs the model: the trace at
reset (``generate_trace``), a chunk every K steps (``predict_chunk``) and the episode's extra
fields at its end. The server answers every request waiting at once as one batch — through the
policy class's ``predict_chunks(policies, observations)`` when it has one (a batched forward),
else one by one — each on the worker's own shallow copy of the policy, reset with the episode's
seed: per-episode state (RNG, caches) stays per worker, the weights are shared, and the records
equal those of workers that hold their own copy.

A policy is servable when it decodes chunks (``predict_chunk`` and ``chunk_size``, ACT's temporal
ensembling off) and needs no env (``bind``: scripted experts act on privileged state), and keeps
its per-episode state in what ``reset`` reassigns.
"""

from __future__ import annotations

import copy
import queue as queue_mod
import traceback
from collections import deque
from typing import Any

import numpy as np

from ivlr_gym.contract import ACTION_DIM
from ivlr_gym.evaluation.episode import describe_exception, policy_name

_NO_RESET = object()


def check_servable(policy: Any) -> None:
    """Raise ValueError unless ``policy`` can be served (see the module docstring)."""
    problems = []
    if not callable(getattr(policy, "predict_chunk", None)) or not isinstance(getattr(policy, "chunk_size", None), int):
        problems.append("it has no predict_chunk / chunk_size (a policies.base.ChunkedPolicy decodes chunks)")
    if getattr(policy, "temporal_ensemble", None) is not None:
        problems.append("temporal_ensemble decodes on every step from the live chunks; leave it unset")
    if callable(getattr(policy, "bind", None)):
        problems.append("it binds to the env it acts in (a privileged expert), which lives in the worker")
    if problems:
        raise ValueError(f"policy_server cannot serve {policy_name(policy)}: " + "; ".join(problems))


class ServedPolicy:
    """The policy as an env worker sees it: the action queue here, the model in the server."""

    def __init__(self, policy: Any) -> None:
        self.name = policy_name(policy)
        self.uses_images = bool(getattr(policy, "uses_images", True))
        self.chunk_size = int(policy.chunk_size)
        for attr in ("max_stages", "keyframe_size", "checkpoint"):
            if hasattr(policy, attr):
                setattr(self, attr, getattr(policy, attr))
        self._queue: deque[np.ndarray] = deque()
        self._reset: Any = _NO_RESET
        self._channel: tuple[int, Any, Any] | None = None
        self._seq = 0

    def connect(self, token: int, requests: Any, replies: Any) -> None:
        """Called in the worker: where its requests go and its answers come from."""
        self._channel = (token, requests, replies)

    # ---- the policy protocol ----------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        self._queue.clear()
        self._reset = seed  # sent with the episode's first request

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if not self._queue:
            chunk = np.asarray(self._ask("chunk", obs), dtype=np.float32).reshape(-1, ACTION_DIM)
            if len(chunk) == 0:
                raise RuntimeError(f"{self.name}.predict_chunk returned an empty chunk")
            self._queue.extend(chunk[: self.chunk_size])
        return self._queue.popleft()

    def needs_images(self) -> bool:
        return self.uses_images and not self._queue

    def episode_extra(self) -> dict[str, Any]:
        return self._ask("extra", None) or {}

    def _ask(self, kind: str, obs: Any) -> Any:
        if self._channel is None:
            raise RuntimeError("ServedPolicy is not connected to a policy server (evaluate(..., policy_server=True))")
        token, requests, replies = self._channel
        self._seq += 1
        reset, self._reset = self._reset, _NO_RESET
        requests.put((token, self._seq, kind, reset is not _NO_RESET, None if reset is _NO_RESET else reset, obs))
        while True:
            seq, status, value = replies.get()
            if seq == self._seq:  # an answer to a request of before a restart is dropped
                break
        if status == "error":
            raise RuntimeError(f"the policy server failed on a {kind} request: {value[0]}\n{value[1]}")
        return value


class ServedTracePolicy(ServedPolicy):
    """A :class:`ServedPolicy` whose policy is its own trace generator."""

    def generate_trace(self, obs: dict[str, np.ndarray]) -> Any:
        return self._ask("trace", obs)


def served_stand_in(policy: Any) -> ServedPolicy:
    """What the env workers get in ``policy``'s place."""
    check_servable(policy)
    return (ServedTracePolicy if callable(getattr(policy, "generate_trace", None)) else ServedPolicy)(policy)


class PolicyServer:
    """Answers the requests of the workers' :class:`ServedPolicy` s, batch by batch."""

    def __init__(self, policy: Any, ctx: Any) -> None:
        self.policy = policy
        self.requests = ctx.Queue()
        self.ctx = ctx
        self.replies: dict[int, Any] = {}
        self.copies: dict[int, Any] = {}
        self.next_token = 0
        self.batched = getattr(type(policy), "predict_chunks", None)

    def channel(self) -> tuple[int, Any, Any]:
        """A new worker's (token, request queue, its reply queue); a restarted worker gets a new
        token, so nothing its predecessor asked reaches it."""
        token, self.next_token = self.next_token, self.next_token + 1
        self.replies[token] = self.ctx.Queue()
        self.copies[token] = copy.copy(self.policy)
        return token, self.requests, self.replies[token]

    def serve(self, timeout: float) -> int:
        """Answer every request waiting (after up to ``timeout`` s for the first); how many."""
        try:
            batch = [self.requests.get(timeout=timeout)]
        except queue_mod.Empty:
            return 0
        while True:
            try:
                batch.append(self.requests.get_nowait())
            except queue_mod.Empty:
                break
        answers: dict[int, tuple[str, Any]] = {}
        chunks = []
        for i, (token, _, kind, reset, seed, obs) in enumerate(batch):
            if token not in self.copies:
                continue  # a worker that is gone
            try:
                if reset:
                    self.copies[token].reset(seed=seed)
                if kind == "chunk":
                    chunks.append(i)
                elif kind == "trace":
                    answers[i] = ("ok", self.copies[token].generate_trace(obs))
                else:
                    extra = getattr(self.copies[token], "episode_extra", None)
                    answers[i] = ("ok", extra() if extra is not None else None)
            except Exception as exc:  # the episode fails in its worker, which reports it
                answers[i] = ("error", (describe_exception(exc), traceback.format_exc()))
        answers.update(self._chunks([batch[i] for i in chunks], chunks))
        for i, (status, value) in answers.items():
            token, seq = batch[i][0], batch[i][1]
            self.replies[token].put((seq, status, value))
        return len(batch)

    def _chunks(self, requests: list[tuple], index: list[int]) -> dict[int, tuple[str, Any]]:
        if not requests:
            return {}
        policies = [self.copies[r[0]] for r in requests]
        observations = [r[5] for r in requests]
        if self.batched is not None and len(requests) > 1:
            try:
                out = self.batched(policies, observations)
                return {i: ("ok", np.asarray(c)) for i, c in zip(index, out)}
            except Exception as exc:
                error = ("error", (describe_exception(exc), traceback.format_exc()))
                return {i: error for i in index}
        answers = {}
        for i, policy, obs in zip(index, policies, observations):
            try:
                answers[i] = ("ok", np.asarray(policy.predict_chunk(obs)))
            except Exception as exc:
                answers[i] = ("error", (describe_exception(exc), traceback.format_exc()))
        return answers

    def retire(self, token: int) -> None:
        """Forget a worker that stopped (its copy and its queue)."""
        self.copies.pop(token, None)
        self.replies.pop(token, None)
