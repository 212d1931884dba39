"""LIBERO demonstrations with nothing downloaded: the scripted expert acts, frames come later.

Why two phases: on this CPU one 128 px LIBERO camera costs ≈ 75 ms while a physics step costs
≈ 15 ms, so rendering both cameras at every acting step would dominate collection — and most
rollouts of a hard task are not even kept. The expert (:class:`policies.libero_expert.LiberoExpert`)
needs no images, so :func:`record_episode` plays an episode camera-free and stores the MuJoCo
state of every step; :func:`render_states` then restores those states in worker processes and
renders only the frames of successful episodes. Rendering of one demo overlaps the acting of the
next, so collection is bounded by rendering the stored frames.

A demo (LIBERO/robomimic layout, :mod:`ivlr_gym.data.io.demo`) holds, with L = T + 1 steps:

* ``obs/agentview_rgb``, ``obs/eye_in_hand_rgb`` (L, H, W, 3) in the env's image convention,
  ``obs/ee_states`` (L, 6), ``obs/gripper_states`` (L, 2);
* ``actions`` (T, 7), ``states`` (L, D) flattened MuJoCo states (``states[0]`` is the official
  init state after the settle steps), ``rewards``/``dones``;
* ``privileged/objects/<name>/pos`` and ``quat_wxyz`` for every object and fixture,
  ``tcp_pos``, ``gripper_qpos``, ``evaluate/is_<object>_grasped`` (both finger pads on it, as
  robosuite's grasp check) and
  ``goal/<k>`` (truth of the k-th BDDL goal predicate; the predicates are in the metadata).

Demo ids are ``task<t>_init<i>`` (task id, init-state index), so a re-run skips what the file
already holds and demos of every task of a suite can share one file.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import os
import time
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from ivlr_gym.data.collect.collect import CollectReport, _stack
from ivlr_gym.data.io.demo import Demo, DemoFormatError, demo_ids, read_demos, write_demos
from ivlr_gym.distributed import check_backend, ray_session
from ivlr_gym.entry_points import make_expert
from ivlr_gym.envs.base import episode_seed
from ivlr_gym.writer_lock import holds_writer_lock

COLLECTOR = "LiberoExpert"


def libero_demo_id(task_id: int, init: int, sampled_seed: int | None = None) -> str:
    """``task0_init3`` for official init state 3; ``task0_seed1_3`` for the 4th sampled start of
    base seed 1 (``init_states="sampled"``)."""
    if sampled_seed is None:
        return f"task{int(task_id)}_init{int(init)}"
    return f"task{int(task_id)}_seed{int(sampled_seed)}_{int(init)}"


def _reset_options(demo: Demo) -> dict[str, Any]:
    """``env.reset`` arguments that bring a demo's task back to its start (fixtures included)."""
    kwargs: dict[str, Any] = {
        "options": {"task_id": int(demo.metadata["task_id"]), "episode": int(demo.metadata.get("init_state", 0))}
    }
    if demo.metadata.get("init_states") == "sampled":
        kwargs["seed"] = int(demo.metadata["episode_seed"])
    return kwargs


# ---- acting ---------------------------------------------------------------------------------
NOISE_HOLD = 8
"""Steps one draw of the action noise lasts: a learned policy's error is a whole open-loop chunk
(8 actions), not one step, and the OSC would smooth a per-step draw away."""


class ActionNoise:
    """DART-style perturbation of the *executed* action (Laskey et al., 2017): N(0, σ²) on the
    Δposition entries, held for :data:`NOISE_HOLD` steps, clipped to [-1, 1]; rotation and gripper
    untouched. The demo stores the expert's action at every state it reached, so it teaches how to
    come back from the errors a cloned policy makes. The draws are a function of the episode's
    seed alone, so :func:`replay_libero` can recompute what was executed."""

    def __init__(self, sigma: float, seed: int) -> None:
        if not sigma >= 0:
            raise ValueError(f"action noise must be >= 0 (normalised Δposition units), got {sigma}")
        self.sigma = float(sigma)
        self._rng = np.random.default_rng([0x0DA27, int(seed)])
        self._step = 0
        self._draw = np.zeros(3)

    def __call__(self, action: np.ndarray) -> np.ndarray:
        if self._step % NOISE_HOLD == 0:
            self._draw = self._rng.normal(0.0, self.sigma, 3)
        self._step += 1
        out = np.array(action, np.float32)
        out[:3] = np.clip(out[:3] + self._draw, -1.0, 1.0)
        return out


