"""Offline demonstrations for the ManiSkill3 tasks: roll out the scripted expert, keep successes.

Why the expert and not ManiSkill's joint-space motion-planning trajectories: the harness acts
through a normalised 7-D end-effector action, and a demo is only useful for training if its
actions are the ones a policy would send. :class:`policies.maniskill_expert.ManiSkillExpert`
plans with ManiSkill's own ``solve`` functions (mplib) and tracks the plan closed-loop *through
the harness action*, so the recorded actions replay in the harness env from the episode seed.

What a demo holds (LIBERO/robomimic layout, see :mod:`ivlr_gym.data.io.demo`), with L = T + 1
observation steps (the initial observation plus one after every action — UVD needs the final
frame as the goal):

* ``obs/agentview_rgb`` (L, H, W, 3) third-person camera (harness ``obs["image"]``),
  ``obs/eye_in_hand_rgb`` wrist camera when the env has one,
  ``obs/ee_states`` (L, 6) TCP position + axis-angle, ``obs/gripper_states`` (L, 2) fingers;
* ``actions`` (T, 7) harness actions;
* ``privileged/...`` (L, ...) ``objects/<actor>/pos``, ``objects/<actor>/quat_wxyz``,
  ``tcp_pos``, ``tcp_quat_wxyz``, ``qpos`` and ``evaluate/<key>`` for every entry of the
  task's ``evaluate()``.

Demo ids are ``demo_<k>`` for seed index k (episode seed ``episode_seed(seed, 0, k)``, stored
in the metadata), so a re-run of :func:`collect_maniskill` only plays the indices that are
missing from the file. Failed episodes are not stored; being deterministic, a re-run retries
(and fails) them again, bounded by ``max_attempts``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ivlr_gym.data.io.demo import Demo, DemoFormatError, demo_ids, read_demos, write_demos
from ivlr_gym.entry_points import make_expert
from ivlr_gym.envs.base import episode_seed
from ivlr_gym.writer_lock import holds_writer_lock

COLLECTOR = "ManiSkillExpert"


@dataclass
class CollectReport:
    """What one :func:`collect_maniskill` call did."""

    env_id: str
    out_path: str
    written: list[str] = field(default_factory=list)
    """Demo ids added by this call."""
    skipped: list[str] = field(default_factory=list)
    """Demo ids already in the file (resumed)."""
    failed_seeds: list[int] = field(default_factory=list)
    """Episode seeds whose rollout did not succeed (not stored)."""
    attempts: int = 0
    seconds: float = 0.0
    steps: int = 0

    @property
    def success_rate(self) -> float:
        """Successful rollouts / rollouts played by this call (NaN if none was played)."""
        return len(self.written) / self.attempts if self.attempts else float("nan")

    @property
    def demos_per_hour(self) -> float:
        """Stored demos per hour of wall time of this call (images, planning and writing included)."""
        return 3600.0 * len(self.written) / self.seconds if self.seconds > 0 else float("nan")

    def summary(self) -> str:
        if not self.attempts:  # nothing left to do: no rates to speak of
            return f"{self.env_id}: {len(self.skipped)} demos already present, none to collect → {self.out_path}"
        return (
            f"{self.env_id}: wrote {len(self.written)} demos ({len(self.skipped)} already present), "
            f"{self.attempts} rollouts, success rate {self.success_rate:.2f}, "
            f"{self.demos_per_hour:.0f} demos/hour, {self.steps} steps in {self.seconds:.1f} s "
            f"→ {self.out_path}"
        )


def demo_id_for(index: int) -> str:
    """The demo id of seed index ``index``."""
    return f"demo_{int(index)}"


def _stack(steps: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    """Per-step nested dicts → flat ``a/b`` keys of stacked arrays."""
    flat: dict[str, list[np.ndarray]] = {}

    def walk(d: dict[str, Any], prefix: str, i: int) -> None:
        for key, value in d.items():
            name = f"{prefix}{key}"
            if isinstance(value, dict):
                walk(value, name + "/", i)
            elif isinstance(value, (bool, int, float, np.ndarray, np.generic)):
                flat.setdefault(name, []).append(np.asarray(value))

    for i, step in enumerate(steps):
        walk(step, "", i)
    out = {}
    for key, values in flat.items():
        if len(values) != len(steps):
            continue  # an entry that is not present at every step cannot be stacked
        arr = np.stack(values)
        if arr.dtype == np.float64:
            arr = arr.astype(np.float32)
        out[key] = arr
    return out


def privileged_step(env: Any) -> dict[str, Any]:
    """The privileged state of the harness env now, as nested arrays (no Python-only values)."""
    state = dict(getattr(env, "unwrapped", env).privileged_state())
    state.pop("success", None)  # evaluate/success holds it
    return state


def fresh_reset(env: Any, seed: int) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Reset the harness env to ``seed`` on a newly built physics scene.

    Why: PhysX keeps contact/solver caches across ManiSkill's ordinary resets, so the same
    seed and actions diverge by ~0.5 mm depending on which episodes ran before — enough to
    turn a just-successful stack into a failure on replay. Rebuilding the scene
    (``reconfigure=True``) before every recorded and every replayed episode makes a replay
    independent of the env's history. The adapter does that on every reset unless it was made
    with ``deterministic_reset=False``; only then is the scene rebuilt here.
    """
    base = env.unwrapped
    if not getattr(base, "deterministic_reset", True):
        base.backend.reset(seed=int(seed), options={"reconfigure": True})
    return env.reset(seed=int(seed))


