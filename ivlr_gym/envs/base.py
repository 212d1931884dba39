"""The unwrapped env every suite adapter derives from: the shared obs/action contract.

Subclasses bind a simulator through a handful of hooks (``_load_task``, ``_reset_backend``,
``_backend_step``, ``_proprio``, ``_render``, ``_success``); this class owns everything that
must behave the same on every suite: action validation, the step budget, the episode
identity derived from ``(task_id, episode, seed)``, success/termination semantics and
render-on-demand.

Success rule (``success_rule=``, one of :data:`SUCCESS_RULES`): ``first`` ends the episode at
the first successful step (LIBERO's official loop; ManiSkill's envs terminate on success too);
``end`` runs the whole budget and scores the final step (SimplerEnv's official evaluator);
``once`` runs the whole budget and scores any step (ManiSkill's evaluation protocol, its default
here: ``success_once`` with terminations ignored). ``info["success"]`` is the episode's success under the rule so far,
``info["success_once"]`` whether any step succeeded, ``info["success_now"]`` this step's.

Render on demand: rendering is most of a step's cost on a CPU (≈ 75 ms per LIBERO camera
against ≈ 15 ms of physics). ``request_images(False)`` makes the following steps skip the
cameras; their ``image``/``wrist_image`` entries are then all zeros and
``info["images_rendered"]`` is False. ``reset()`` always renders (the trace generator reads
o_0). A policy tells the evaluator which steps it reads images on (``needs_images()``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ivlr_gym.contract import (
    INSTRUCTION_BYTES,
    action_space,
    base_obs_spaces,
    encode_text,
    validate_action,
)


@dataclass(frozen=True)
class EpisodeSpec:
    """Everything that identifies one evaluation episode; the episode state derives from it."""

    task_id: int
    episode: int
    """Index of the trial within its task; LIBERO uses init state ``episode``."""
    seed: int


@dataclass
class ObjectLayout:
    """Task objects a stress test may move (name → position), the other objects a moved one must
    stay clear of (goal markers, fixtures), and the reachable table region (xy low, xy high)."""

    movable: dict[str, np.ndarray]
    obstacles: dict[str, np.ndarray]
    region: tuple[np.ndarray, np.ndarray]


SUCCESS_RULES = ("first", "end", "once")
"""See the module docstring."""


def episode_seed(base_seed: int, task_id: int, episode: int) -> int:
    """A seed that depends only on the episode's identity, never on how many resets ran."""
    return int(np.random.SeedSequence([base_seed, task_id, episode]).generate_state(1)[0])