def noise_seed(task_id: int, init: int, sampled_seed: int | None) -> int:
    """The action noise's seed of one episode (its start's seed for sampled starts)."""
    return episode_seed(0 if sampled_seed is None else sampled_seed, task_id, init)


def privileged_step(env: Any) -> dict[str, Any]:
    """Per-step privileged state of a LIBERO harness env, as flat arrays (see the module doc)."""
    inner = env.unwrapped.backend.env
    data = inner.sim.data
    out: dict[str, Any] = {}
    for name, body in inner.obj_body_id.items():
        out[f"objects/{name}/pos"] = np.array(data.body_xpos[body])
        out[f"objects/{name}/quat_wxyz"] = np.array(data.body_xquat[body])
    raw = env.unwrapped._raw_obs
    out["tcp_pos"] = np.array(raw["robot0_eef_pos"])
    out["gripper_qpos"] = np.array(raw["robot0_gripper_qpos"])
    held = env.unwrapped.grasped_objects()
    for name in inner.objects_dict:
        out[f"evaluate/is_{name}_grasped"] = np.array(name in held)
    for k, goal in enumerate(inner.parsed_problem["goal_state"]):
        out[f"goal/{k}"] = np.array(bool(inner._eval_predicate(goal)))
    return out


def record_episode(
    env: Any,
    expert: Any,
    task_id: int,
    init: int,
    live_images: bool = False,
    sampled_seed: int | None = None,
    action_noise: float = 0.0,
) -> tuple[Demo, bool]:
    """Play the expert from init state ``init`` of ``task_id`` without cameras; the demo holds
    states, proprio, actions and privileged state, but no frames yet (:func:`render_states`).
    With ``sampled_seed`` (an env made with ``init_states="sampled"``) the start is the ``init``-th
    one LIBERO's placement samplers draw for that base seed instead of an official state.
    With ``action_noise`` σ > 0 the env executes the expert's action plus :class:`ActionNoise`;
    the demo's actions stay the expert's.

    ``live_images=True`` renders both cameras at every step instead and stores the frames — the
    straightforward way, kept as the baseline of ``ivlr-gym bench collect``."""
    base = env.unwrapped
    if (sampled_seed is not None) != (getattr(base, "init_states", "official") == "sampled"):
        raise ValueError("sampled_seed needs an env made with init_states='sampled', and such an env needs it")
    seed = None if sampled_seed is None else episode_seed(sampled_seed, task_id, init)
    obs, _ = env.reset(seed=seed, options={"task_id": int(task_id), "episode": int(init)})
    expert.reset()
    sim = base.backend
    states, proprio, priv, actions = [sim.get_sim_state()], [obs["state"]], [privileged_step(env)], []
    frames: dict[str, list[np.ndarray]] = {"image": [obs["image"]], "wrist_image": [obs["wrist_image"]]}
    success = False
    noise = ActionNoise(action_noise, noise_seed(task_id, init, sampled_seed)) if action_noise else None
    while True:
        base.request_images(live_images)
        action = np.asarray(expert.act(obs), np.float32)
        obs, _, terminated, truncated, info = env.step(action if noise is None else noise(action))
        actions.append(action)
        states.append(sim.get_sim_state())
        proprio.append(obs["state"])
        priv.append(privileged_step(env))
        if live_images:
            frames["image"].append(obs["image"])
            frames["wrist_image"].append(obs["wrist_image"])
        success = bool(info.get("success", False))
        if terminated or truncated:
            break
    state = np.stack(proprio).astype(np.float32)
    t = len(actions)
    rewards = np.zeros(t, np.float32)
    dones = np.zeros(t, np.uint8)
    rewards[-1], dones[-1] = float(success), int(success)
    demo = Demo(
        demo_id=libero_demo_id(task_id, init, sampled_seed),
        actions=np.stack(actions),
        obs={"ee_states": state[:, :6], "gripper_states": state[:, 6:8]},
        instruction=base.instruction,
        env_id=env.spec.id if env.spec is not None else "",
        success=success,
        states=np.stack(states),
        rewards=rewards,
        dones=dones,
        privileged=_stack(priv),
        metadata={
            "task_id": int(task_id),
            "init_state": int(init),
            **({} if seed is None else {"init_states": "sampled", "episode_seed": int(seed)}),
            "task_name": base.task_name,
            "collector": COLLECTOR,
            "goal_predicates": [list(g) for g in base.backend.env.parsed_problem["goal_state"]],
            "expert_log": list(getattr(expert, "log", [])),
            "action_noise": float(action_noise),
        },
    )
    if live_images:
        attach_frames(demo, {k: np.stack(v) for k, v in frames.items()})
    return demo, success


