"""Privileged scripted expert for the ManiSkill3 envs, built on ManiSkill's motion-planning solutions.

Why this design: ManiSkill ships a tested ``solve(env, seed)`` per task (mplib screw/RRT
planning), but it drives the robot in ``pd_joint_pos`` while the harness acts through
normalised ``pd_ee_delta_pose``. Replaying joint targets through another controller would
drift, so instead the expert

1. copies the harness episode into a private state-only ``pd_joint_pos`` env of the same task
   (same seed, then ``set_state_dict`` of the harness state) and runs the task's ``solve`` there,
   recording after every planner step the TCP pose (in the robot-base frame) and the commanded
   gripper state — the plan;
2. tracks that list of waypoints closed-loop in the harness: each step it reads the live TCP
   pose from the harness backend and commands the (clipped) pose error to the current waypoint
   as a Δpose action, so controller lag and contact disturbances are corrected every step.

Action conventions: the expert speaks the harness action like any policy — Δposition and
Δ axis-angle in the robot-base frame (±1 ↔ ±0.1 m / rad), gripper −1 open / +1 close; the
adapter converts to ManiSkill's Euler/sign conventions. The controller applies
``target_q = delta_q * current_q``, so the rotation error is ``target * current⁻¹``. The
planner's gripper value is ManiSkill's +1 open / −1 closed, so it is negated.
"""

from __future__ import annotations

import contextlib
import io
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable

import gymnasium as gym
import numpy as np
from scipy.spatial.transform import Rotation

from ivlr_gym.contract import GRIPPER_OPEN
from ivlr_gym.envs.maniskill import POS_SCALE, ROT_SCALE, to_bool, to_numpy
from policies.base import ChunkedPolicy

SOLUTIONS = {
    "StackCube-v1": "solveStackCube",
    "StackPyramid-v1": "solveStackPyramid",
    "PickCube-v1": "solvePickCube",
    "PushCube-v1": "solvePushCube",
    "PullCube-v1": "solvePullCube",
    "PlugCharger-v1": "solvePlugCharger",
    "PegInsertionSide-v1": "solvePegInsertionSide",
    "LiftPegUpright-v1": "solveLiftPegUpright",
    "PullCubeTool-v1": "solvePullCubeTool",
    "PlaceSphere-v1": "solvePlaceSphere",
}
"""ManiSkill task id → name of its solver in ``mani_skill.examples.motionplanning.panda.solutions``."""

HELD_OBJECT = {"PlugCharger-v1": "charger", "PegInsertionSide-v1": "peg"}
"""Insertion tasks: while the object is grasped the expert tracks the *object's* planned pose
(the object settles in the gripper differently in the harness than in the planning rollout)."""


def _np(x: Any) -> np.ndarray:
    """Batched torch tensor (one env) → float64 numpy array of env 0."""
    return np.asarray(to_numpy(x), dtype=np.float64)


def _base_pose(backend, pose=None) -> tuple[np.ndarray, Rotation]:
    """``pose`` (default: the TCP's) in the frame of ``backend``'s robot base: (position, rotation)."""
    root = backend.agent.robot.pose
    pose = backend.agent.tcp.pose if pose is None else pose
    r_root = Rotation.from_quat(_np(root.q)[[1, 2, 3, 0]])
    r_pose = Rotation.from_quat(_np(pose.q)[[1, 2, 3, 0]])
    return r_root.inv().apply(_np(pose.p) - _np(root.p)), r_root.inv() * r_pose


@dataclass
class Plan:
    """Recorded waypoints (robot-base frame): TCP pose, gripper in harness sign, held-object pose."""

    pos: list[np.ndarray] = field(default_factory=list)
    rot: list[Rotation] = field(default_factory=list)
    grip: list[float] = field(default_factory=list)
    obj: list[tuple[np.ndarray, Rotation] | None] = field(default_factory=list)
    """Pose of the held object (``HELD_OBJECT``) where the planner was grasping it, else None."""
    segment: list[int] = field(default_factory=list)
    """Index of the planner move each waypoint belongs to."""
    success: bool = False

    def __len__(self) -> int:
        return len(self.pos)