class SuiteEnv(gym.Env):
    """Base class of the suite adapters (see the module docstring for the contract).

    Adapters take ``step_budget`` to override the suite's budget (``gym.make``'s own
    ``max_episode_steps`` adds gymnasium's TimeLimit instead, which the adapter does not see).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}
    suite: str = ""
    """Suite name as shown in result tables (e.g. ``LIBERO-Long``)."""
    has_wrist: bool = True
    has_grasp_metric: bool = False
    """Whether ``info["grasp"]`` is meaningful (SimplerEnv and ManiSkill report grasping)."""
    pos_scale: float = 0.05
    """Metres of end-effector motion per unit of normalised Δposition action."""
    default_success_rule: str = "first"
    """The suite's official rule (:data:`SUCCESS_RULES`), used unless ``success_rule`` is given."""

    def __init__(
        self,
        task_names: list[str],
        task_id: int | None,
        image_size: tuple[int, int] | int,
        max_episode_steps: int,
        render_mode: str | None = "rgb_array",
        success_rule: str | None = None,
    ) -> None:
        rule = success_rule or self.default_success_rule
        if rule not in SUCCESS_RULES:
            raise ValueError(f"success_rule={success_rule!r}; choose one of {SUCCESS_RULES} (see ivlr_gym.envs.base)")
        self.success_rule = rule
        if isinstance(image_size, (int, np.integer)) and not isinstance(image_size, bool):
            image_size = (image_size, image_size)
        if not (isinstance(image_size, (tuple, list)) and len(image_size) == 2
                and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 8
                        for v in image_size)):  # fmt: skip
            raise ValueError(
                f"image_size={image_size!r}; give an int >= 8 (square) or (height, width), e.g. image_size=128"
            )
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.task_names = list(task_names)
        if task_id is not None and (isinstance(task_id, bool) or not isinstance(task_id, (int, np.integer))):
            raise ValueError(
                f"task_id={task_id!r}; give an int task id (0..{len(self.task_names) - 1}) or None for the whole suite"
            )
        if (
            isinstance(max_episode_steps, bool)
            or not isinstance(max_episode_steps, (int, np.integer))
            or max_episode_steps < 1
        ):
            raise ValueError(f"max_episode_steps={max_episode_steps!r} (step_budget); give an int >= 1")
        if task_id is not None and not 0 <= task_id < len(self.task_names):
            raise ValueError(
                f"task_id={task_id} is out of range: {self.suite} has {len(self.task_names)} "
                f"tasks (0..{len(self.task_names) - 1})"
            )
        self.fixed_task_id = task_id
        self.max_episode_steps = int(max_episode_steps)
        self.render_mode = render_mode
        self.observation_space = spaces.Dict(base_obs_spaces(self.image_size, self.has_wrist))
        self.action_space = action_space()
        self.task_id: int = task_id if task_id is not None else 0
        self.episode: EpisodeSpec | None = None
        self._episodes_started = 0
        self._base_seed = 0
        self._elapsed = 0
        self._render_next = True
        self._grasped_ever = False
        self._success_once = False
        self._last_gripper = -1.0
        self._last_images: dict[str, np.ndarray] = {}
        self._instruction_bytes = np.zeros(INSTRUCTION_BYTES, np.uint8)

    # ---- public API beyond gymnasium ------------------------------------------------------
    @property
    def instruction(self) -> str:
        return self._instruction(self.task_id)

    @property
    def task_name(self) -> str:
        return self.task_names[self.task_id]

    @property
    def num_tasks(self) -> int:
        return len(self.task_names)

    @property
    def control_freq(self) -> float:
        """Control steps per second (one action per step), the rate an episode's video plays at.
        Adapters read it from their backend (LIBERO 20 Hz, ManiSkill tabletop 20 Hz, Bridge
        WidowX 5 Hz); an adapter without one uses ``metadata["render_fps"]``."""
        return float(self.metadata["render_fps"])

    def request_images(self, on: bool) -> None:
        """Render cameras on the following steps (True) or skip them (False)."""
        self._render_next = bool(on)

    def task_ids(self) -> list[int]:
        """The tasks this env covers (one when made with ``task_id``)."""
        return [self.fixed_task_id] if self.fixed_task_id is not None else list(range(self.num_tasks))

    def warm_up(self) -> None:
        """Start the simulator now instead of at the first reset (evaluation workers call it
        before their first episode, so start-up is not charged to that episode's timeout)."""

    def privileged_state(self) -> dict[str, Any]:
        """Object poses, gripper state and goal/eval predicates — for oracles and annotators."""
        raise NotImplementedError

    def movable_objects(self) -> dict[str, np.ndarray]:
        """Position (3,) of every task object :meth:`set_object_pose` may move (stress tests)."""
        raise NotImplementedError(f"{type(self).__name__} does not expose movable objects")

    def set_object_pose(self, name: str, pos, quat_wxyz=None) -> None:
        """Teleport a task object (at rest) to ``pos``; the next observation shows it there."""
        raise NotImplementedError(f"{type(self).__name__} cannot move objects")

    def object_layout(self) -> "ObjectLayout":
        """Where task objects are and may go — what the stale-trace stress test needs."""
        raise NotImplementedError(f"{type(self).__name__} does not describe its object layout")

    def observe(self) -> dict[str, np.ndarray]:
        """A fresh observation of the current state (after a wrapper changed the scene between
        steps); cameras render only if the current step asked for images."""
        if self.episode is None:
            raise RuntimeError("call reset() before observe()")
        return self._observation()

    def peek_start(self, task_id: int, episode: int) -> dict[str, np.ndarray]:
        """The first observation (images rendered) of another episode, after which the env is
        back at the start of the current one, counters included — for controls that hand a
        policy what another episode would have shown it (``foreign_trace``). Call it right after
        ``reset()``, before the first step: the current episode restarts from its seed."""
        if self.episode is None or self._elapsed:
            raise RuntimeError("peek_start works right after reset(), before the first step")
        current, counters = self.episode, (self._base_seed, self._episodes_started)
        try:
            other, _ = self.reset(options={"task_id": int(task_id), "episode": int(episode)})
        finally:
            self.reset(seed=current.seed, options={"task_id": current.task_id, "episode": current.episode})
            self._base_seed, self._episodes_started = counters
        return other

    def perturb_eef(self, delta_xyz) -> np.ndarray:
        """Displace the end effector by ``delta_xyz`` metres (stress test); returns the achieved
        displacement. The controller steps it takes do not count against the step budget."""
        delta = np.asarray(delta_xyz, dtype=np.float64).reshape(-1)
        if delta.shape != (3,) or not np.all(np.isfinite(delta)):
            raise ValueError(f"perturb_eef expects 3 finite numbers (metres), got {delta_xyz!r}")
        return self._perturb_eef(delta)

    # ---- gymnasium ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None:  # gymnasium semantics: an explicit seed restarts the sequence
            self._base_seed = int(seed)
            self._episodes_started = 0
        options = dict(options or {})
        task_id = options.pop("task_id", None)
        episode = options.pop("episode", None)
        if options:
            raise ValueError(f"unknown reset option(s) {sorted(options)}; known: task_id, episode")
        if task_id is None:
            if self.fixed_task_id is not None:
                task_id = self.fixed_task_id
            else:  # walk through the suite so one env covers it
                task_id = self._episodes_started % self.num_tasks
        if not 0 <= int(task_id) < self.num_tasks:
            raise ValueError(f"task_id={task_id} out of range 0..{self.num_tasks - 1} for {self.suite}")
        if episode is None:
            episode = self._episodes_started // (1 if self.fixed_task_id is not None else self.num_tasks)
        if seed is None:
            seed = episode_seed(self._base_seed, int(task_id), int(episode))
        self._episodes_started += 1
        self.task_id = int(task_id)
        self.episode = EpisodeSpec(self.task_id, int(episode), int(seed))
        self._instruction_bytes = encode_text(self.instruction, INSTRUCTION_BYTES)
        self._elapsed = 0
        self._grasped_ever = False
        self._success_once = False
        self._last_gripper = -1.0
        self._reset_backend(self.episode)
        self._render_next = True
        obs = self._observation()
        return obs, self._info(success=False, now=False)

    def step(self, action):
        if self.episode is None:
            raise RuntimeError("call reset() before step()")
        act = validate_action(action)
        self._last_gripper = float(act[6])
        self._backend_step(act)
        self._elapsed += 1
        now = bool(self._success())
        self._success_once = self._success_once or now
        # the grasp metric is "ever grasped": once true, or while the gripper is commanded open
        # (fingers opening hold nothing new), the contact pass is skipped
        if self.has_grasp_metric and not self._grasped_ever and self._last_gripper > 0:
            self._grasped_ever = bool(self._grasping())
        obs = self._observation()
        terminated = now and self.success_rule == "first"
        truncated = (not terminated) and self._elapsed >= self.max_episode_steps
        success = self._success_once if self.success_rule == "once" else now
        return obs, float(now), terminated, truncated, self._info(success=success, now=now)

    def render(self):
        if "image" not in self._last_images:
            self._last_images = self._render()
        return self._last_images["image"].copy()

    # ---- shared helpers -----------------------------------------------------------------
    def _observation(self) -> dict[str, np.ndarray]:
        if self._render_next:
            self._last_images = self._render()
            obs = {k: self._last_images[k].copy() for k in self._image_keys()}
        else:  # zeros say "not rendered"; fresh arrays, since callers may keep every obs
            self._last_images = {}  # render() must not hand out a frame of an earlier step
            shape = (*self.image_size, 3)
            obs = {k: np.zeros(shape, np.uint8) for k in self._image_keys()}
        self._images_fresh = self._render_next
        obs["state"] = np.asarray(self._proprio(), dtype=np.float32)
        obs["instruction"] = self._instruction_bytes.copy()
        return obs

    def _image_keys(self) -> tuple[str, ...]:
        return ("image", "wrist_image") if self.has_wrist else ("image",)

    def _info(self, success: bool, now: bool) -> dict[str, Any]:
        assert self.episode is not None
        info = {
            "success": success,
            "success_once": self._success_once,
            "success_now": now,
            "task_id": self.episode.task_id,
            "task_name": self.task_name,
            "episode": self.episode.episode,
            "seed": self.episode.seed,
            "elapsed_steps": self._elapsed,
            "images_rendered": self._images_fresh,
        }
        if self.has_grasp_metric:
            info["grasp"] = self._grasped_ever
        return info

    # ---- hooks --------------------------------------------------------------------------
    def _instruction(self, task_id: int) -> str:
        raise NotImplementedError

    def _reset_backend(self, episode: EpisodeSpec) -> None:
        raise NotImplementedError

    def _backend_step(self, action: np.ndarray) -> None:
        raise NotImplementedError

    def _proprio(self) -> np.ndarray:
        raise NotImplementedError

    def _render(self) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def _success(self) -> bool:
        raise NotImplementedError

    def _grasping(self) -> bool:
        return False

    def _eef_pos(self) -> np.ndarray:
        return np.asarray(self._proprio()[:3], dtype=np.float64)

    def _perturb_eef(self, delta: np.ndarray, tol: float = 0.002, max_steps: int = 30) -> np.ndarray:
        """Drive the end effector to start + delta with position-only actions, gripper held."""
        start = self._eef_pos()
        target = start + delta
        for _ in range(max_steps):
            err = target - self._eef_pos()
            if np.linalg.norm(err) < tol:
                break
            move = np.clip(err / self.pos_scale, -1.0, 1.0)
            self._backend_step(np.concatenate([move, np.zeros(3), [self._last_gripper]]).astype(np.float32))
        return self._eef_pos() - start
