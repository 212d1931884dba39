"""ManiSkill3 tabletop tasks on the CPU (PhysX) backend with end-effector delta control.

Action mapping to ManiSkill's ``pd_ee_delta_pose`` controller (root-aligned body frame):

* Δposition: unchanged (normalised, ±1 ↔ ±0.1 m);
* Δrotation: the harness sends axis-angle (±1 ↔ ±0.1 rad). ManiSkill 3.0 reads its rotation
  input as *XYZ Euler angles* and scales it by ``rot_lower = −0.1`` — a sign flip — so the
  adapter sends ``−euler_XYZ(0.1 · a) / 0.1``;
* gripper: flipped, since ManiSkill's normalised gripper action is +1 open / −1 closed and
  the harness uses −1 open / +1 close.

Success is the task's own ``evaluate()["success"]``; ``info["grasp"]`` is whether the task's
grasp flag (``is_grasped``, ``is_cubeA_grasped``, ...) was ever true in the episode — only on
tasks whose ``evaluate()`` has one (StackPyramid, LiftPegUpright, PegInsertionSide... do not).

Determinism: every reset rebuilds the scene (``reconfigure``) so an episode depends only on
its seed; see ``ManiSkillEnv._reset_options``.

Rendering: the env is made with ``obs_mode="state_dict"`` so physics steps never render;
camera frames are captured only when the observation is requested
(``SuiteEnv.request_images``). ``base_camera`` → ``image``, ``hand_camera`` → ``wrist_image``
(robot ``panda_wristcam``; ``wrist=False`` uses the one-camera ``panda``).
"""

from __future__ import annotations

import contextlib
import functools
import gc
import os
from typing import Any

import numpy as np

from ivlr_gym.contract import axis_angle_to_euler_xyz, quat_to_axis_angle
from ivlr_gym.envs.base import EpisodeSpec, ObjectLayout, SuiteEnv
from ivlr_gym.envs.low_poly import FlatMesh, low_poly
from ivlr_gym.envs.renderers import vulkan_error

INSTRUCTIONS = {
    "StackCube-v1": "pick up the red cube and stack it on top of the green cube",
    "StackPyramid-v1": "place the red cube next to the green cube and stack the blue cube on top of both",
    "PickCube-v1": "pick up the red cube and move it to the green goal position",
    "PushCube-v1": "push the cube forward into the target region",
    "PullCube-v1": "pull the cube back onto the target region",
    "PlugCharger-v1": "pick up the charger and plug it into the receptacle",
    "PegInsertionSide-v1": "pick up the peg and insert its orange end into the hole in the box",
    "LiftPegUpright-v1": "lift the peg lying on the table into an upright position",
    "PullCubeTool-v1": "use the L-shaped tool to pull the cube closer",
    "PlaceSphere-v1": "pick up the sphere and place it into the shallow bin",
}
BASELINE_EPISODE_STEPS = {
    # ManiSkill's own imitation-learning baselines (examples/baselines/diffusion_policy/
    # baselines.sh, the --max_episode_steps of each task): the protocol others report against.
    "PickCube-v1": 100,
    "PushCube-v1": 100,
    "StackCube-v1": 200,
    "PegInsertionSide-v1": 300,
}
EXPERT_EPISODE_STEPS = {
    # Tasks without a baseline budget: ManiSkill's registered budgets are tuned for RL with joint
    # control, and end-effector control along motion-planned paths needs longer; these cover the
    # scripted expert's paths.
    "StackPyramid-v1": 450,
    "PullCube-v1": 100,
    "PlugCharger-v1": 300,
    "LiftPegUpright-v1": 260,
    "PullCubeTool-v1": 350,
    "PlaceSphere-v1": 150,
}
MAX_EPISODE_STEPS = {**EXPERT_EPISODE_STEPS, **BASELINE_EPISODE_STEPS}
"""Default step budget of each task (``step_budget=`` overrides it)."""

POS_SCALE = 0.1
"""Metres per unit of normalised Δposition in ``pd_ee_delta_pose``."""
ROT_SCALE = 0.1
"""Radians per unit of normalised Δrotation in ``pd_ee_delta_pose``."""


def to_bool(x: Any) -> bool:
    """A batched (1,) torch/numpy flag as a Python bool."""
    return bool(x.item() if hasattr(x, "item") else x)


