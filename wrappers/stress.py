"""Stress tests of paper §4 (and one beyond it): wrappers that disturb an episode after its trace
was generated, each seeded per episode and reporting what it did in ``info["stress"]``.

They sit *outside* the :class:`~wrappers.trace.TraceWrapper` — the trace must exist before it
can be masked or made stale — which is where ``ivlr_gym.evaluate(..., stress=...)`` puts them.
Every episode's randomness comes from ``(wrapper seed, episode seed)``, so an episode is the
same whichever worker or shard runs it.

- :class:`EEPerturbation`: once per episode, at a random step, the end effector is displaced
  by ``distance`` metres in a random direction (the paper: 2 cm).
- :class:`TraceMask`: a fraction of the cached trace's caption words (``mode="text"``) or of
  its keyframes (``mode="visual"``) is masked, stage order kept, by the very code that masks
  traces in training (:func:`ivlr_gym.training.augment.mask_trace`); ``mode="stages"`` drops
  whole stages (``rate=1``: the empty trace).
- :class:`ForeignTrace`: the trace the generator makes for another task's (or another trial's)
  first observation replaces the episode's own — the control that says whether a gain comes
  from the trace's content.
- :class:`StaleTrace`: one task object is moved to another free spot after the trace was
  generated, so the cached plan no longer matches the scene (the failure the paper names but
  does not measure).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from ivlr_gym.contract import decode_text
from ivlr_gym.model.tokenizer import MASK_TOKEN
from ivlr_gym.training.augment import mask_trace
from wrappers.trace import find_trace_wrapper


def episode_rng(seed: int, episode_seed: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), int(episode_seed) & 0xFFFFFFFF])


class _Stress(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Shared plumbing: the trace wrapper below, the suite env, the per-episode generator."""

    kind = "stress"

    def __init__(self, env: gym.Env, seed: int, **params: Any) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, seed=seed, **params)
        gym.Wrapper.__init__(self, env)
        self.seed = int(seed)
        self.report: dict[str, Any] = {}

    def _trace_wrapper(self):
        tw = find_trace_wrapper(self.env)
        if tw is None or tw.trace is None:
            raise RuntimeError(
                f"{type(self).__name__} needs a generated trace below it: wrap an env made with "
                "trace_generator=..., or pass stress=[...] to ivlr_gym.evaluate"
            )
        return tw

    def _rng(self) -> np.random.Generator:
        return episode_rng(self.seed, self.env.unwrapped.episode.seed)

    def _observe(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """``obs`` with the suite's keys re-observed after the scene changed (trace keys kept)."""
        return {**obs, **self.env.unwrapped.observe()}

    def _info(self, info: dict[str, Any]) -> dict[str, Any]:
        info.setdefault("stress", {})[self.kind] = dict(self.report)
        return info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, self._info(info)


class EEPerturbation(_Stress):
    """Displace the end effector once per episode, at a step drawn uniformly from
    ``[first_step, last_fraction · budget]``, by ``distance`` metres in a random direction.

    Directions are uniform on the upper half sphere (a downward push into the table would be a
    collision, not a perturbation); ``horizontal=True`` keeps them in the table plane. The
    controller steps of the displacement do not count against the budget. ``info["stress"]
    ["ee_perturbation"]`` holds the step, the commanded and the achieved displacement.
    """

    kind = "ee_perturbation"

    def __init__(
        self,
        env: gym.Env,
        distance: float = 0.02,
        first_step: int = 1,
        last_fraction: float = 0.5,
        horizontal: bool = False,
        seed: int = 0,
    ) -> None:
        if distance <= 0:
            raise ValueError(f"EEPerturbation distance must be > 0 metres, got {distance}")
        if not 0 < last_fraction <= 1:
            raise ValueError(f"EEPerturbation last_fraction must be in (0, 1], got {last_fraction}")
        super().__init__(
            env, seed, distance=distance, first_step=first_step, last_fraction=last_fraction, horizontal=horizontal
        )
        self.distance, self.first_step = float(distance), int(first_step)
        self.last_fraction, self.horizontal = float(last_fraction), bool(horizontal)
        self._at: int | None = None
        self._steps = 0

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        rng = self._rng()
        last = max(self.first_step, int(self.last_fraction * self.env.unwrapped.max_episode_steps))
        self._at = int(rng.integers(self.first_step, last + 1))
        v = rng.standard_normal(3)
        if self.horizontal:
            v[2] = 0.0
        v[2] = abs(v[2])
        self._delta = self.distance * v / np.linalg.norm(v)
        self._steps = 0
        self.report = {"step": self._at, "delta": self._delta.tolist(), "applied": False}
        return obs, self._info(info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        if self._steps == self._at and not (terminated or truncated):
            achieved = self.env.unwrapped.perturb_eef(self._delta)
            self.report.update(applied=True, achieved=np.asarray(achieved).tolist())
            obs = self._observe(obs)
        return obs, reward, terminated, truncated, self._info(info)


class TraceMask(_Stress):
    """Mask exactly ``rate`` of the cached trace's caption words (``mode="text"``, words become
    ``[MASK]``), of its keyframes (``mode="visual"``, the stage keeps its caption) or of its
    stages (``mode="stages"``, caption and keyframe go; ``rate=1`` leaves the empty trace), once
    per episode right after generation. The policy sees the masked trace in every observation."""

    kind = "trace_mask"
    MODES = ("text", "visual", "stages")

    def __init__(self, env: gym.Env, rate: float = 0.3, mode: str = "text", seed: int = 0) -> None:
        if mode not in self.MODES:
            raise ValueError(f"TraceMask mode must be one of {self.MODES}, got {mode!r}")
        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"TraceMask rate must be in [0, 1], got {rate}")
        super().__init__(env, seed, rate=rate, mode=mode)
        self.rate, self.mode = float(rate), mode

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        tw = self._trace_wrapper()
        original = tw.trace
        if self.mode == "stages":
            masked = original.drop_stages(self.rate, self._rng())
        else:
            text, visual = (self.rate, 0.0) if self.mode == "text" else (0.0, self.rate)
            masked = mask_trace(original, text, visual, self._rng(), exact=True)
        tw.set_trace(masked)
        obs = {**obs, **tw.trace_obs()}
        words = sum(len(s.caption.split()) for s in original.stages)
        keyframes = sum(s.keyframe is not None for s in original.stages)
        self.report = {
            "mode": self.mode,
            "rate": self.rate,
            "masked_words": sum(w == MASK_TOKEN for s in masked.stages for w in s.caption.split())
            if self.mode == "text"
            else 0,
            "words": words,
            "masked_keyframes": keyframes - sum(s.keyframe is not None for s in masked.stages),
            "keyframes": keyframes,
            "masked_stages": len(original) - len(masked),
            "stages": len(original),
        }
        info["trace"], info["trace_unmasked"] = masked, original
        return obs, self._info(info)


class ForeignTrace(_Stress):
    """Act on another episode's trace: the one the generator makes from the first observation
    (scene and instruction) of task ``task_id + task_offset`` (modulo the suite's tasks), trial
    ``episode + episode_offset``; the policy still sees its own scene and instruction. A control
    rather than a stress: a policy that scores as well on another task's trace as on its own
    does not use what its trace says. Costs one more trace generation and two resets an episode
    (LIBERO rebuilds the model on a task change)."""

    kind = "foreign_trace"

    def __init__(self, env: gym.Env, task_offset: int = 1, episode_offset: int = 0, seed: int = 0) -> None:
        if task_offset == 0 and episode_offset == 0:
            raise ValueError("ForeignTrace with task_offset=0 and episode_offset=0 is the episode's own trace")
        super().__init__(env, seed, task_offset=task_offset, episode_offset=episode_offset)
        self.task_offset, self.episode_offset = int(task_offset), int(episode_offset)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        tw = self._trace_wrapper()
        base = self.env.unwrapped
        own = base.episode
        task = (own.task_id + self.task_offset) % base.num_tasks
        trial = own.episode + self.episode_offset
        if task == own.task_id and trial == own.episode:
            raise ValueError(
                f"ForeignTrace: {base.suite} has {base.num_tasks} task(s), so task_offset={self.task_offset} "
                "lands on the episode's own task; add an episode_offset (another trial's trace)"
            )
        other = base.peek_start(task, trial)
        foreign = tw.generate(other)
        own_trace = tw.trace
        tw.set_trace(foreign)
        self.report = {
            "task_id": task,
            "episode": trial,
            "instruction": decode_text(other["instruction"]),
            "own_instruction": base.instruction,
        }
        info["trace"], info["trace_own"] = foreign, own_trace
        return {**obs, **tw.trace_obs()}, self._info(info)


class StaleTrace(_Stress):
    """After the trace is generated, move one task object (``object=None``: one drawn at
    random) by ``min_shift``–``max_shift`` metres in the table plane to a spot that is free —
    at least ``clearance`` from every other object, goal marker and the gripper — reachable
    (inside the adapter's ``object_layout().region``) and that does not already solve the task.
    The trace stays as generated; the policy's first observation shows the moved object. A
    policy without a trace meets the same move (a scripted expert that planned from the first
    observation has a stale plan too)."""

    kind = "stale_trace"

    def __init__(
        self,
        env: gym.Env,
        min_shift: float = 0.06,
        max_shift: float = 0.12,
        clearance: float = 0.05,
        object: str | None = None,
        seed: int = 0,
    ) -> None:
        if not 0 < min_shift <= max_shift:
            raise ValueError(f"StaleTrace needs 0 < min_shift <= max_shift, got {min_shift}, {max_shift}")
        super().__init__(env, seed, min_shift=min_shift, max_shift=max_shift, clearance=clearance, object=object)
        self.min_shift, self.max_shift = float(min_shift), float(max_shift)
        self.clearance, self.object = float(clearance), object

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)  # a trace below is generated before the move
        base = self.env.unwrapped
        layout = base.object_layout()
        if not layout.movable:
            raise RuntimeError(f"StaleTrace: {base.suite} task {base.task_name!r} has no movable object")
        rng = self._rng()
        names = sorted(layout.movable)
        name = self.object if self.object is not None else names[int(rng.integers(len(names)))]
        if name not in layout.movable:
            raise KeyError(f"StaleTrace object {name!r} is not movable here; objects: {names}")
        start = layout.movable[name]
        self.report = {"object": name, "from": start.tolist(), "applied": False}
        others = [p[:2] for n, p in {**layout.movable, **layout.obstacles}.items() if n != name]
        others.append(np.asarray(obs["state"][:2], np.float64))  # the gripper
        lo, hi = layout.region
        for attempt in range(200):
            angle, dist = rng.uniform(0, 2 * np.pi), rng.uniform(self.min_shift, self.max_shift)
            xy = start[:2] + dist * np.array([np.cos(angle), np.sin(angle)])
            if np.any(xy < lo) or np.any(xy > hi) or any(np.linalg.norm(xy - o) < self.clearance for o in others):
                continue
            base.set_object_pose(name, [xy[0], xy[1], start[2]])
            if base.privileged_state()["success"]:  # moved onto its goal: not a stress
                base.set_object_pose(name, start)
                continue
            moved = base.movable_objects()[name]
            self.report.update(
                applied=True,
                to=moved.tolist(),
                shift=float(np.linalg.norm(moved[:2] - start[:2])),
                attempts=attempt + 1,
            )
            obs = self._observe(obs)
            break
        # no spot found in 200 tries: reported as not applied, the episode runs unstressed
        return obs, self._info(info)


