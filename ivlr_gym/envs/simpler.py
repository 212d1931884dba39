"""SimplerEnv-WidowX: the four Bridge digital twins of ManiSkill3, with the Bridge protocol.

Protocol: 24 episodes per task (episode i is the twin's official setup ``episode_id`` i),
60 control steps (eggplant 120) at 5 Hz, success and grasp (``is_src_obj_grasped`` ever true)
both reported. Success follows SimplerEnv's own evaluator by default
(``success_rule="end"``): the episode runs its whole budget and the final step is scored, so a
policy that succeeds and then knocks the object off fails; ``success_rule="first"`` ends at the
first success instead, and every record also carries ``success_once``. The tasks need ManiSkill's downloaded
assets (``bridge_v2_real2sim`` scenes and the ``widowx250s`` robot). Without them
``gym.make`` raises :class:`MissingAssetsError` naming the command that fetches them —
before ManiSkill would prompt on stdin — and removes the empty folder a failed download
leaves behind (it breaks later runs with a confusing ``FileNotFoundError``).

Action mapping (``arm_pd_ee_target_delta_pose_align2_gripper_pd_joint_pos``, un-normalised
arm): harness Δxyz × 0.05 m and Δ axis-angle × 0.25 rad cover the Bridge dataset's action
range; the rotation goes to the controller as XYZ Euler angles (its parametrisation, no scaling
and so no sign flip here); gripper flipped (Bridge normalised +1 open / −1 close).

Images: the ``3rd_view_camera`` renders at its calibrated 640×480 with the real-image
greenscreen overlay and is resized to ``image_size``; no wrist camera. Physics steps run in
``state_dict`` mode; the overlay's segmentation pass is switched on only while rendering.
"""

from __future__ import annotations

import contextlib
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
POS_SCALE = 0.05
ROT_SCALE = 0.25
DOWNLOAD_COMMAND = " && ".join(
    f"python -m mani_skill.utils.download_asset {uid} -y" for uid in ASSET_IDS
)


def asset_paths() -> dict[str, Path]:
    """Where ManiSkill looks for each asset the Bridge twins need (honours MS_ASSET_DIR)."""
    from mani_skill.utils import assets

    out = {}
    for uid in ASSET_IDS:
        source = assets.DATA_SOURCES[uid]
        out[uid] = Path(source.output_dir) / source.target_path
    return out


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
            "(set MS_ASSET_DIR to put them elsewhere, then copy that folder here)."
        )


def harness_to_bridge_action(action: np.ndarray) -> np.ndarray:
    """Harness 7-D action in [-1, 1] → Bridge WidowX controller units (m, rad, gripper +1 open)."""
    a = np.asarray(action, dtype=np.float32)
    euler = axis_angle_to_euler_xyz(a[3:6] * ROT_SCALE)
    return np.concatenate([a[:3] * POS_SCALE, euler, -a[6:7]]).astype(np.float32)


def bridge_metrics(info: dict[str, Any]) -> tuple[bool, bool]:
    """(success, grasp) of one Bridge ``evaluate()`` dict."""
    return bool(to_numpy(info.get("success", False))), grasp_flag(info)


class SimplerWidowXEnv(ManiSkillEnv):
    """One SimplerEnv-WidowX task (Bridge digital twin) under the harness contract."""

    control_mode = "arm_pd_ee_target_delta_pose_align2_gripper_pd_joint_pos"
    pos_scale = POS_SCALE
    camera_keys = {"image": "3rd_view_camera"}
    default_success_rule = "end"  # SimplerEnv's evaluator scores the final step

    def __init__(
        self,
        task: str = "Carrot",
        task_id: int | None = None,
        image_size: int | tuple[int, int] = 128,
        step_budget: int | None = None,
        render_mode: str | None = "rgb_array",
        success_rule: str | None = None,
        **backend_kwargs: Any,
    ) -> None:
        if task not in SIMPLER_TASKS:
            raise ValueError(f"unknown SimplerEnv-WidowX task {task!r}; known: {sorted(SIMPLER_TASKS)}")
        backend_id, instruction, budget = SIMPLER_TASKS[task]
        check_assets()
        super().__init__(
            backend_id,
            task_id,
            image_size,
            wrist=False,
            step_budget=step_budget or budget,
            render_mode=render_mode,
            instruction=instruction,
            success_rule=success_rule,
            **backend_kwargs,
        )
        self.suite = f"SimplerWidowX-{task}"

    def _backend_make_kwargs(self) -> dict[str, Any]:
        return dict(
            obs_mode="state_dict", control_mode=self.control_mode, sim_backend="physx_cpu", render_mode=None
        )

    def _reset_backend(self, episode) -> None:
        # Bridge twins enumerate their official setups by episode_id (object positions ×
        # orientations); without it ManiSkill draws random ones and 24 trials repeat some.
        self._obs_raw, self._info_raw = self._ms.reset(
            seed=episode.seed, options=self._reset_options(episode_id=episode.episode)
        )
        self.has_grasp_metric = True

    def _backend_step(self, action: np.ndarray) -> None:
        _, _, _, _, self._info_raw = self._ms.step(harness_to_bridge_action(action))

    def _proprio(self) -> np.ndarray:
        from ivlr_gym.contract import quat_to_axis_angle

        # SimplerEnv's policies read the end-effector pose in the robot's base frame (its
        # ``ee_pose_at_robot_base``; ManiSkill 3.0.1's WidowX has no such property, so it is
        # computed here from the TCP and root poses, never the world-frame TCP pose).
        p, q_wxyz = pose_in_frame(self._ms.agent.tcp.pose, self._ms.agent.robot.pose)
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