def to_numpy(x: Any) -> np.ndarray:
    """ManiSkill returns batched torch tensors even with one env: take env 0 as numpy."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    x = np.asarray(x)
    return x[0] if x.ndim > 0 and x.shape[0] == 1 else x


_SAPIEN_PID: int | None = None
"""The process that created a SAPIEN scene here (a fork of it inherits that state)."""


class _NoForcedCollect:
    """The ``gc`` module as ManiSkill's ``_clear`` sees it during a rebuild that skips its
    forced full collection (:meth:`ManiSkillEnv._scene_rebuild`)."""

    def __getattr__(self, name: str) -> Any:
        return getattr(gc, name)

    @staticmethod
    def collect(generation: int = 2) -> int:
        return 0


_NO_FORCED_COLLECT = _NoForcedCollect()


@functools.lru_cache(maxsize=4)
def _low_poly_mesh(filename: str) -> FlatMesh:
    """One decimation (or cache read) per mesh file and process: every reset rebuilds the scene."""
    return low_poly(filename)


def check_not_forked_from_sapien() -> None:
    """SAPIEN hangs for good creating a scene in a process forked from one that had created
    scenes (gymnasium's default ``fork`` context); fail at once with the fix instead."""
    if _SAPIEN_PID is not None and _SAPIEN_PID != os.getpid():
        raise RuntimeError(
            "this process was forked from one that had already created a ManiSkill (SAPIEN) env, "
            "and SAPIEN hangs in such a child. Start workers with spawn: gym.make_vec(id, n, "
            "vectorization_mode='async', vector_kwargs={'context': 'spawn'}), "
            "AsyncVectorEnv(fns, context='spawn') or multiprocessing.get_context('spawn'); or "
            "create no ManiSkill env in the parent before forking"
        )


def pose_in_frame(pose: Any, frame: Any) -> tuple[np.ndarray, np.ndarray]:
    """Position (3,) and wxyz quaternion (4,) of a ManiSkill ``pose`` expressed in ``frame``
    (both world-frame poses of one env): ``frame⁻¹ · pose``."""
    rel = frame.inv() * pose
    return to_numpy(rel.p).reshape(-1)[:3], to_numpy(rel.q).reshape(-1)[:4]


def harness_to_backend_action(action: np.ndarray) -> np.ndarray:
    """Harness action → ManiSkill ``pd_ee_delta_pose`` normalised action (see module docstring)."""
    out = np.array(action, dtype=np.float32, copy=True)
    out[3:6] = -axis_angle_to_euler_xyz(out[3:6] * ROT_SCALE) / ROT_SCALE
    out[6] = -out[6]
    return out


def grasp_keys(info: dict[str, Any]) -> list[str]:
    """The task's grasp entries of ``evaluate()`` (``is_grasped``, ``is_cubeA_grasped``...)."""
    return [k for k in info if k.startswith("is_") and "grasp" in k]


def grasp_flag(info: dict[str, Any]) -> bool:
    """True when any of the task's grasp entries is set."""
    return any(to_bool(info[k]) for k in grasp_keys(info))


class ManiSkillEnv(SuiteEnv):
    """One ManiSkill3 task as a single-task suite (``task_id`` is always 0)."""

    has_grasp_metric = True
    default_success_rule = "once"
    """ManiSkill's evaluation protocol (its docs' "evaluation" section and the baselines'
    eval envs: ``CPUGymWrapper``/``ManiSkillVectorEnv(ignore_terminations=True,
    record_metrics=True)``): every episode runs its whole budget; ``success_once`` is the
    reported rate, ``success_at_end`` the final step's."""
    pos_scale = POS_SCALE
    control_mode = "pd_ee_delta_pose"
    camera_keys = {"image": "base_camera", "wrist_image": "hand_camera"}

    def __init__(
        self,
        task: str = "StackCube-v1",
        task_id: int | None = None,
        image_size: int | tuple[int, int] = 128,
        wrist: bool = True,
        step_budget: int | None = None,
        render_mode: str | None = "rgb_array",
        deterministic_reset: bool = True,
        instruction: str | None = None,
        success_rule: str | None = None,
        low_poly_housing: bool = True,
        **backend_kwargs: Any,
    ) -> None:
        """``instruction``: the task's language instruction (required for a task outside
        :data:`INSTRUCTIONS`: a task id is not an instruction a language-conditioned policy
        was trained on). ``low_poly_housing`` (default): the third-person camera draws the wrist
        camera's housing as a decimated copy (:mod:`ivlr_gym.envs.low_poly`): that draw ≈ 3×
        faster on lavapipe, a few of its 64 px frame's pixels different from ManiSkill's own
        (docs/suites.md); ``False`` gives ManiSkill's frames bit for bit."""
        if instruction is None and task not in INSTRUCTIONS:
            raise ValueError(f"no instruction known for ManiSkill task {task!r}; pass instruction='...' to gym.make")
        self._task_instruction = instruction or INSTRUCTIONS.get(task, "")
        self.backend_id = task
        self.deterministic_reset = deterministic_reset
        self.low_poly_housing = bool(low_poly_housing) and wrist  # the housing comes with the wrist camera
        self._rebuilds = 0  # scene rebuilds so far (:meth:`_scene_rebuild`)
        self.suite = f"ManiSkill-{task.split('-v')[0]}"
        self.has_wrist = wrist
        budget = step_budget or MAX_EPISODE_STEPS.get(task) or self._registered_budget(task)
        super().__init__([task.split("-v")[0]], task_id, image_size, budget, render_mode, success_rule)
        self._backend_kwargs = backend_kwargs
        self._backend_env = None  # built on first use: see ``_ms``
        self._info_raw: dict[str, Any] = {}
        self._obs_raw: dict[str, Any] = {}

    # ---- backend --------------------------------------------------------------------------
    @staticmethod
    def _registered_budget(task: str) -> int:
        import gymnasium as gym
        import mani_skill.envs  # noqa: F401  (registers the tasks)

        steps = gym.spec(task).max_episode_steps
        if not steps:
            raise ValueError(f"ManiSkill registers no step budget for {task}; pass step_budget=N to gym.make")
        return int(steps)

    def _backend_make_kwargs(self) -> dict[str, Any]:
        h, w = self.image_size
        return dict(
            obs_mode="state_dict",
            control_mode=self.control_mode,
            sim_backend="physx_cpu",
            render_mode=None,
            robot_uids="panda_wristcam" if self.has_wrist else "panda",
            sensor_configs=dict(width=w, height=h),
        )

    @property
    def _ms(self):
        """The ManiSkill env, created on first use — not in ``__init__``, so a process that only
        reads an env's spaces (``gym.vector.AsyncVectorEnv``'s parent) never starts SAPIEN, and
        its forked workers can."""
        if self._backend_env is None:
            self._backend_env = self._make_backend(self.backend_id, self._backend_kwargs)
        return self._backend_env

    def warm_up(self) -> None:
        self._ms  # noqa: B018  (builds the SAPIEN scene)

    def _make_backend(self, task: str, extra: dict[str, Any]):
        import gymnasium as gym
        import mani_skill.envs  # noqa: F401  (registers the tasks)

        check_not_forked_from_sapien()

        kwargs = self._backend_make_kwargs()
        kwargs.update(extra)
        try:
            env = gym.make(task, **kwargs)
        except RuntimeError as exc:
            if any(word in str(exc).lower() for word in ("vulkan", "render", "device")):
                raise vulkan_error(exc) from exc
            raise
        global _SAPIEN_PID
        _SAPIEN_PID = os.getpid()
        return env.unwrapped

    @property
    def backend(self):
        """The unwrapped ManiSkill ``BaseEnv`` (batched torch API, one env)."""
        return self._ms

    @property
    def control_freq(self) -> float:
        """The task's own control frequency (20 Hz tabletop, 5 Hz Bridge twins)."""
        return float(self.backend.control_freq)

    def _instruction(self, task_id: int) -> str:
        return self._task_instruction

    # ---- hooks --------------------------------------------------------------------------
    def _reset_backend(self, episode: EpisodeSpec) -> None:
        with self._scene_rebuild():
            self._obs_raw, self._info_raw = self._ms.reset(seed=episode.seed, options=self._reset_options())
        self.has_grasp_metric = bool(grasp_keys(self._info_raw))

    FULL_GC_EVERY = 8
    """With a CPU render device, ManiSkill's forced ``gc.collect()`` runs on every 8th scene
    rebuild only (:meth:`_scene_rebuild`)."""

    @contextlib.contextmanager
    def _scene_rebuild(self):
        """Around a reset that rebuilds the scene: ManiSkill's ``_clear`` forces a full
        ``gc.collect()`` to hand CUDA memory back at once — on a CPU render device over the whole
        heap of an evaluation process (torch, the policy) for 60–75 % of the reset's time and no
        memory that Python's own collections would not free. With a CPU render device it runs on
        every :attr:`FULL_GC_EVERY`-th rebuild here (the old scenes, ≈ 4 MB each, wait at most that
        long); on CUDA, or with ``deterministic_reset=False``, it stays as ManiSkill has it.
        Garbage collection never touches the simulation, so episodes are unchanged."""
        import mani_skill.envs.sapien_env as sapien_env

        ms = self._ms
        if not self.deterministic_reset or ms.backend.render_device.is_cuda():
            yield
            return
        self._rebuilds += 1
        full = self._rebuilds % self.FULL_GC_EVERY == 0
        real = sapien_env.gc
        sapien_env.gc = real if full else _NO_FORCED_COLLECT
        try:
            yield
        finally:
            sapien_env.gc = real

    def _reset_options(self, **extra: Any) -> dict[str, Any]:
        """PhysX keeps contact/solver caches across plain resets, so the same seed and actions
        drift by ~0.5 mm depending on earlier episodes; rebuilding the scene (≈ 0.1–0.2 s here,
        :meth:`_scene_rebuild`) makes an episode depend on its seed alone.
        ``deterministic_reset=False`` skips it."""
        return {"reconfigure": True, **extra} if self.deterministic_reset else dict(extra)

    def _backend_step(self, action: np.ndarray) -> None:
        self._obs_raw, _, _, _, self._info_raw = self._ms.step(harness_to_backend_action(action))

    def _proprio(self) -> np.ndarray:
        # The backend step already computed tcp pose and qpos (state_dict obs): reuse them.
        x, y, z, qw, qx, qy, qz = self._obs_raw["extra"]["tcp_pose"].tolist()[0]
        fingers = self._obs_raw["agent"]["qpos"].tolist()[0][-2:]
        return np.array([x, y, z, *quat_to_axis_angle((qx, qy, qz, qw)), *fingers], dtype=np.float32)

    WRIST_MOUNT_HIDDEN = "camera_link"
    """The wrist camera's own housing (``panda_wristcam``): 425 k of the scene's 582 k triangles,
    rigidly behind that camera's lens, so it never shows in the wrist frame — hidden while the
    wrist camera draws (frames bit-identical, ``tests/test_render_speed.py``), ≈ 60 % of that
    camera's cost on lavapipe. The third-person camera sees it and draws it, or with
    ``low_poly_housing`` draws its decimated copy (:data:`LOW_POLY_NAME`) instead."""
    LOW_POLY_NAME = "ivlr_low_poly_housing"
    """Name of the render body that holds the housing's decimated copy (invisible but to the
    third-person camera's draw, so ManiSkill's own sensor and video paths never see it)."""

    def _render(self) -> dict[str, np.ndarray]:
        """ManiSkill's ``_get_obs_sensor_data`` for the cameras the obs holds, the same calls in
        the same order (one scene update, each camera's picture, its texture transform), except
        that the wrist camera draws without its own housing (:attr:`WRIST_MOUNT_HIDDEN`), and with
        ``low_poly_housing`` the third-person camera draws the housing's decimated copy."""
        ms = self._ms
        for obj in ms._hidden_objects:
            obj.hide_visual()
        ms.scene.update_render(update_sensors=True, update_human_render_cameras=False)
        wanted = {key: ms.scene.sensors[cam] for key, cam in self.camera_keys.items() if key in self._image_keys()}
        housing = self._wrist_housing()  # once per render: each camera's draw leaves it as it found it
        for key, sensor in wanted.items():
            hidden, shown = self._housing_swap(key, housing)
            for body, _ in hidden:
                body.visibility = 0.0
            for body in shown:
                body.visibility = 1.0
            try:
                sensor.capture()  # records the draw with the visibility of now
            finally:
                for body, visibility in hidden:
                    body.visibility = visibility
                for body in shown:
                    body.visibility = 0.0
        frames = {}
        for key, sensor in wanted.items():
            rgb = sensor.get_obs(depth=False, position=False, segmentation=False)["rgb"]  # no depth read-back
            frames[key] = np.ascontiguousarray(to_numpy(rgb), dtype=np.uint8)
        if ms.backend.render_device.is_cuda():
            import torch

            torch.cuda.synchronize()
        return frames

    def _housing_swap(self, key: str, housing: list[tuple[Any, float]]) -> tuple[list[tuple[Any, float]], list[Any]]:
        """What camera ``key`` draws differently from ManiSkill, given the visible ``housing``
        (:meth:`_wrist_housing`): (bodies hidden with their visibility, bodies shown) — the wrist
        camera hides the housing; with ``low_poly_housing`` the third-person camera swaps it for
        the decimated copy."""
        if key == "wrist_image":
            return housing, []
        if key == "image" and self.low_poly_housing:
            return housing, self._low_poly_housing(housing)
        return [], []

    def _housing_entities(self) -> list[Any]:
        """The :attr:`WRIST_MOUNT_HIDDEN` entities of the current scene (rebuilt by every
        deterministic reset, so looked up per render: a few µs)."""
        return [e for sub in self._ms.scene.sub_scenes for e in sub.entities if e.name == self.WRIST_MOUNT_HIDDEN]

    def _wrist_housing(self) -> list[tuple[Any, float]]:
        """(body, visibility) of the visible render bodies of :attr:`WRIST_MOUNT_HIDDEN` (not
        its decimated copy)."""
        import sapien

        bodies = []
        for entity in self._housing_entities():
            for body in entity.components:
                if isinstance(body, sapien.render.RenderBodyComponent) and body.name != self.LOW_POLY_NAME:
                    if body.visibility > 0:
                        bodies.append((body, body.visibility))
        return bodies

    def _low_poly_housing(self, housing: list[tuple[Any, float]] | None = None) -> list[Any]:
        """The decimated copy of each body of ``housing`` (default: :meth:`_wrist_housing`),
        attached to that body's entity (so it moves with the wrist) the first time a scene needs
        it, invisible outside the third-person draw."""
        import sapien

        copies = []
        for body, _ in self._wrist_housing() if housing is None else housing:
            entity = body.entity
            copy = next((c for c in entity.components if getattr(c, "name", None) == self.LOW_POLY_NAME), None)
            if copy is None:
                copy = sapien.render.RenderBodyComponent()
                copy.name = self.LOW_POLY_NAME
                for shape in body.render_shapes:
                    mesh = _low_poly_mesh(shape.filename)
                    small = sapien.render.RenderShapeTriangleMesh(
                        mesh.vertices, mesh.triangles, mesh.normals, mesh.uvs, shape.material
                    )
                    small.local_pose, small.scale = shape.local_pose, shape.scale
                    copy.attach(small)
                entity.add_component(copy)
                copy.visibility = 0.0
            copies.append(copy)
        return copies

    def _success(self) -> bool:
        return to_bool(self._info_raw.get("success", False))

    def _grasping(self) -> bool:
        return grasp_flag(self._info_raw)

    # ---- privileged access ----------------------------------------------------------------
    def privileged_state(self) -> dict[str, Any]:
        u = self._ms
        actors = {
            name: {"pos": to_numpy(a.pose.p), "quat_wxyz": to_numpy(a.pose.q)} for name, a in u.scene.actors.items()
        }
        evaluation = {k: to_numpy(v) for k, v in u.evaluate().items()}
        pose = u.agent.tcp.pose
        return {
            "tcp_pos": to_numpy(pose.p),
            "tcp_quat_wxyz": to_numpy(pose.q),
            "qpos": to_numpy(u.agent.robot.get_qpos()),
            "objects": actors,
            "evaluate": evaluation,
            "success": bool(evaluation.get("success", False)),
        }

    _FIXTURES = ("ground", "table-workspace")

    def movable_objects(self) -> dict[str, np.ndarray]:
        """The task's dynamic actors (cubes, pegs, …): kinematic goal markers and the scene's
        fixtures stay where the task put them."""
        return {
            name: to_numpy(a.pose.p).reshape(-1)[:3]
            for name, a in self._ms.scene.actors.items()
            if a.px_body_type == "dynamic" and name not in self._FIXTURES
        }

    TABLE_REGION = (np.array([-0.1, -0.1]), np.array([0.1, 0.1]))
    """xy square where ManiSkill's tabletop tasks (PushCube, PickCube, StackCube, …) spawn objects."""

    def object_layout(self) -> ObjectLayout:
        movable = self.movable_objects()
        obstacles = {
            name: to_numpy(a.pose.p).reshape(-1)[:3]
            for name, a in self._ms.scene.actors.items()
            if name not in movable and name not in self._FIXTURES
        }
        return ObjectLayout(movable, obstacles, self.TABLE_REGION)

    def set_object_pose(self, name: str, pos, quat_wxyz=None) -> None:
        import torch
        from mani_skill.utils.structs.pose import Pose

        movable = self.movable_objects()
        if name not in movable:
            raise KeyError(f"{name!r} is not a movable object here; objects: {sorted(movable)}")
        actor = self._ms.scene.actors[name]
        q = to_numpy(actor.pose.q).reshape(-1) if quat_wxyz is None else np.asarray(quat_wxyz, np.float32)
        p = torch.as_tensor(np.asarray(pos, np.float32).reshape(1, 3))
        actor.set_pose(Pose.create_from_pq(p, torch.as_tensor(q.reshape(1, 4))))
        actor.set_linear_velocity(torch.zeros(1, 3))
        actor.set_angular_velocity(torch.zeros(1, 3))

    def close(self) -> None:
        if getattr(self, "_backend_env", None) is not None:
            self._backend_env.close()
            self._backend_env = None