STRESS = {cls.kind: cls for cls in (EEPerturbation, TraceMask, StaleTrace, ForeignTrace)}


@dataclass(frozen=True)
class StressSpec:
    """A stress wrapper by name and parameters: picklable (worker processes rebuild it) and
    part of the evaluation identity, so a stressed run never resumes into a base run's folder."""

    kind: str
    params: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in STRESS:
            raise ValueError(f"unknown stress {self.kind!r}; known: {sorted(STRESS)}")
        self._check_params()

    def _check_params(self) -> None:
        """Each parameter is one of the wrapper's, of its default's type (ranges are checked when
        the wrapper is built, which ``evaluate`` does once before writing anything)."""
        import difflib
        import inspect
        import numbers

        sig = inspect.signature(STRESS[self.kind].__init__)
        known = {k: p.default for k, p in sig.parameters.items() if k not in ("self", "env")}
        for key, value in self.params:
            if key not in known:
                close = difflib.get_close_matches(key, list(known), n=1)
                hint = f" Did you mean {close[0]!r}?" if close else ""
                raise ValueError(
                    f"stress {self.kind!r} has no parameter {key!r}.{hint} Its parameters: {', '.join(known)}"
                )
            default = known[key]
            if isinstance(default, bool):
                ok = isinstance(value, bool)
            elif isinstance(default, numbers.Real):
                ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
            elif isinstance(default, str):
                ok = isinstance(value, str)
            else:
                ok = True
            if not ok:
                raise ValueError(
                    f"stress {self.kind!r} parameter {key}={value!r}: expected a {type(default).__name__} "
                    f"(default {default!r})"
                )

    @classmethod
    def parse(cls, text: str) -> "StressSpec":
        """``"trace_mask:rate=0.3,mode=visual"`` → a spec (values parsed as numbers where they are)."""
        kind, _, rest = text.partition(":")
        params = []
        for item in filter(None, rest.split(",")):
            key, eq, value = item.partition("=")
            if not eq:
                raise ValueError(f"stress parameter {item!r} in {text!r} is not key=value")
            params.append((key.strip(), _value(value.strip())))
        return cls(kind.strip(), tuple(params))

    def wrap(self, env: gym.Env) -> gym.Env:
        return STRESS[self.kind](env, **dict(self.params))

    def describe(self) -> dict[str, Any]:
        """Kind and every parameter, defaults included."""
        import inspect

        sig = inspect.signature(STRESS[self.kind].__init__)
        defaults = {k: p.default for k, p in sig.parameters.items() if p.default is not inspect.Parameter.empty}
        return {"kind": self.kind, **defaults, **dict(self.params)}

    @property
    def label(self) -> str:
        return self.kind + "".join(f" {k}={v}" for k, v in self.params)


def _value(text: str) -> Any:
    """A stress parameter's value: int, float, true/false/none, else a word (``mode=visual``);
    something that starts like a number but is not one (``rate=0,3``, ``rate=.3x``) is an error
    naming it, never a string."""
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    if re.match(r"^[-+]?\.?\d", text):
        raise ValueError(f"stress parameter value {text!r} starts like a number but is not one")
    return {"true": True, "false": False, "none": None}.get(text.lower(), text)