def rollout(env: Any, expert: Any, seed: int, images: bool = True, after_success: int = 0) -> tuple[Demo, bool]:
    """Play one expert episode from ``seed``; return the recorded demo (id ``"rollout"``) and success.

    It ends where the env ends it (``success_rule="first"``: at the first success), or, with
    ``after_success`` > 0 on an env that does not end at success, that many expert steps after
    the first success (or at the budget): on tasks whose success is the release, a demo that
    stops there holds one action that lets go."""
    inner = env.unwrapped
    if after_success and inner.success_rule == "first":
        raise ValueError("after_success needs an env that runs on after success (success_rule='once' or 'end')")
    obs, info = fresh_reset(env, seed)
    expert.reset(int(seed))
    inner.request_images(images)
    frames: dict[str, list[np.ndarray]] = {"agentview_rgb": [], "eye_in_hand_rgb": []}
    states, actions, priv = [], [], []

    def record(o: dict[str, np.ndarray]) -> None:
        if images:
            frames["agentview_rgb"].append(o["image"])
            if "wrist_image" in o:
                frames["eye_in_hand_rgb"].append(o["wrist_image"])
        states.append(np.asarray(o["state"], np.float32))
        priv.append(privileged_step(env))

    record(obs)
    success, first = False, None
    while True:
        action = np.asarray(expert.act(obs), np.float32)
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        record(obs)
        now = bool(info.get("success_now", info.get("success", False)))
        if now and first is None:
            first = len(actions)
        success = bool(info.get("success", False)) if not after_success else first is not None and now
        if terminated or truncated or (after_success and first is not None and len(actions) - first >= after_success):
            break
    state = np.stack(states)
    obs_out = {k: np.stack(v) for k, v in frames.items() if v}
    obs_out["ee_states"] = state[:, :6]
    obs_out["gripper_states"] = state[:, 6:8]
    demo = Demo(
        demo_id="rollout",
        actions=np.stack(actions),
        obs=obs_out,
        instruction=inner.instruction,
        success=success,
        dones=np.zeros(len(actions), np.uint8),
        rewards=np.zeros(len(actions), np.float32),
        privileged=_stack(priv),
    )
    demo.rewards[-1] = float(success)
    demo.dones[-1] = int(success)
    return demo, success


def _make_env(env_id: str, image_size: int, wrist: bool, low_poly_housing: bool = True, after_success: int = 0) -> Any:
    import gymnasium as gym

    from ivlr_gym.registration import register_envs

    register_envs()

    if not env_id.startswith("IVLR-ManiSkill-"):
        raise ValueError(
            f"collect_maniskill needs a harness ManiSkill env id like "
            f"'IVLR-ManiSkill-StackCube-v0', got {env_id!r}; list them with `ivlr-gym list-envs`"
        )
    rule = "once" if after_success else "first"  # a demo ends at its success, or runs on after it
    return gym.make(env_id, image_size=image_size, wrist=wrist, success_rule=rule, low_poly_housing=low_poly_housing)


