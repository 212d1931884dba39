"""Privileged scripted expert for the flat-table SimplerEnv-WidowX twins (Carrot, Spoon, Stack).

Why: no Bridge demonstrations can be downloaded here, and a policy that is known to succeed is
what shows that the twin's success detection works (and later makes demos). The twins are
single pick-and-place tasks, so a fixed sequence of closed-loop phases suffices; each step
reads the simulator's state (:meth:`SimplerWidowXEnv.privileged_state`: the source and target
object poses and sizes, the end effector) and commands the clipped error to the phase's
target:

1. **approach**: above the source object (``hover`` m over its centre), gripper open, the hand
   yawed so the fingers close across the object's narrow axis (its local y: carrot and spoon
   lie along their local x; a cube is symmetric every 90°);
2. **descend** to the grasp height (the object's centre, kept ``finger_clearance`` above the
   table), **close**;
3. **lift** to the carry height;
4. **carry** so that the *object's* centre (where the twin's predicate looks) is above the
   target's centre — the grasp offset measured every step, not assumed;
5. **lower** until the object is ``release_gap`` above its resting height on the target,
   **open**, **retreat** upwards and hold still to the end (the twins score the final step).

Action conventions: the harness action of every policy — Δposition and Δ axis-angle in the
robot-base frame (±1 ↔ ±0.05 m / 0.25 rad on the Bridge WidowX), gripper −1 open / +1 close.
The base stands turned 180° about z, so world-frame errors are rotated into its frame; yaw is
a rotation about the base z axis, which is the world's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from scipy.spatial.transform import Rotation

from ivlr_gym.contract import GRIPPER_CLOSE, GRIPPER_OPEN
from ivlr_gym.envs.simpler import POS_SCALE, ROT_SCALE, TABLE_TOP_Z
from policies.base import ChunkedPolicy

PHASES = ("approach", "descend", "close", "lift", "carry", "lower", "open", "retreat")

SYMMETRY = {"baked_green_cube_3cm": np.pi / 2}
"""Yaw period of the grasp (π for elongated objects, the default; a cube every 90°)."""


def _rot(quat_wxyz: np.ndarray) -> Rotation:
    q = np.asarray(quat_wxyz, dtype=np.float64).reshape(-1)
    return Rotation.from_quat(q[[1, 2, 3, 0]])


def _wrap(angle: float, period: float) -> float:
    """``angle`` folded into [−period/2, period/2)."""
    return float((angle + period / 2) % period - period / 2)


@dataclass
class ExpertLog:
    """What the last episode did: the phase each step ran in (why an episode failed)."""

    phases: list[str]
    drops: list[str]
    """The phase in which the object fell out of the hand, once per drop."""

    @property
    def last_phase(self) -> str | None:
        return self.phases[-1] if self.phases else None


class SimplerExpert(ChunkedPolicy):
    """Grasps the twin's source object from the simulator's state, carries it onto the target
    and lets go (see the module docstring).

    Usage: ``env.reset(...); expert.bind(env); expert.reset()``, then ``env.step(expert.act(obs))``.

    Args:
        hover: metres above the object's centre for the approach.
        carry_height: metres above the table the object is carried at.
        finger_clearance: lowest end-effector height above the table (the fingertips reach
            below the end-effector link).
        release_gap: metres between the object's bottom and the target's top at release.
        pos_tol: metres within which a phase's target counts as reached.
        yaw_tol: radians within which the hand counts as turned.
        close_steps / open_steps: steps the gripper is given to close / open.
        max_phase_steps: the most steps one moving phase may take before the next begins.
        drop_distance: metres between hand and object beyond which a held object counts as dropped.
        regrasps: how often a dropped object is approached again (then the expert lets go and
            retreats; :attr:`log` says where it dropped).
    """

    uses_images = False

    def __init__(
        self,
        hover: float = 0.06,
        carry_height: float = 0.09,
        finger_clearance: float = 0.016,
        release_gap: float = 0.012,
        pos_tol: float = 0.008,
        yaw_tol: float = 0.12,
        close_steps: int = 3,
        open_steps: int = 2,
        max_phase_steps: int = 12,
        drop_distance: float = 0.05,
        regrasps: int = 1,
    ) -> None:
        super().__init__(chunk_size=1)
        self.hover, self.carry_height = hover, carry_height
        self.finger_clearance, self.release_gap = finger_clearance, release_gap
        self.pos_tol, self.yaw_tol = pos_tol, yaw_tol
        self.close_steps, self.open_steps, self.max_phase_steps = close_steps, open_steps, max_phase_steps
        self.drop_distance, self.regrasps = drop_distance, regrasps
        self._env = None
        self._episode = None
        self.log = ExpertLog([], [])
        self._reset_episode(None)

    # ---- binding --------------------------------------------------------------------------
    def bind(self, env: gym.Env) -> None:
        """Attach to a harness SimplerEnv-WidowX env (possibly wrapped)."""
        from ivlr_gym.envs.simpler import SimplerWidowXEnv

        inner = getattr(env, "unwrapped", env)
        if not isinstance(inner, SimplerWidowXEnv):
            raise ValueError(f"SimplerExpert needs an ivlr_gym SimplerEnv-WidowX env, got {type(inner).__name__}")
        if inner.backend_id == "PutEggplantInBasketScene-v1":
            raise ValueError("SimplerExpert solves the flat-table twins (Carrot, Spoon, Stack), not the sink task")
        self._env = inner

    # ---- per episode ----------------------------------------------------------------------
    def _reset_episode(self, seed: int | None) -> None:
        self._phase = 0
        self._phase_steps = 0
        self._yaw_target: float | None = None
        self._retreat_z: float | None = None
        self.log = ExpertLog([], [])

    def predict_chunk(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self._env is None:
            raise RuntimeError("call SimplerExpert.bind(env) before acting")
        if self._episode is not self._env.episode:  # a new episode, even unannounced
            self._reset_episode(None)
            self._episode = self._env.episode
        s = self._env.privileged_state()
        action = self._step(s)
        self.log.phases.append(PHASES[self._phase])
        return action[None].astype(np.float32)

    # ---- geometry -------------------------------------------------------------------------
    def _geometry(self, s: dict[str, Any]) -> dict[str, Any]:
        src, tgt = s["objects"][s["source"]], s["objects"][s["target"]]
        half_src = float(s["bbox"][s["source"]][2]) / 2
        half_tgt = float(s["bbox"][s["target"]][2]) / 2
        return {
            "ee": np.asarray(s["tcp_pos"], np.float64),
            "ee_rot": _rot(s["tcp_quat_wxyz"]),
            "cmd": np.asarray(s["ee_target_pos"], np.float64),
            "cmd_rot": _rot(s["ee_target_quat_wxyz"]),
            "base_rot": _rot(s["base_quat_wxyz"]),
            "src": np.asarray(src["pos"], np.float64),
            "src_rot": _rot(src["quat_wxyz"]),
            "tgt": np.asarray(tgt["pos"], np.float64),
            "half_src": half_src,
            "half_tgt": half_tgt,
            "floor": TABLE_TOP_Z + self.finger_clearance,
        }

    def _grasp_yaw(self, g: dict[str, Any], source: str) -> float:
        """World yaw of the object's narrow axis (its local y), nearest the hand's closing axis."""
        narrow = g["src_rot"].apply([0.0, 1.0, 0.0])
        closing = self._yaw(g["ee_rot"])  # the WidowX fingers slide along the ee link's y
        return closing + _wrap(np.arctan2(narrow[1], narrow[0]) - closing, SYMMETRY.get(source, np.pi))

    @staticmethod
    def _yaw(rot: Rotation) -> float:
        closing = rot.apply([0.0, 1.0, 0.0])
        return float(np.arctan2(closing[1], closing[0]))

    # ---- the phases -----------------------------------------------------------------------
    def _step(self, s: dict[str, Any]) -> np.ndarray:
        g = self._geometry(s)
        if self._yaw_target is None:
            self._yaw_target = self._grasp_yaw(g, s["source"])
        name = PHASES[self._phase]
        if name in ("lift", "carry", "lower") and np.linalg.norm(g["src"] - g["ee"]) > self.drop_distance:
            return self._regrasp(name, g, s["source"])
        grip = GRIPPER_CLOSE if name in ("close", "lift", "carry", "lower") else GRIPPER_OPEN
        target = self._target(name, g)
        done = np.linalg.norm(target - g["ee"]) < self.pos_tol  # the hand, not the controller's target
        if name == "approach":
            done = done and abs(_wrap(self._yaw_target - self._yaw(g["ee_rot"]), 2 * np.pi)) < self.yaw_tol
        elif name == "close":
            done = self._phase_steps + 1 >= self.close_steps
        elif name == "open":
            done = self._phase_steps + 1 >= self.open_steps
        elif name == "retreat":
            done = False  # hold still to the end of the budget
        self._phase_steps += 1
        if (done or self._phase_steps >= self.max_phase_steps) and name != "retreat":
            self._phase, self._phase_steps = self._phase + 1, 0
        # the controller adds each action to its previous target (``use_target``): command the
        # target's error, so a lagging hand is not pushed twice and a blocked one does not wind up
        move = g["base_rot"].inv().apply(target - g["cmd"]) / POS_SCALE
        turn = np.array([0.0, 0.0, _wrap(self._yaw_target - self._yaw(g["cmd_rot"]), 2 * np.pi) / ROT_SCALE])
        return np.concatenate([np.clip(move, -1, 1), np.clip(turn, -1, 1), [grip]])

    def _regrasp(self, name: str, g: dict[str, Any], source: str) -> np.ndarray:
        """The object fell out of the hand: open and start over from the approach (a few times)."""
        self.log.drops.append(name)
        if len(self.log.drops) <= self.regrasps:
            self._phase, self._phase_steps = 0, 0
            self._yaw_target = self._grasp_yaw(g, source)
        else:
            self._phase, self._phase_steps = PHASES.index("retreat"), 0
        return np.array([0, 0, 0, 0, 0, 0, GRIPPER_OPEN], np.float64)

    def _target(self, name: str, g: dict[str, Any]) -> np.ndarray:
        """Where the end-effector link should go in ``name`` (world frame)."""
        ee, src, tgt = g["ee"], g["src"], g["tgt"]
        grasp_z = max(src[2], g["floor"])
        if name == "approach":
            return np.array([src[0], src[1], grasp_z + self.hover])
        if name == "descend":
            return np.array([src[0], src[1], grasp_z])
        if name == "close":
            return ee
        carry_z = TABLE_TOP_Z + self.carry_height
        offset = src - ee  # the held object relative to the hand, measured now
        if name == "lift":
            return np.array([ee[0], ee[1], carry_z])
        if name == "carry":
            return np.array([tgt[0] - offset[0], tgt[1] - offset[1], carry_z])
        rest_z = tgt[2] + g["half_tgt"] + g["half_src"] + self.release_gap  # object centre at release
        if name == "lower":
            return np.array([tgt[0] - offset[0], tgt[1] - offset[1], rest_z - offset[2]])
        if name == "open":
            return ee
        if self._retreat_z is None:
            self._retreat_z = float(ee[2]) + 0.06
        return np.array([ee[0], ee[1], self._retreat_z])
