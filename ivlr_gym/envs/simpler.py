"""SimplerEnv-WidowX: the four Bridge digital twins of ManiSkill3, with the Bridge protocol.

Protocol: 24 episodes per task (episode i is the twin's official setup ``episode_id`` i),
60 control steps (eggplant 120) at 5 Hz, success and grasp (``is_src_obj_grasped`` ever true)
both reported. Success follows SimplerEnv's own evaluator by default
(``success_rule="end"``): the episode runs its whole budget and the final step is scored, so a
policy that succeeds and then knocks the object off fails; ``success_rule="first"`` ends at the
first success instead, and every record also carries ``success_once``.

Assets: the twins read ManiSkill's ``bridge_v2_real2sim`` scenes and the ``widowx250s`` robot
from an asset folder laid out like ``$MS_ASSET_DIR`` (``<folder>/data/tasks/...``,
``<folder>/data/robots/widowx``): ``gym.make(id, asset_dir=...)``, else ``$MS_ASSET_DIR``,
else ManiSkill's ``~/.maniskill``. The folder is only read (it may be read-only). Without the
assets ``gym.make`` raises :class:`MissingAssetsError` naming the command that fetches them —
before ManiSkill would prompt on stdin — and removes the empty folder a failed download
leaves behind (it breaks later runs with a confusing ``FileNotFoundError``).

Stage: the flat-table tasks (Carrot, Spoon, Stack) stand on ``stages/bridge_table_1_v1.glb``,
the sink task (Eggplant) on ``bridge_table_1_v2.glb``. For where the v1 mesh is absent,
``stage="stand-in"`` (an explicit opt-in, never a fallback; it is used even where the mesh
exists) replaces it by a flat collision slab built in code, top at :data:`TABLE_TOP_Z`; the image
keeps the official real-image overlay (the stage is overlaid in every frame, so it never shows).
Such an env's ``suite`` — and so every episode record and result-table row — reads
``... [stand-in stage — not the official twin]``. The sink task has no stand-in: it needs its
stage and the eggplant's visual mesh.

Action mapping (``arm_pd_ee_target_delta_pose_align2_gripper_pd_joint_pos``, un-normalised
arm, deltas in the robot-base frame): harness Δxyz × 0.05 m and Δ axis-angle × 0.25 rad cover
the Bridge dataset's action range; the rotation goes to the controller as XYZ Euler angles (its
parametrisation, no scaling and so no sign flip here); gripper flipped (Bridge normalised
+1 open / −1 close). The controller adds each delta to its previous *target* pose
(``use_target``), not to the hand's current pose, as on the real Bridge WidowX.

Images: the ``3rd_view_camera`` renders at its calibrated 640×480 with the real-image
greenscreen overlay and is resized (stretched, as SimplerEnv's policies do) to ``image_size``;
rows top-down (upright), no flip; no wrist camera. The twins accept only the
``rgb+segmentation`` obs mode (the overlay needs the segmentation), so the backend is made in
that mode and then switched to ``state_dict``: physics steps never render, and the
segmentation pass is switched back on only while a frame is rendered.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from ivlr_gym.contract import axis_angle_to_euler_xyz
from ivlr_gym.envs.maniskill import ManiSkillEnv, grasp_flag, pose_in_frame, to_numpy
from ivlr_gym.errors import MissingAssetsError
from ivlr_gym.trace import resize_image

SIMPLER_TASKS = {
    "Spoon": ("PutSpoonOnTableClothInScene-v1", "put the spoon on the towel", 60),
    "Carrot": ("PutCarrotOnPlateInScene-v1", "put carrot on plate", 60),
    "Stack": ("StackGreenCubeOnYellowCubeBakedTexInScene-v1", "stack the green block on the yellow block", 60),
    "Eggplant": ("PutEggplantInBasketScene-v1", "put eggplant into yellow basket", 120),
}
ASSET_IDS = ("bridge_v2_real2sim", "widowx250s")
ASSET_TARGETS = {"bridge_v2_real2sim": "tasks/bridge_v2_real2sim_dataset", "widowx250s": "robots/widowx"}
"""Where each ManiSkill asset lies under ``<asset folder>/data`` (``DATA_SOURCES[uid].target_path``)."""
STAGES = {
    "Spoon": "bridge_table_1_v1.glb",
    "Carrot": "bridge_table_1_v1.glb",
    "Stack": "bridge_table_1_v1.glb",
    "Eggplant": "bridge_table_1_v2.glb",
}
"""The stage mesh (under ``bridge_v2_real2sim_dataset/stages/``) each task stands on."""
STAGE_CHOICES = ("official", "stand-in")
STAND_IN_NOTE = "stand-in stage — not the official twin"
POS_SCALE = 0.05
ROT_SCALE = 0.25
DOWNLOAD_COMMAND = " && ".join(f"python -m mani_skill.utils.download_asset {uid} -y" for uid in ASSET_IDS)

TABLE_TOP_Z = 0.865
"""World height of the stand-in slab's top. Calibrated from the tasks' own spawn heights: the
lowest collision-mesh bottom at spawn is the spoon's (0.8683; carrot 0.8697, plate 0.8695,
cloth 0.8700, 3 cm cubes 0.8725 — spawn z + the mesh's lowest vertex), and the twins drop
objects a few millimetres onto the table; 0.865 keeps every drop between 3 and 8 mm (the
cubes settle centred at 0.880, the plate at 0.865). The robot base stands at z = 0.870."""
SLAB_CENTER_XY = (-0.1, 0.0)
SLAB_HALF_SIZE = (0.6, 0.6, 0.025)
"""Half extents (m) of the slab: 1.2 m square (objects spawn within 0.1 m of (−0.16, 0); the
robot base is at (0.147, 0.028)), 5 cm thick."""


def asset_root(asset_dir: str | os.PathLike | None = None) -> Path:
    """The asset folder (the one holding ``data/``): ``asset_dir``, else ``$MS_ASSET_DIR``,
    else ManiSkill's default ``~/.maniskill``."""
    if asset_dir is not None:
        return Path(asset_dir).expanduser()
    return Path(os.environ.get("MS_ASSET_DIR") or Path.home() / ".maniskill")