def _existing(
    out_path: Path, env_id: str, seed: int, image_size: int | None = None, wrist: bool | None = None
) -> tuple[set[str], dict[str, Any]]:
    """Demo ids already in the file and the first demo's metadata (the file's settings)."""
    if not out_path.exists():
        return set(), {}
    ids = demo_ids(out_path)
    if not ids:
        return set(), {}
    first = read_demos(out_path, keys=["ee_states"], ids=ids[:1])[0]
    if first.env_id != env_id:
        raise DemoFormatError(
            f"{out_path} holds demos of {first.env_id!r}, not {env_id!r}; collect each env into its own file (--out)"
        )
    base = first.metadata.get("base_seed")
    if base is not None and int(base) != int(seed):
        raise DemoFormatError(
            f"{out_path} was collected with --seed {base}, not {seed}; demo ids would mean other "
            f"episodes. Re-run with --seed {base} or write to a new file"
        )
    for key, flag, want in (("image_size", "--image-size", image_size), ("wrist", "--no-wrist", wrist)):
        have = first.metadata.get(key)
        if want is not None and have is not None and have != want:
            raise DemoFormatError(
                f"{out_path} holds demos collected with {key}={have!r}, this collection asks for {key}={want!r}; "
                f"a file keeps one image size and camera set: use {flag} as before or write to a new file"
            )
    return set(ids), first.metadata


def _check_housing(out_path: Path, metadata: dict[str, Any], want: bool) -> None:
    """A file keeps one third-person rendering of the wrist-camera housing (exact or decimated)."""
    # files from before the decimated housing existed carry no key: their frames are exact
    have = bool(metadata.get("low_poly_housing", False)) if metadata.get("wrist") else False
    if have != want:
        raise DemoFormatError(
            f"{out_path} holds demos whose third-person frames draw the wrist-camera housing "
            f"{'decimated' if have else 'exactly'}, this collection draws it {'decimated' if want else 'exactly'}; "
            f"a file keeps one rendering: {'leave out' if have else 'pass'} --exact-housing as before "
            "or write to a new file"
        )


def _check_after_success(out_path: Path, metadata: dict[str, Any], want: int) -> None:
    """A file keeps one episode end (at the first success, or N steps after it)."""
    have = int(metadata.get("after_success", 0))  # files from before the option end at success
    if have != want:
        raise DemoFormatError(
            f"{out_path} holds demos recorded {have} steps past their first success, this collection asks "
            f"for {want}; a file keeps one episode end: use --after-success {have} as before or write to a new file"
        )


@holds_writer_lock("out_path", "collection", folder=False)
def collect_maniskill(
    env_id: str,
    n: int,
    out_path: str | Path,
    seed: int = 0,
    image_size: int = 128,
    wrist: bool = True,
    progress: bool = True,
    max_attempts: int | None = None,
    expert: Any = None,
    low_poly_housing: bool = True,
    after_success: int = 0,
) -> CollectReport:
    """Collect ``n`` successful expert demos of ``env_id`` into ``out_path`` (resumable).

    Seed indices k = 0, 1, ... are tried in order; ``demo_<k>`` already in the file are
    skipped, failures are skipped too, until the file holds ``n`` demos of this collection or
    ``max_attempts`` (default ``2 n + 10``) rollouts were played by this call. ``expert`` (an
    instance, a class or a ``"module:Class"`` string) replaces the scripted ManiSkill expert
    (:data:`ivlr_gym.entry_points.DEFAULT_EXPERTS`); it is bound to the env and closed at the end.
    ``low_poly_housing`` is the env's flag (the third-person frames draw the wrist camera's
    housing decimated; False: exactly, as files collected before the flag did).
    ``after_success``: expert steps recorded after the first success (:func:`rollout`); a demo
    counts only if it is still a success at its last step.

    Raises:
        ValueError: ``env_id`` is not a harness ManiSkill id.
        DemoFormatError: ``out_path`` holds another env's demos, another ``seed``'s, or frames
            of another image size, camera set or housing rendering.
    """
    from tqdm.auto import tqdm

    out_path = Path(out_path)
    present, settings = _existing(out_path, env_id, seed, int(image_size), bool(wrist))
    report = CollectReport(env_id=env_id, out_path=str(out_path))
    have = len(present)
    if have >= n:
        report.skipped = sorted(present)
        return report
    if present:
        _check_housing(out_path, settings, bool(low_poly_housing and wrist))
        _check_after_success(out_path, settings, int(after_success))
    limit = max_attempts if max_attempts is not None else 2 * n + 10
    t0 = time.perf_counter()
    env = _make_env(env_id, image_size, wrist, low_poly_housing, int(after_success))
    expert = make_expert("maniskill", expert)
    expert.bind(env)
    bar = tqdm(total=n, initial=have, disable=not progress, desc=f"collect {env_id}")
    try:
        k = 0
        while have < n and report.attempts < limit:
            demo_id = demo_id_for(k)
            if demo_id in present:
                report.skipped.append(demo_id)
                k += 1
                continue
            s = episode_seed(seed, 0, k)
            demo, ok = rollout(env, expert, s, after_success=int(after_success))
            report.attempts += 1
            report.steps += demo.num_steps
            if ok:
                demo.demo_id = demo_id
                demo.env_id = env_id
                demo.metadata = {
                    "episode_seed": s,
                    "seed_index": k,
                    "base_seed": int(seed),
                    "collector": COLLECTOR,
                    "image_size": int(image_size),
                    "wrist": bool(wrist),
                    "low_poly_housing": bool(env.unwrapped.low_poly_housing),
                    "after_success": int(after_success),
                    "backend_id": env.unwrapped.backend_id,
                }
                write_demos(out_path, [demo])
                report.written.append(demo_id)
                have += 1
                bar.update(1)
            else:
                report.failed_seeds.append(s)
            bar.set_postfix(rollouts=report.attempts, failed=len(report.failed_seeds))
            k += 1
    finally:
        bar.close()
        expert.close()
        env.close()
    report.seconds = time.perf_counter() - t0
    return report