class _Replay(gym.Wrapper):
    """Planning env whose ``reset`` restores a given state and whose ``step`` records the plan."""

    def __init__(self, env: gym.Env, held: str | None = None) -> None:
        super().__init__(env)
        self.state: dict | None = None
        self.held = held
        self.segment = 0
        self.plan = Plan()

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        if self.state is not None:
            self.env.unwrapped.set_state_dict(self.state)
            obs = self.env.unwrapped.get_obs()
        self.plan = Plan()
        self.segment = 0
        return obs, info

    def step(self, action):
        out = self.env.step(action)
        u = self.env.unwrapped
        p, r = _base_pose(u)
        self.plan.pos.append(p)
        self.plan.rot.append(r)
        # pd_joint_pos: the last entry is the gripper, ManiSkill sign (+1 open, -1 closed);
        # kept continuous (LiftPegUpright closes to -0.6 only)
        self.plan.grip.append(-float(np.asarray(action)[-1]))
        self.plan.segment.append(self.segment)
        obj = getattr(u, self.held) if self.held else None
        held = obj is not None and to_bool(u.agent.is_grasping(obj))
        self.plan.obj.append(_base_pose(u, obj.pose) if held else None)
        return out


@contextlib.contextmanager
def _screw_falls_back_to_rrt():
    """While planning, a failed straight-line (screw) move retries with RRTConnect.

    Several solutions give up when ``plan_screw`` hits a joint limit (e.g. PegInsertionSide's
    re-orientation); RRTConnect usually finds a path and the rollout check catches bad ones.
    Patches the solver class only inside the ``with`` block (this process, single thread)."""
    from mani_skill.examples.motionplanning.panda.motionplanner import PandaArmMotionPlanningSolver as S

    screw = S.move_to_pose_with_screw

    def move(self, pose, dry_run: bool = False, refine_steps: int = 0):
        if not dry_run and isinstance(self.env, _Replay):
            self.env.segment += 1
        res = screw(self, pose, dry_run=dry_run, refine_steps=refine_steps)
        if isinstance(res, int) and res == -1 and not dry_run:
            res = self.move_to_pose_with_RRTConnect(pose, refine_steps=refine_steps)
        return res

    S.move_to_pose_with_screw = move
    try:
        yield
    finally:
        S.move_to_pose_with_screw = screw