def asset_paths(asset_dir: str | os.PathLike | None = None) -> dict[str, Path]:
    """Where each asset the Bridge twins need lies in the asset folder (see :func:`asset_root`)."""
    data = asset_root(asset_dir) / "data"
    return {uid: data / ASSET_TARGETS[uid] for uid in ASSET_IDS}


def stage_path(task: str, asset_dir: str | os.PathLike | None = None) -> Path:
    return asset_paths(asset_dir)["bridge_v2_real2sim"] / "stages" / STAGES[task]


def check_assets(paths: dict[str, Path] | None = None) -> None:
    """Raise MissingAssetsError naming the fetch command; remove empty leftover folders."""
    paths = asset_paths() if paths is None else paths
    missing = []
    for uid, path in paths.items():
        if path.is_dir() and not any(path.iterdir()):
            shutil.rmtree(path)  # a failed download's empty folder would pass ManiSkill's check
        if not path.exists():
            missing.append(f"{uid} ({path})")
    if missing:
        raise MissingAssetsError(
            "SimplerEnv-WidowX needs ManiSkill assets that are not on disk: "
            + ", ".join(missing)
            + f". Fetch them on a machine with internet access: `{DOWNLOAD_COMMAND}` "
            "(set MS_ASSET_DIR to put them elsewhere, then copy that folder here), or point "
            "gym.make(..., asset_dir=FOLDER) / MS_ASSET_DIR at a folder that holds them."
        )


def check_stage(task: str, stage: str, asset_dir: str | os.PathLike | None = None) -> None:
    """Raise MissingAssetsError when ``task``'s stage mesh is absent and ``stage`` cannot stand in."""
    if stage not in STAGE_CHOICES:
        raise ValueError(f"stage={stage!r}; choose one of {STAGE_CHOICES}")
    path = stage_path(task, asset_dir)
    if path.exists() or (stage == "stand-in" and task != "Eggplant"):
        return
    if task == "Eggplant":
        eggplant = asset_paths(asset_dir)["bridge_v2_real2sim"] / "custom/models/eggplant/textured.dae"
        raise MissingAssetsError(
            f"SimplerWidowX-Eggplant needs the sink stage {path} and the eggplant's visual mesh "
            f"{eggplant}, which are not on disk and have no stand-in. Fetch the official assets "
            f"on a machine with internet access: `{DOWNLOAD_COMMAND}`."
        )
    raise MissingAssetsError(
        f"SimplerWidowX-{task} needs the table stage {path}, which is not on disk. Either fetch "
        f"the official assets on a machine with internet access (`{DOWNLOAD_COMMAND}`, into "
        "MS_ASSET_DIR or the folder given as asset_dir=), or opt in to a flat collision slab "
        f"standing in for the table: gym.make(..., stage='stand-in') — its results are marked "
        f"'{STAND_IN_NOTE}'."
    )