@dataclass
class ReplayResult:
    """Outcome of replaying a stored demo's actions from its seed."""

    success: bool
    steps: int
    max_object_deviation: float
    """Largest distance (m) between a replayed and the recorded object position, any step."""
    max_tcp_deviation: float

    @property
    def deterministic(self) -> bool:
        return self.max_object_deviation < 1e-4 and self.max_tcp_deviation < 1e-4


def replay_check(demo: Demo, env_id: str | None = None, env: Any = None) -> ReplayResult:
    """Reset the harness env with the demo's seed, replay its actions, compare the states.

    ``env`` (a harness ManiSkill env) is reused when given; otherwise one is made for
    ``env_id`` (default ``demo.env_id``) without cameras being rendered.
    """
    seed = demo.metadata.get("episode_seed")
    if seed is None:
        raise DemoFormatError(
            f"demo {demo.demo_id!r} has no 'episode_seed' in its metadata; only demos written by "
            "collect_maniskill can be replayed from a seed"
        )
    own = env is None
    if own:
        env = _make_env(
            env_id or demo.env_id,
            int(demo.metadata.get("image_size", 64)),
            bool(demo.metadata.get("wrist", True)),  # panda_wristcam vs panda: other dynamics
        )
    try:
        fresh_reset(env, int(seed))
        env.unwrapped.request_images(False)
        objects = sorted(
            k[len("objects/") : -len("/pos")]
            for k in demo.privileged
            if k.startswith("objects/") and k.endswith("/pos")
        )
        dev_obj = dev_tcp = 0.0
        success, steps = False, 0

        def compare(i: int) -> None:
            nonlocal dev_obj, dev_tcp
            if i >= len(demo.privileged.get("tcp_pos", ())):
                return
            state = privileged_step(env)
            dev_tcp = max(dev_tcp, float(np.linalg.norm(state["tcp_pos"] - demo.privileged["tcp_pos"][i])))
            for name in objects:
                now = state["objects"].get(name)
                if now is not None:
                    ref = demo.privileged[f"objects/{name}/pos"][i]
                    dev_obj = max(dev_obj, float(np.linalg.norm(now["pos"] - ref)))

        compare(0)
        for i, action in enumerate(demo.actions):
            _, _, terminated, truncated, info = env.step(action)
            steps += 1
            compare(i + 1)
            success = bool(info.get("success", False))
            if terminated or truncated:
                break
        return ReplayResult(success, steps, dev_obj, dev_tcp)
    finally:
        if own:
            env.close()


def replay_demo(demo: Demo, env_id: str | None = None, env: Any = None) -> bool:
    """Whether replaying ``demo``'s actions from its stored seed succeeds (see :func:`replay_check`)."""
    return replay_check(demo, env_id, env).success