# ---- rendering ------------------------------------------------------------------------------
_WORKER_ENV: Any = None


def _worker_init(env_kwargs: dict[str, Any], threads: int) -> None:
    global _WORKER_ENV
    import os

    # Mesa's software rasteriser (llvmpipe) spreads one render over every core by default;
    # with several render workers that oversubscribes the CPU, so each gets its share.
    os.environ.setdefault("LP_NUM_THREADS", str(threads))
    from ivlr_gym.envs.libero import LiberoEnv

    _WORKER_ENV = LiberoEnv(**env_kwargs)


def _render_chunk(task_id: int, states: np.ndarray, seed: int | None = None) -> dict[str, np.ndarray]:
    env = _WORKER_ENV
    placed = env.episode  # the reset the worker's fixtures come from (None before the first)
    if env._sim_task != task_id or (seed is not None and (placed is None or placed.seed != seed)):
        # a sampled start's seed places its fixtures: reset once per demo, not once per chunk
        env.reset(seed=seed, options={"task_id": int(task_id), "episode": 0})
    frames = [env.render_state(s) for s in states]
    return {k: np.stack([f[k] for f in frames]) for k in frames[0]}


class StateRenderer:
    """A pool of worker processes, each with its own LIBERO env, turning sim states into frames.

    ``submit(task_id, states)`` returns a future of ``{"image": (L, H, W, 3), "wrist_image": ...}``;
    the states are split into chunks so all workers share one demo's frames.
    """

    def __init__(self, env_kwargs: dict[str, Any], workers: int = 2, chunk: int = 32) -> None:
        import os

        self.chunk = int(chunk)
        workers = max(1, int(workers))
        self.pool = ProcessPoolExecutor(
            max_workers=workers,
            mp_context=mp.get_context("spawn"),
            initializer=_worker_init,
            initargs=(env_kwargs, max(1, (os.cpu_count() or 1) // workers)),
        )

    def submit(self, task_id: int, states: np.ndarray, seed: int | None = None) -> "_Frames":
        """``seed``: the episode seed of a sampled start (``init_states="sampled"``)."""
        parts = [
            self.pool.submit(_render_chunk, int(task_id), states[i : i + self.chunk], seed)
            for i in range(0, len(states), self.chunk)
        ]
        return _Frames(parts)

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> "StateRenderer":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


@dataclass
class _Frames:
    parts: list[Future]

    def result(self) -> dict[str, np.ndarray]:
        chunks = [p.result() for p in self.parts]
        return {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}


def render_states(
    env_kwargs: dict[str, Any], task_id: int, states: np.ndarray, workers: int = 2
) -> dict[str, np.ndarray]:
    """Frames of every state in ``states`` (one call; :class:`StateRenderer` to reuse workers)."""
    with StateRenderer(env_kwargs, workers) as r:
        return r.submit(task_id, states).result()


def attach_frames(demo: Demo, frames: dict[str, np.ndarray]) -> Demo:
    """The demo with rendered camera frames under LIBERO's obs keys."""
    demo.obs["agentview_rgb"] = frames["image"]
    if "wrist_image" in frames:
        demo.obs["eye_in_hand_rgb"] = frames["wrist_image"]
    return demo


class DeferredWriter:
    """Writes demos whose frames are still rendering: :meth:`put` submits a demo's states to the
    renderer and first writes the demo submitted before it, whose frames rendered while this one
    was acted — so rendering overlaps acting. :meth:`flush` writes the last one.

    Args:
        renderer: None stores the demos without frames.
        wrist: False drops the wrist camera's frames.
    """

    def __init__(self, out_path: str | Path, renderer: StateRenderer | None = None, wrist: bool = True) -> None:
        self.out_path, self.renderer, self.wrist = Path(out_path), renderer, wrist
        self._pending: tuple[Demo, _Frames | None] | None = None

    @property
    def waiting(self) -> bool:
        return self._pending is not None

    def put(self, demo: Demo, task_id: int) -> str | None:
        """Queue ``demo``; return the id of the demo this wrote, if any."""
        written = self.flush()
        seed = _reset_options(demo).get("seed")
        self._pending = (demo, self.renderer.submit(task_id, demo.states, seed) if self.renderer else None)
        return written

    def flush(self) -> str | None:
        """Write the queued demo (waiting for its frames); return its id, or None if none."""
        if self._pending is None:
            return None
        demo, frames = self._pending
        self._pending = None
        if frames is not None:
            got = frames.result()
            if not self.wrist:
                got.pop("wrist_image", None)
            attach_frames(demo, got)
        write_demos(self.out_path, [demo])
        return demo.demo_id


def _expert_name(expert: Any) -> str:
    """The expert as the failure log names it: its class (or entry-point string)."""
    if expert is None:
        return COLLECTOR
    if isinstance(expert, str):
        return expert.rpartition(":")[2]
    return expert.__name__ if isinstance(expert, type) else type(expert).__name__


# ---- rollouts in worker processes ------------------------------------------------------------
_ROLLOUT: Any = None


def _rollout_init(spec: tuple[str, dict[str, Any], Any]) -> None:
    global _ROLLOUT
    import gymnasium as gym

    from ivlr_gym.registration import register_envs

    register_envs()
    env_id, kwargs, expert = spec
    env = gym.make(env_id, **kwargs)
    expert = make_expert("libero", expert)
    expert.bind(env)
    _ROLLOUT = (env, expert)


def _rollout(job: tuple[int, int, int | None, float]) -> tuple[Demo, bool]:
    env, expert = _ROLLOUT
    task_id, init, sampled_seed, action_noise = job
    return record_episode(env, expert, task_id, init, sampled_seed=sampled_seed, action_noise=action_noise)


class RolloutPool:
    """Worker processes, each with its own env and expert, playing episodes camera-free."""

    def __init__(self, spec: tuple[str, dict[str, Any], Any], workers: int) -> None:
        self.pool = ProcessPoolExecutor(
            max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_rollout_init, initargs=(spec,)
        )

    def play(self, todo: Sequence[tuple[int, int]], sampled_seed: int | None, action_noise: float):
        """(demo, solved) of every (task, init) of ``todo``, in its order, as they come."""
        jobs = [(int(t), int(i), sampled_seed, float(action_noise)) for t, i in todo]
        return self.pool.map(_rollout, jobs)

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


class RolloutActor:
    """A Ray actor holding one env and expert (:func:`_rollout_init`'s), playing one episode a call."""

    def __init__(self, spec: tuple[str, dict[str, Any], Any]) -> None:
        _rollout_init(spec)

    def play(self, job: tuple[int, int, int | None, float]) -> tuple[Demo, bool]:
        return _rollout(job)


class RayRolloutPool:
    """:class:`RolloutPool` on Ray actors (``backend="ray"``), one episode at a time each, wherever
    the cluster has a free CPU; results come back in the order of ``todo`` (Ray's ``ActorPool``).
    An actor that dies stops the collection with its error: every demo before it is written, and
    the rerun plays the rest (episodes are functions of their seeds, so the file is the same)."""

    def __init__(self, spec: tuple[str, dict[str, Any], Any], workers: int, address: str | None) -> None:
        self._session = contextlib.ExitStack()
        self.ray = self._session.enter_context(ray_session(address))
        from ray.util import ActorPool

        actor = self.ray.remote(num_cpus=1, max_restarts=0)(RolloutActor)
        self.actors = [actor.remote(spec) for _ in range(workers)]
        self.pool = ActorPool(self.actors)

    def play(self, todo: Sequence[tuple[int, int]], sampled_seed: int | None, action_noise: float):
        jobs = [(int(t), int(i), sampled_seed, float(action_noise)) for t, i in todo]
        return self.pool.map(lambda actor, job: actor.play.remote(job), jobs)

    def close(self) -> None:
        for actor in self.actors:
            self.ray.kill(actor)
        self._session.close()


class FailureLog:
    """The starts the expert failed, beside the demo file (``<file>.failed.json``), so that a
    rerun does not play them again: an episode is a function of its seeds, so a failure repeats
    (a failing LIBERO episode runs its whole step budget). Kept per expert and action noise."""

    def __init__(self, out_path: Path, expert: str, action_noise: float) -> None:
        self.path = out_path.with_name(out_path.name + ".failed.json")
        self.key = {"expert": expert, "action_noise": float(action_noise)}
        self.ids: set[str] = set()
        if self.path.is_file():
            try:
                saved = json.loads(self.path.read_text())
            except (OSError, ValueError):
                saved = {}  # unreadable: the failures are played again, nothing else is lost
            if {k: saved.get(k) for k in self.key} == self.key:
                self.ids = set(saved.get("ids", []))

    def add(self, demo_id: str) -> None:
        self.ids.add(demo_id)
        tmp = self.path.with_name(f"{self.path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps({**self.key, "ids": sorted(self.ids)}, indent=1) + "\n")
        os.replace(tmp, self.path)  # atomic: a kill never leaves half a log


# ---- collection -----------------------------------------------------------------------------
@dataclass
class LiberoCollectReport(CollectReport):
    """:class:`CollectReport` plus the expert's success per task (init states tried → solved)."""

    per_task: dict[int, list[int]] = field(default_factory=dict)
    """task id → [successes, rollouts] of this call."""
    failed: list[str] = field(default_factory=list)
    """Ids (``task<t>_init<i>``) of the rollouts the expert did not solve (not stored)."""
    known_failures: list[str] = field(default_factory=list)
    """Ids not played again: the expert failed them in an earlier call (:class:`FailureLog`)."""

    def summary(self) -> str:
        text = super().summary()
        if self.known_failures:
            text += f"; {len(self.known_failures)} starts the expert failed before skipped (--retry-failed)"
        return text

    def table(self) -> str:
        rows = ["| Task | Expert success | Rollouts |", "|---|---|---|"]
        for task, (ok, n) in sorted(self.per_task.items()):
            rows.append(f"| {task} | {100.0 * ok / max(n, 1):.0f}% | {n} |")
        return "\n".join(rows)


@holds_writer_lock("out_path", "collection", folder=False)
def collect_libero(
    env_id: str,
    out_path: str | Path,
    inits: int | Sequence[int] = 10,
    tasks: Iterable[int] | None = None,
    image_size: int = 128,
    wrist: bool = True,
    workers: int = 2,
    render: bool = True,
    progress: bool = True,
    expert: Any = None,
    init_states: str = "official",
    seed: int = 0,
    action_noise: float = 0.0,
    low_poly_meshes: bool = False,
    rollout_workers: int = 1,
    retry_failed: bool = False,
    backend: str = "local",
    ray_address: str | None = None,
) -> LiberoCollectReport:
    """Roll the expert out from official init states (or sampled ones) and store the successful
    episodes.

    Args:
        env_id: a harness LIBERO id (``IVLR-LiberoLong-v0``).
        out_path: LIBERO-layout ``.hdf5`` (appended to; ids already there are skipped).
        inits: init-state indices per task (an int n means 0..n-1).
        tasks: task ids (default every task of the suite).
        workers: render processes (frames are rendered while the expert acts on the next episode).
        render: False stores states only (render later, or train from states).
        expert: an instance, a class or a ``"module:Class"`` string in place of the scripted
            LIBERO expert (:data:`ivlr_gym.entry_points.DEFAULT_EXPERTS`); it is bound to the env.
        init_states: ``"official"`` (the 50 states evaluations start from) or ``"sampled"``:
            ``inits`` new starts per task that LIBERO's placement samplers draw from ``seed``
            (demos for training that keep the official states held out).
        seed: base seed of the sampled starts (ignored for official ones).
        action_noise: σ of the DART-style noise on the executed Δposition (:class:`ActionNoise`;
            0: the expert's actions are executed as they are). A file keeps one setting.
        low_poly_meshes: frames drawn with the decimated visual meshes (the env's option: same
            physics, ≈ 5× cheaper renders, shading slightly different). A file keeps one setting.
        rollout_workers: processes that play the expert's episodes side by side (each its own env
            and expert; > 1 needs an expert given as None, a class or a string). The demos are
            those of one process, written in the same order: every episode is a function of
            its seeds. With cheap renders the expert's physics is a collection's cost.
        retry_failed: play again the starts an earlier call's expert failed (by default they are
            skipped: :class:`FailureLog`; retry after changing the expert).
        backend: ``"local"`` (``rollout_workers`` processes here) or ``"ray"``
            (``rollout_workers`` Ray actors, ``pip install 'ivlr-gym[distributed]'``; frames are
            still rendered by ``workers`` processes here). The demos are the same either way.
        ray_address: with ``backend="ray"``, the cluster to join (default: ``RAY_ADDRESS``, else a
            local Ray for the collection: :func:`ivlr_gym.distributed.ray_session`).
    """
    import gymnasium as gym
    from tqdm.auto import tqdm

    from ivlr_gym.registration import register_envs

    register_envs()

    if not env_id.startswith("IVLR-Libero"):
        raise ValueError(
            f"collect_libero needs a harness LIBERO env id like 'IVLR-LiberoLong-v0', got {env_id!r}; "
            "list them with `ivlr-gym list-envs`"
        )
    if isinstance(rollout_workers, bool) or not isinstance(rollout_workers, int) or rollout_workers < 1:
        raise ValueError(f"rollout_workers={rollout_workers!r}: give 1 (this process) or more")
    check_backend(backend, ray_address)
    parallel = rollout_workers > 1 or backend == "ray"
    if parallel and expert is not None and not isinstance(expert, (str, type)):
        raise ValueError(
            "rollout_workers > 1 (or backend='ray') rebuilds the expert in each worker: give it as a "
            "class or a 'module:Class' string, not an instance"
        )
    out_path = Path(out_path)
    present = set(demo_ids(out_path)) if out_path.exists() else set()
    if present:
        first = read_demos(out_path, keys=["ee_states"], ids=sorted(present)[:1])[0]
        if first.env_id and first.env_id != env_id:
            raise DemoFormatError(f"{out_path} holds demos of {first.env_id!r}, not {env_id!r}; use another --out")
        had = float(first.metadata.get("action_noise", 0.0))
        if had != float(action_noise):
            raise DemoFormatError(
                f"{out_path} holds demos collected with action noise {had}, not {action_noise}; "
                f"use another --out (or --action-noise {had} to add to it)"
            )
        drawn = bool(first.metadata.get("low_poly_meshes", False))
        if render and drawn != bool(low_poly_meshes):
            raise DemoFormatError(
                f"{out_path} holds frames drawn with low_poly_meshes={drawn}, not {bool(low_poly_meshes)}; "
                "use another --out (or the file's setting to add to it)"
            )
    play_kwargs = {"image_size": image_size, "init_states": init_states, "low_poly_meshes": bool(low_poly_meshes)}
    env = gym.make(env_id, **play_kwargs)
    base = env.unwrapped
    sampled_seed = int(seed) if init_states == "sampled" else None
    task_list = list(tasks) if tasks is not None else base.task_ids()
    init_list = list(range(inits)) if isinstance(inits, int) else [int(i) for i in inits]
    failures = FailureLog(out_path, _expert_name(expert), action_noise)
    known = set() if retry_failed else failures.ids
    starts = {(t, i): libero_demo_id(t, i, sampled_seed) for t in task_list for i in init_list}
    skip = present | known
    todo = [start for start, demo_id in starts.items() if demo_id not in skip]
    report = LiberoCollectReport(env_id=env_id, out_path=str(out_path))
    report.skipped = sorted(present)
    report.known_failures = sorted(known & set(starts.values()))
    rollouts = None
    if parallel and todo:
        spec = (env_id, play_kwargs, expert)
        if backend == "ray":
            rollouts = RayRolloutPool(spec, rollout_workers, ray_address)
        else:
            rollouts = RolloutPool(spec, rollout_workers)
    expert = make_expert("libero", expert)
    expert.bind(env)
    env_kwargs = {
        "suite": base.suite_key,
        "image_size": image_size,
        "image_convention": base.image_convention,
        "init_states": init_states,
        "low_poly_meshes": bool(low_poly_meshes),
    }
    renderer = StateRenderer(env_kwargs, workers) if render else None
    writer = DeferredWriter(out_path, renderer, wrist)
    t0 = time.perf_counter()

    def kept(demo_id: str | None) -> None:
        if demo_id is not None:
            report.written.append(demo_id)

    bar = tqdm(total=len(todo), disable=not progress, desc=f"collect {env_id}")
    try:
        if rollouts is None:
            played = (
                record_episode(env, expert, t, i, sampled_seed=sampled_seed, action_noise=action_noise) for t, i in todo
            )
        else:
            played = rollouts.play(todo, sampled_seed, action_noise)
        for (task_id, init), (demo, ok) in zip(todo, played):
            report.attempts += 1
            report.steps += demo.num_steps
            stat = report.per_task.setdefault(int(task_id), [0, 0])
            stat[1] += 1
            if ok:
                stat[0] += 1
                demo.metadata.update(
                    {
                        "image_size": int(image_size),
                        "wrist": bool(wrist and render),
                        "image_convention": base.image_convention,
                        "low_poly_meshes": bool(low_poly_meshes and render),
                    }
                )
                kept(writer.put(demo, task_id))
            else:
                report.failed.append(libero_demo_id(task_id, init, sampled_seed))
                failures.add(report.failed[-1])
            bar.update(1)
            bar.set_postfix(kept=len(report.written) + writer.waiting, failed=len(report.failed))
        kept(writer.flush())
    except BaseException:
        try:  # an interrupted run still stores the demo whose frames were rendering
            kept(writer.flush())
        except Exception:  # noqa: BLE001  (the original error is the one to report)
            pass
        raise
    finally:
        bar.close()
        if renderer is not None:
            renderer.close()
        if rollouts is not None:
            rollouts.close()
        env.close()
    report.seconds = time.perf_counter() - t0
    return report


# ---- replay ---------------------------------------------------------------------------------
def replay_libero(demo: Demo, env: Any = None) -> bool:
    """Restore the demo's first state in its task and replay its actions; True on success.

    ``env`` defaults to a new env of ``demo.env_id``. Works for the original LIBERO datasets too
    when their metadata names the task (``task_id``) — their ``states[0]`` is the init state.
    """
    import gymnasium as gym

    from ivlr_gym.registration import register_envs

    register_envs()
    if demo.states is None or "task_id" not in demo.metadata:
        raise DemoFormatError(
            f"demo {demo.demo_id!r} has no states or no task_id metadata; replay needs both "
            "(demos written by collect_libero have them)"
        )
    own = env is None
    if env is None:
        env = gym.make(demo.env_id, image_size=64, init_states=demo.metadata.get("init_states", "official"))
    try:
        base = env.unwrapped
        env.reset(**_reset_options(demo))
        base.restore_state(demo.states[0])
        success = False
        sigma = float(demo.metadata.get("action_noise", 0.0))
        seed = demo.metadata.get("episode_seed")
        if sigma and seed is None:
            seed = noise_seed(int(demo.metadata["task_id"]), int(demo.metadata.get("init_state", 0)), None)
        noise = ActionNoise(sigma, int(seed)) if sigma else None
        for action in demo.actions:  # what the env executed: the expert's action plus its noise
            base.request_images(False)
            _, _, terminated, truncated, info = env.step(action if noise is None else noise(action))
            success = bool(info.get("success", False))
            if terminated or truncated:
                break
        return success
    finally:
        if own:
            env.close()