def harness_to_bridge_action(action: np.ndarray) -> np.ndarray:
    """Harness 7-D action in [-1, 1] → Bridge WidowX controller units (m, rad, gripper +1 open)."""
    a = np.asarray(action, dtype=np.float32)
    euler = axis_angle_to_euler_xyz(a[3:6] * ROT_SCALE)
    return np.concatenate([a[:3] * POS_SCALE, euler, -a[6:7]]).astype(np.float32)


def bridge_metrics(info: dict[str, Any]) -> tuple[bool, bool]:
    """(success, grasp) of one Bridge ``evaluate()`` dict."""
    return bool(to_numpy(info.get("success", False))), grasp_flag(info)


# ---- the backend: ManiSkill's own twin class, bound to an asset folder ---------------------
@contextlib.contextmanager
def bound_assets(root: Path):
    """ManiSkill fixes its asset folder when it is imported (``mani_skill.ASSET_DIR``, the Bridge
    module's ``BRIDGE_DATASET_ASSET_PATH``, the WidowX's ``urdf_path``); this points those at
    ``root/data`` while a twin loads (construction, scene rebuilds), then restores them."""
    from mani_skill.agents.robots.widowx.widowx import WidowX250S
    from mani_skill.envs.tasks.digital_twins.bridge_dataset_eval import base_env

    data = root / "data"
    saved = (base_env.BRIDGE_DATASET_ASSET_PATH, WidowX250S.urdf_path)
    base_env.BRIDGE_DATASET_ASSET_PATH = data / ASSET_TARGETS["bridge_v2_real2sim"]
    WidowX250S.urdf_path = str(data / ASSET_TARGETS["widowx250s"] / "wx250s.urdf")
    try:
        yield
    finally:
        base_env.BRIDGE_DATASET_ASSET_PATH, WidowX250S.urdf_path = saved


def _stand_in_builder_class():
    from mani_skill.utils.building.actor_builder import ActorBuilder

    class StandInStageBuilder(ActorBuilder):
        """Builds the twin's ``arena`` actor as a flat slab: the stage mesh's collision and
        visual are dropped, a box takes their place (at the world pose of the stand-in table)."""

        def _check(self, filename: str) -> None:
            if Path(filename).parent.name != "stages":
                raise RuntimeError(
                    f"the stand-in stage expected the twin's first actor to be its stage, got {filename}: "
                    "ManiSkill's BaseBridgeEnv._load_scene changed (ivlr_gym.envs.simpler supports 3.0.1)"
                )

        def add_nonconvex_collision_from_file(self, filename, *args, **kwargs):
            self._check(filename)
            return self

        def add_visual_from_file(self, filename, *args, **kwargs):
            self._check(filename)
            return self

        def build_static(self, name):
            import sapien

            x, y = SLAB_CENTER_XY
            self.initial_pose = sapien.Pose([x, y, TABLE_TOP_Z - SLAB_HALF_SIZE[2]])
            self.add_box_collision(half_size=SLAB_HALF_SIZE)
            wood = sapien.render.RenderMaterial(base_color=[0.5, 0.4, 0.3, 1])  # under the overlay
            self.add_box_visual(half_size=SLAB_HALF_SIZE, material=wood)
            return super().build_static(name)

    return StandInStageBuilder