class ManiSkillExpert(ChunkedPolicy):
    """Tracks a ManiSkill motion-planning solution through the harness's Δ end-effector action.

    Usage: ``env.reset(seed=s); expert.bind(env); expert.reset(seed=s)``, then
    ``env.step(expert.act(obs))``. Plans on the first ``act`` of each episode.

    Args:
        pos_tol: metres within which a waypoint counts as reached before a gripper change / the end.
        rot_tol: radians, likewise.
        lag_tol: the pointer only advances while the TCP is within this distance of the target.
        settle_steps: the most steps spent waiting on one waypoint.
        gain: proportional gain on the pose error (1 = command the full error each step).
        attempts: planning attempts when the plan's own rollout fails (the best is kept).
        insert_speed: cap on the normalised Δposition during an insertion (held-object tasks).
    """

    uses_images = False

    def __init__(
        self,
        pos_tol: float = 0.004,
        rot_tol: float = 0.05,
        lag_tol: float = 0.02,
        settle_steps: int = 12,
        gain: float = 1.0,
        attempts: int = 3,
        insert_speed: float = 0.03,
    ) -> None:
        super().__init__(chunk_size=1)
        self.pos_tol, self.rot_tol, self.lag_tol = pos_tol, rot_tol, lag_tol
        self.settle_steps, self.gain, self.attempts = settle_steps, gain, attempts
        self.insert_speed = insert_speed
        self._env = None
        self._planners: dict[tuple[str, str], _Replay] = {}
        self.plan: Plan | None = None
        self._episode = None
        self._reset_episode(None)

    # ---- binding --------------------------------------------------------------------------
    def bind(self, env: gym.Env) -> None:
        """Attach to a harness ManiSkill env (possibly wrapped)."""
        from ivlr_gym.envs.maniskill import ManiSkillEnv

        inner = getattr(env, "unwrapped", env)
        if not isinstance(inner, ManiSkillEnv):
            raise ValueError(f"ManiSkillExpert needs an ivlr_gym ManiSkill env, got {type(inner).__name__}")
        if inner.backend_id not in SOLUTIONS:
            raise ValueError(
                f"no ManiSkill motion-planning solution for {inner.backend_id!r}; "
                f"supported: {', '.join(sorted(SOLUTIONS))}"
            )
        self._env = inner

    def _solver(self) -> Callable:
        from mani_skill.examples.motionplanning.panda import solutions

        return getattr(solutions, SOLUTIONS[self._env.backend_id])

    def _planning_env(self) -> _Replay:
        """The cached state-only ``pd_joint_pos`` twin of the harness task."""
        robot = self._env.backend.agent.uid
        key = (self._env.backend_id, robot)
        if key not in self._planners:
            import mani_skill.envs  # noqa: F401  (registers the tasks)

            env = gym.make(
                self._env.backend_id,
                obs_mode="state",
                control_mode="pd_joint_pos",
                sim_backend="physx_cpu",
                render_mode=None,
                robot_uids=robot,
                sensor_configs=dict(width=16, height=16),
            )
            self._planners[key] = _Replay(env, HELD_OBJECT.get(self._env.backend_id))
        return self._planners[key]

    # ---- planning -------------------------------------------------------------------------
    def _make_plan(self) -> Plan:
        harness = self._env.backend
        seed = self._env.episode.seed if self._env.episode is not None else None
        replay = self._planning_env()
        replay.state = harness.get_state_dict()
        solve = self._solver()
        best: Plan | None = None
        errors: list[str] = []
        for attempt in range(max(1, self.attempts)):
            replay.reset(seed=seed)
            self._check_same_state(harness, replay.unwrapped)
            said = io.StringIO()  # the planner prints why a move failed ("screw plan failed", ...)
            result: Any = None
            try:
                with _screw_falls_back_to_rrt(), contextlib.redirect_stdout(said):
                    result = solve(replay, seed=seed, debug=False, vis=False)
            except Exception as exc:  # noqa: BLE001  (a planner failure must not end the episode: recorded)
                errors.append(f"attempt {attempt + 1}: {type(exc).__name__}: {exc}")
            plan = replay.plan
            plan.success = to_bool(replay.unwrapped.evaluate()["success"])
            if not plan.success and (len(errors) <= attempt):  # no exception: say what the planner did
                printed = " / ".join(line.strip() for line in said.getvalue().splitlines() if line.strip())[-300:]
                outcome = "no path (returned -1)" if isinstance(result, int) and result == -1 else "a plan"
                errors.append(
                    f"attempt {attempt + 1}: the motion planner gave {outcome} of {len(plan)} waypoints that does "
                    "not reach the task's success in the planning env" + (f"; it printed: {printed}" if printed else "")
                )
            if best is None or (plan.success and not best.success) or len(best) == 0:
                best = plan
            if plan.success:
                break
        self._planner_errors = errors
        if not best.success:
            self.failure = f"{self._env.backend_id} seed {seed}: " + "; ".join(errors)
            warnings.warn(f"ManiSkillExpert planning failed: {self.failure}", RuntimeWarning, stacklevel=2)
        return best

    def episode_extra(self) -> dict[str, Any]:
        """What this episode's record carries about the expert (``evaluate`` merges it into the
        record's ``extra``): ``expert_failure`` — why the planner failed (the exception text of
        each attempt, or that the plan misses the goal) — and ``expert_planner_errors`` when an
        attempt raised before another one succeeded. Empty when planning went through."""
        extra: dict[str, Any] = {}
        if self.failure:
            extra["expert_failure"] = self.failure
        elif self._planner_errors:  # an attempt failed before another one succeeded
            extra["expert_planner_errors"] = list(self._planner_errors)
        return extra

    @staticmethod
    def _check_same_state(harness, twin) -> None:
        for name, actor in harness.scene.actors.items():
            other = twin.scene.actors.get(name)
            if other is not None and not np.allclose(_np(actor.pose.raw_pose), _np(other.pose.raw_pose), atol=1e-4):
                raise RuntimeError(f"planning env did not take the harness state: actor {name!r} differs")

    # ---- acting ---------------------------------------------------------------------------
    def _reset_episode(self, seed: int | None) -> None:
        self.plan = None
        self.failure: str | None = None
        """Why this episode's plan failed (None: it reached success in the planning env)."""
        self._planner_errors: list[str] = []
        self._ptr = 0
        self._waited = 0
        self._grasp: tuple[np.ndarray, Rotation] | None = None
        """The held object's pose in the TCP frame, latched during an insertion."""

    def predict_chunk(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self._env is None:
            raise RuntimeError("call ManiSkillExpert.bind(env) before acting")
        if self.plan is None or self._episode is not self._env.episode:  # new episode, even unannounced
            self._reset_episode(None)
            self._episode = self._env.episode
            self.plan = self._make_plan()
        plan = self.plan
        if len(plan) == 0:
            return np.array([[0, 0, 0, 0, 0, 0, GRIPPER_OPEN]], np.float32)
        backend = self._env.backend
        p, r = _base_pose(backend)
        i = self._ptr
        tp, tr = self._target(i, p, r)
        pos_err = np.linalg.norm(tp - p)
        rot_err = (tr * r.inv()).magnitude()
        last = i == len(plan) - 1
        # stop points: the end of each planner move and every gripper change
        critical = last or plan.segment[i + 1] != plan.segment[i] or abs(plan.grip[i + 1] - plan.grip[i]) > 1e-3
        # before an insertion (the final move with a held object) align the object tightly
        tight = not last and plan.obj[i] is not None and plan.segment[i + 1] == plan.segment[-1] != plan.segment[i]
        scale = 0.25 if tight else 1.0
        reached = pos_err < self.pos_tol * scale and rot_err < self.rot_tol * scale
        self._waited += 1
        patience = self.settle_steps * (3 if tight else 1)
        if not last and ((reached if critical else pos_err < self.lag_tol) or self._waited >= patience):
            self._ptr, self._waited = i + 1, 0
        action = self._action(*self._target(self._ptr, p, r), plan.grip[self._ptr], p, r)
        if plan.obj[self._ptr] is not None and plan.segment[self._ptr] == plan.segment[-1]:
            action[:3] = np.clip(action[:3], -self.insert_speed, self.insert_speed)  # gentle insertion
        return action[None]

    def _target(self, i: int, p: np.ndarray, r: Rotation) -> tuple[np.ndarray, Rotation]:
        """TCP target of waypoint ``i``; for a held object, the TCP pose that puts the object
        where the plan had it, given how the object sits in the gripper now."""
        plan, backend = self.plan, self._env.backend
        name = HELD_OBJECT.get(self._env.backend_id)
        if plan.obj[i] is None or name is None:
            return plan.pos[i], plan.rot[i]
        obj = getattr(backend, name)
        if not to_bool(backend.agent.is_grasping(obj)):
            return plan.pos[i], plan.rot[i]
        if self._grasp is None or plan.segment[i] != plan.segment[-1]:
            # object pose in the TCP frame; latched during the final (insertion) move, where
            # contact would make the object pivot in the fingers and the correction oscillate
            op, orot = _base_pose(backend, obj.pose)
            self._grasp = (r.inv().apply(op - p), r.inv() * orot)
        gp, grot = self._grasp
        tp, trot = plan.obj[i]
        # target_tcp = target_obj * grasp^-1
        rot = trot * grot.inv()
        return tp - rot.apply(gp), rot

    def _action(self, tp: np.ndarray, tr: Rotation, grip: float, p: np.ndarray, r: Rotation) -> np.ndarray:
        """Δpose action moving (p, r) toward (tp, tr), in the harness convention."""
        dpos = np.clip(self.gain * (tp - p) / POS_SCALE, -1.0, 1.0)
        rotvec = (tr * r.inv()).as_rotvec() * self.gain
        angle = np.linalg.norm(rotvec)
        if angle > ROT_SCALE:
            rotvec *= ROT_SCALE / angle
        drot = rotvec / ROT_SCALE  # harness axis-angle; norm <= 1 after the cap above
        return np.concatenate([dpos, drot, [grip]]).astype(np.float32)

    def close(self) -> None:
        """Close the cached planning envs."""
        for env in self._planners.values():
            env.close()
        self._planners.clear()