def backend_class(backend_id: str, stage: str):
    """ManiSkill's twin class for ``backend_id``, subclassed so each instance keeps its own
    greenscreen state (ManiSkill 3.0.1 keeps the overlay images in a class-level dict shared by
    every twin, the sink's overlay included) and, with ``stage="stand-in"``, builds the slab."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    base = REGISTERED_ENVS[backend_id].cls
    stand_in = stage == "stand-in"

    def __init__(self, **kwargs):
        self._rgb_overlay_images = {}
        self._objects_to_remove_from_greenscreen = []
        base.__init__(self, **kwargs)

    def _load_scene(self, options):
        if not stand_in:
            return base._load_scene(self, options)
        scene, builder_cls = self.scene, _stand_in_builder_class()

        def stage_builder():  # BaseBridgeEnv._load_scene builds its stage first
            del scene.create_actor_builder
            return builder_cls().set_scene(scene)

        scene.create_actor_builder = stage_builder
        try:
            base._load_scene(self, options)
        finally:
            scene.__dict__.pop("create_actor_builder", None)

    prefix = "StandInStage" if stand_in else "IVLR"
    return type(f"{prefix}{base.__name__}", (base,), {"__init__": __init__, "_load_scene": _load_scene})


class SimplerWidowXEnv(ManiSkillEnv):
    """One SimplerEnv-WidowX task (Bridge digital twin) under the harness contract.

    Args:
        task: ``Carrot``, ``Spoon``, ``Stack`` or ``Eggplant``.
        stage: ``official`` (the twin's stage mesh; :class:`MissingAssetsError` without it) or
            ``stand-in`` (a flat slab for the flat-table tasks, marked in every result).
        asset_dir: the asset folder (holding ``data/``); default ``$MS_ASSET_DIR``, else
            ``~/.maniskill``.
    """

    control_mode = "arm_pd_ee_target_delta_pose_align2_gripper_pd_joint_pos"
    pos_scale = POS_SCALE
    camera_keys = {"image": "3rd_view_camera"}
    default_success_rule = "end"  # SimplerEnv's evaluator scores the final step
    _FIXTURES = ("arena",)
    TABLE_REGION = (np.array([-0.26, -0.1]), np.array([-0.06, 0.1]))
    """xy square where the flat-table twins place their objects (centre (−0.16, 0), ±0.1 m)."""

    def __init__(
        self,
        task: str = "Carrot",
        task_id: int | None = None,
        image_size: int | tuple[int, int] = 128,
        step_budget: int | None = None,
        render_mode: str | None = "rgb_array",
        success_rule: str | None = None,
        stage: str = "official",
        asset_dir: str | os.PathLike | None = None,
        **backend_kwargs: Any,
    ) -> None:
        if task not in SIMPLER_TASKS:
            raise ValueError(f"unknown SimplerEnv-WidowX task {task!r}; known: {sorted(SIMPLER_TASKS)}")
        if "low_poly_housing" in backend_kwargs:
            raise ValueError(
                "low_poly_housing is a ManiSkill Panda option (its wrist-camera housing); the "
                "SimplerEnv-WidowX twins have no such mesh: leave it out of gym.make"
            )
        backend_id, instruction, budget = SIMPLER_TASKS[task]
        check_assets(asset_paths(asset_dir))
        check_stage(task, stage, asset_dir)
        self.asset_root = asset_root(asset_dir).resolve()
        self.stage = stage
        super().__init__(
            backend_id,
            task_id,
            image_size,
            wrist=False,
            low_poly_housing=False,  # the WidowX carries no wrist-camera housing
            step_budget=step_budget or budget,
            render_mode=render_mode,
            instruction=instruction,
            success_rule=success_rule,
            **backend_kwargs,
        )
        self.suite = f"SimplerWidowX-{task}" + (f" [{STAND_IN_NOTE}]" if stage == "stand-in" else "")

    # ---- backend --------------------------------------------------------------------------
    def _backend_make_kwargs(self) -> dict[str, Any]:
        return dict(
            obs_mode="rgb+segmentation", control_mode=self.control_mode, sim_backend="physx_cpu", render_mode=None
        )

    def _make_backend(self, task: str, extra: dict[str, Any]):
        from mani_skill.envs.utils.observations import parse_obs_mode_to_struct

        from ivlr_gym.envs import maniskill

        maniskill.check_not_forked_from_sapien()
        kwargs = self._backend_make_kwargs()
        kwargs.update(extra)
        try:
            with bound_assets(self.asset_root):
                env = backend_class(task, self.stage)(**kwargs)
        except RuntimeError as exc:
            if any(word in str(exc).lower() for word in ("vulkan", "render", "device")):
                raise maniskill.vulkan_error(exc) from exc
            raise
        maniskill._SAPIEN_PID = os.getpid()
        # steps run without cameras: see the module docstring and ``_visual_obs_mode``
        env._obs_mode, env.obs_mode_struct = "state_dict", parse_obs_mode_to_struct("state_dict")
        return env

    def _reset_backend(self, episode) -> None:
        # Bridge twins enumerate their official setups by episode_id (object positions ×
        # orientations); without it ManiSkill draws random ones and 24 trials repeat some.
        backend = self._ms
        with bound_assets(self.asset_root), self._scene_rebuild():
            self._obs_raw, self._info_raw = backend.reset(
                seed=episode.seed, options=self._reset_options(episode_id=episode.episode)
            )
        self.has_grasp_metric = True

    def _backend_step(self, action: np.ndarray) -> None:
        _, _, _, _, self._info_raw = self._ms.step(harness_to_bridge_action(action))

    EE_LINK = "ee_gripper_link"
    """The link the twins' end-effector controller moves (its ``ee_link``; the WidowX has no ``tcp``)."""

    @property
    def ee_link(self):
        return self._ms.agent.robot.links_map[self.EE_LINK]

    def _proprio(self) -> np.ndarray:
        from ivlr_gym.contract import quat_to_axis_angle

        # SimplerEnv's policies read the end-effector pose in the robot's base frame (its
        # ``ee_pose_at_robot_base``; ManiSkill 3.0.1's WidowX has no such property, so it is
        # computed here from the end-effector link's and root poses, never in the world frame).
        p, q_wxyz = pose_in_frame(self.ee_link.pose, self._ms.agent.robot.pose)
        qpos = to_numpy(self._ms.agent.robot.get_qpos())
        return np.concatenate([p, quat_to_axis_angle(np.r_[q_wxyz[1:], q_wxyz[0]]), qpos[-2:]])

    @contextlib.contextmanager
    def _visual_obs_mode(self, mode: str = "rgb+segmentation"):
        """Let the digital twin's greenscreen see segmentation while this render runs."""
        from mani_skill.envs.utils.observations import parse_obs_mode_to_struct

        u = self._ms
        saved = (u._obs_mode, u.obs_mode_struct)
        u._obs_mode, u.obs_mode_struct = mode, parse_obs_mode_to_struct(mode)
        try:
            yield
        finally:
            u._obs_mode, u.obs_mode_struct = saved

    def _render(self) -> dict[str, np.ndarray]:
        with self._visual_obs_mode():
            data = self._ms._get_obs_sensor_data()
        rgb = np.ascontiguousarray(to_numpy(data["3rd_view_camera"]["rgb"]), dtype=np.uint8)
        return {"image": resize_image(rgb, self.image_size)}

    def _success(self) -> bool:
        return bridge_metrics(self._info_raw)[0]

    def _grasping(self) -> bool:
        return bridge_metrics(self._info_raw)[1]

    # ---- privileged access ----------------------------------------------------------------
    def privileged_state(self) -> dict[str, Any]:
        """World-frame poses of the objects, the end effector, the arm controller's target and the
        robot base; the source/target objects and their bounding-box sizes; the last step's
        ``evaluate()`` (not re-run: the twins' evaluate counts consecutive grasps, so an extra
        call would change the episode's metrics)."""
        u = self._ms
        objects = {
            name: {"pos": to_numpy(a.pose.p), "quat_wxyz": to_numpy(a.pose.q)}
            for name, a in u.scene.actors.items()
            if name not in self._FIXTURES
        }
        evaluation = {k: to_numpy(v) for k, v in self._info_raw.items()}
        # the arm controller moves a target pose by each action (``use_target``), not the hand
        target = getattr(u.agent.controller.controllers["arm"], "_target_pose", None)
        target = self.ee_link.pose if target is None else u.agent.robot.pose * target
        return {
            "tcp_pos": to_numpy(self.ee_link.pose.p),
            "tcp_quat_wxyz": to_numpy(self.ee_link.pose.q),
            "ee_target_pos": to_numpy(target.p),
            "ee_target_quat_wxyz": to_numpy(target.q),
            "base_pos": to_numpy(u.agent.robot.pose.p),
            "base_quat_wxyz": to_numpy(u.agent.robot.pose.q),
            "qpos": to_numpy(u.agent.robot.get_qpos()),
            "objects": objects,
            "source": u.source_obj_name,
            "target": u.target_obj_name,
            "bbox": {k: to_numpy(v) for k, v in u.episode_model_bbox_sizes.items()},
            "evaluate": evaluation,
            "success": bool(evaluation.get("success", False)),
            "stage": self.stage,
        }
