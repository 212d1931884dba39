"""Privileged scripted expert for LIBERO's pick-and-place family and the stove knob (no demos needed).

Why: the LIBERO datasets cannot be downloaded everywhere, yet demonstrations are what the
pseudo-trace pipeline and training start from. This expert reads object geometry and poses
from MuJoCo and the goal from the task's BDDL file, and solves ``In``/``On`` goals with a
fixed sequence of primitives, so any machine can make LIBERO demos (and an upper-bound row in
evaluation tables).

How a place goal ``(On|In obj target)`` is solved, closed loop every step:

1. **grasp choice** from the object's collision vertices (:func:`object_cloud`): the top slice
   of the object is projected on horizontal directions; if it is narrower than the opened
   fingers along some direction, the fingers close along that direction at the slice's centre
   (cans, boxes, bottles, books); otherwise (bowls, mugs) the fingers straddle the rim on the
   side nearest the robot, avoiding a protruding handle;
2. **approach** above the grasp at a safe height, yawing the hand, **descend**, **close**;
3. **lift** until the object clears everything near the path, **check** the object came
   along (otherwise re-plan from its new pose, up to ``attempts`` times);
4. **carry** so that the object's body origin (which LIBERO's predicates test) is above the
   target (object body, or site region centre), turning the hand so a flat object fits a
   narrow region (a book into a caddy slot); **descend** until the object is just above the
   target surface, **open**, **retreat**.

A ``(Turnon fixture)`` goal (the stove) grips the knob's lever from above and twists the wrist
until the hinge is past the fixture's "on" angle. ``Close`` pushes: a drawer by its handle with
closed fingers, the hand leaning 45° forward so that the palm stays behind the fingertips and
clears the drawer above; a door (the microwave's) along its hinge's arc, the palm just above the
door's top. ``Open`` on a drawer pulls: the hand horizontal, pointing at the drawer, the fingers
closing up and down across its handle bar. An ``In`` region under a roof (inside the microwave)
is filled through its open side: the object is pinched by its handle, slid in level with the
floor and nudged until it lies inside, the palm never passing under the roof.

Goals are taken in the order the BDDL lists them, except that openings come first and closings
last, and a placement into a shut drawer is preceded by opening it; goals already true are
skipped. Actions are LIBERO's OSC_POSE deltas (Δxyz/0.05 m, Δ axis-angle/0.5 rad, gripper −1 open / +1 close): the
controller's goal is ``current + delta`` and ``R_delta @ R_current`` in the world frame, so the
commanded rotation is the axis-angle of ``R_target @ R_current⁻¹``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterator

import gymnasium as gym
import numpy as np
from scipy.spatial.transform import Rotation

from ivlr_gym.contract import GRIPPER_CLOSE, GRIPPER_OPEN
from policies.base import ChunkedPolicy

POS_SCALE = 0.05
"""Metres per unit of normalised Δposition (robosuite OSC_POSE ``output_max``)."""
ROT_SCALE = 0.5
"""Radians per unit of normalised Δ axis-angle."""
DOWN = Rotation.from_euler("x", np.pi)
"""Hand pointing down with the fingers closing along world y: yaw 0."""

PLACE_PREDICATES = ("on", "in")
"""BDDL goal predicates solved by pick-and-place (``turnon``, ``open`` and ``close`` have their
own primitives; the rest are reported in the log and left undone)."""
ARTICULATION_PREDICATES = ("open", "close")
DRAWER_FRONT_SHIFT = 0.025
"""Metres towards its front an object goes into an open drawer from the region's centre."""
PUSH_TILT = np.deg2rad(45.0)
"""How far a hand pushing a drawer leans its fingertips forward."""
HINGE_LEAD = 0.2
"""Radians the commanded grip point runs ahead of the door it swings."""
FINGERTIP = 0.009
"""Metres the (closed) fingertips reach past the grip site along the hand's pointing axis."""
FINGER_HALF = 0.01
"""Half the closed fingers' thickness across the palm's thin side."""
PALM_ABOVE_GRIP = 0.031
"""Metres from the grip site up to the palm's bottom (Panda hand)."""
PALM_HALF = 0.032
"""Half the palm's thickness across its thin side."""


@dataclass(frozen=True)
class PlaceGoal:
    """``(predicate obj target)``: put ``obj`` on/in ``target`` (an object or a site region)."""

    predicate: str
    obj: str
    target: str


@dataclass(frozen=True)
class TurnOnGoal:
    """``(turnon fixture)``: turn the fixture's knob (the stove) into its "on" range."""

    obj: str


@dataclass(frozen=True)
class ArticulationGoal:
    """``(close|open target)``: a drawer (a slide joint, named by its region) or a door (a hinge,
    named by its fixture) pushed to the end of its range that the predicate tests."""

    predicate: str  # "close" or "open"
    target: str


Goal = PlaceGoal | TurnOnGoal | ArticulationGoal


@dataclass(frozen=True)
class Joint:
    """The joint an :class:`ArticulationGoal` moves (world frame) and the qpos to drive it to."""

    name: str
    kind: str  # "slide" or "hinge"
    body: int
    anchor: np.ndarray
    axis: np.ndarray
    qpos: float
    target: float


@dataclass
class Grasp:
    """Where the grip site goes and how the fingers close (world frame)."""

    pos: np.ndarray
    yaw: float
    kind: str  # "centre" or "rim"


def parse_goals(predicates: list[list[str]]) -> tuple[list[Goal], list[list[str]]]:
    """BDDL goal predicates → the goals the expert solves, in the order it solves them, and the
    others. Openings come first and closings last, whatever the BDDL order: "put the bowl in the
    drawer and close it" lists the closing first, but a closed drawer takes no bowl."""
    goals: list[Goal] = []
    unsupported = []
    for p in predicates:
        head = p[0].lower()
        if head in PLACE_PREDICATES and len(p) == 3:
            goals.append(PlaceGoal(head, p[1], p[2]))
        elif head == "turnon" and len(p) == 2:
            goals.append(TurnOnGoal(p[1]))
        elif head in ARTICULATION_PREDICATES and len(p) == 2:
            goals.append(ArticulationGoal(head, p[1]))
        else:
            unsupported.append(list(p))
    rank = {"open": 0, "close": 2}
    goals.sort(key=lambda g: rank.get(g.predicate, 1) if isinstance(g, ArticulationGoal) else 1)
    return goals, unsupported


# ---- geometry ---------------------------------------------------------------------------------
def _subtree(model: Any, root: int) -> set[int]:
    out = {root}
    for b in range(root + 1, model.nbody):
        if int(model.body_parentid[b]) in out:
            out.add(b)
    return out


def object_cloud(sim: Any, body: int) -> np.ndarray:
    """World-frame vertices (N, 3) of the collision geoms of ``body`` and its children."""
    parts = geom_clouds(sim, body)
    return np.concatenate(parts) if parts else np.zeros((0, 3))


def _collision_geoms(sim: Any, body: int, children: bool = True) -> list[int]:
    """Collision geoms (not visual-only) of ``body`` (and its children), with vertices we can bound."""
    import mujoco

    m = sim.model._model
    kinds = {
        mujoco.mjtGeom.mjGEOM_MESH, mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CYLINDER,
        mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_ELLIPSOID,
    }  # fmt: skip
    geoms = np.flatnonzero(np.isin(m.geom_bodyid, list(_subtree(m, body) if children else {body})))
    return [int(g) for g in geoms if (m.geom_contype[g] != 0 or m.geom_conaffinity[g] != 0) and m.geom_type[g] in kinds]


def geom_clouds(sim: Any, body: int, children: bool = True) -> list[np.ndarray]:
    """World-frame vertices of each collision geom of ``body`` (and its children), one array each."""
    import mujoco

    m, d = sim.model._model, sim.data._data
    pts = []
    box = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
    ring = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    for g in _collision_geoms(sim, body, children):
        t, s = m.geom_type[g], m.geom_size[g]
        if t == mujoco.mjtGeom.mjGEOM_MESH:
            mid = m.geom_dataid[g]
            v = m.mesh_vert[m.mesh_vertadr[mid] : m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
        elif t == mujoco.mjtGeom.mjGEOM_BOX:
            v = box * s
        elif t in (mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_CAPSULE):
            v = np.array([[s[0] * np.cos(a), s[0] * np.sin(a), z * s[1]] for a in ring for z in (-1, 1)])
        else:  # sphere, ellipsoid
            v = box * (s if t == mujoco.mjtGeom.mjGEOM_ELLIPSOID else s[0])
        pts.append(v @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g])
    return pts


def _widths(xy: np.ndarray, step_deg: float = 5.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Angles θ in [0, π), the extent of ``xy`` along (cos θ, sin θ), and the extent's midpoint."""
    th = np.deg2rad(np.arange(0.0, 180.0, step_deg))
    u = np.stack([np.cos(th), np.sin(th)], 1)
    proj = xy @ u.T
    return th, proj.max(0) - proj.min(0), (proj.max(0) + proj.min(0)) / 2


def wrap_yaw(yaw: float, near: float = 0.0) -> float:
    """The yaw equivalent to ``yaw`` (fingers are symmetric: period π) closest to ``near``,
    kept within ±π/2 + 0.3 of the default so the wrist stays inside its joint range."""
    yaw = near + (yaw - near + np.pi / 2) % np.pi - np.pi / 2
    if yaw > np.pi / 2 + 0.3:
        yaw -= np.pi
    elif yaw < -np.pi / 2 - 0.3:
        yaw += np.pi
    return float(yaw)


def hand_rotation(yaw: float, tilt: np.ndarray | None = None) -> Rotation:
    """The hand pointing down at ``yaw``, then tipped by the rotation vector ``tilt`` (world frame):
    a pushing hand leans its fingertips forward so that the palm stays behind them."""
    r = Rotation.from_euler("z", yaw) * DOWN
    return r if tilt is None else Rotation.from_rotvec(tilt) * r


def yaw_closing_along(v: np.ndarray, near: float = 0.0) -> float:
    """The yaw at which the fingers close along the horizontal direction ``v`` (the palm's long
    side along ``v``, its thin side across it)."""
    return wrap_yaw(float(np.arctan2(v[0], -v[1])), near)


def grasp_candidates(
    cloud: np.ndarray,
    max_width: float = 0.068,
    robot_xy: np.ndarray | None = None,
    current_yaw: float = 0.0,
    table_z: float | None = None,
    depth: float | None = None,
) -> list[Grasp]:
    """Top-down grasps for an object given its vertices, most preferred first (see the module
    docstring); the caller drops those whose hand would hit a neighbour. ``depth``: how far
    below the top the fingers close (default 3 cm, less for short objects)."""
    top, bottom = cloud[:, 2].max(), cloud[:, 2].min()
    height = top - bottom
    floor = (table_z if table_z is not None else bottom) + 0.012  # fingertips above the table
    depth = min(depth if depth is not None else 0.03, 0.55 * height)
    slice_ = cloud[cloud[:, 2] >= top - max(depth, 0.01)]
    th, w, mid = _widths(slice_[:, :2])
    if w.min() <= max_width:
        out: list[tuple[float, Grasp]] = []
        z = max(top - depth, floor)
        for i in np.flatnonzero(w <= max_width):
            u = np.array([np.cos(th[i]), np.sin(th[i])])
            v = np.array([-u[1], u[0]])
            pv = slice_[:, :2] @ v
            half = max((pv.max() - pv.min()) / 2 - 0.015, 0.0)  # room to slide along the long side
            for s in np.unique(np.clip([0.0, -0.01, 0.01, -0.02, 0.02, -0.03, 0.03], -half, half)):
                xy = u * mid[i] + v * ((pv.max() + pv.min()) / 2 + s)
                cost = (w[i] - w.min()) * 20 + abs(s) * 10
                yaw = wrap_yaw(th[i] - np.pi / 2, current_yaw)
                out.append((cost, Grasp(np.array([xy[0], xy[1], z]), yaw, "centre")))
        return [g for _, g in sorted(out, key=lambda t: t[0])]
    # Wide and hollow: straddle the rim. The rim is the top few millimetres of the object.
    rim = cloud[cloud[:, 2] >= top - 0.012]
    body = cloud[(cloud[:, 2] >= bottom + 0.25 * height) & (cloud[:, 2] <= top - 0.25 * height)]
    centre = (rim[:, :2].max(0) + rim[:, :2].min(0)) / 2
    phis = np.deg2rad(np.arange(0, 360, 10.0))
    dirs = np.stack([np.cos(phis), np.sin(phis)], 1)
    reach = np.array([(rim[:, :2] - centre) @ d for d in dirs]).max(1)
    side = np.array([((body if len(body) else rim)[:, :2] - centre) @ d for d in dirs]).max(1)
    handle = side > np.median(side) + 0.015  # something sticks out here (a mug's handle)
    blocked = np.array([any(handle[(k + j) % len(phis)] for j in range(-4, 5)) for k in range(len(phis))])
    toward = (robot_xy - centre) if robot_xy is not None else np.array([-1.0, 0.0])
    toward = toward / (np.linalg.norm(toward) + 1e-9)
    z = max(top - 0.02, floor)
    order = np.argsort(-(dirs @ toward))
    return [
        Grasp(
            np.array([*(centre + dirs[k] * max(reach[k] - 0.008, 0.0)), z]),
            wrap_yaw(phis[k] - np.pi / 2, current_yaw),
            "rim",
        )
        for k in order
        if not blocked[k]
    ]


def handle_grasp(cloud: np.ndarray, max_width: float = 0.06) -> tuple[Grasp, np.ndarray] | None:
    """A top-down pinch across an object's handle (a mug's) and the horizontal unit vector from
    the object's body centre to it, or None when nothing sticks out like a handle. The body's
    centre is that of its foot (handles start above it); the handle is what reaches ≥ 1.5 cm
    beyond the median reach around that centre."""
    foot = cloud[cloud[:, 2] < cloud[:, 2].min() + 0.008]
    centre = (foot[:, :2].max(0) + foot[:, :2].min(0)) / 2
    phis = np.deg2rad(np.arange(0, 360, 10.0))
    dirs = np.stack([np.cos(phis), np.sin(phis)], 1)
    reach = ((cloud[:, :2] - centre) @ dirs.T).max(0)
    out = reach > np.median(reach) + 0.015
    if not out.any():
        return None
    ang = np.arctan2(*(cloud[:, :2] - centre).T[::-1])
    near = np.min(np.abs((ang[:, None] - phis[out][None, :] + np.pi) % (2 * np.pi) - np.pi), axis=1)
    radius = float(np.median(reach))
    rel = cloud[:, :2] - centre
    handle = cloud[(near <= np.deg2rad(15)) & (np.linalg.norm(rel, axis=1) > radius + 0.008)]
    if len(handle) == 0:
        return None
    u = handle[:, :2].mean(0) - centre
    u = u / np.linalg.norm(u)
    tangent = np.array([-u[1], u[0]])
    if float(np.ptp(handle[:, :2] @ tangent)) > max_width:
        return None
    top = float(handle[:, 2].max())
    pos = np.array([*handle[:, :2].mean(0), top - 0.012])
    return Grasp(pos, yaw_closing_along(tangent), "handle"), u


@dataclass(frozen=True)
class Box:
    """An oriented box (world frame): a collision geom's vertices bounded in the geom's own axes."""

    centre: np.ndarray
    axes: np.ndarray  # (3, 3), columns are the box axes
    half: np.ndarray


def geom_boxes(sim: Any, body: int, children: bool = True) -> list[Box]:
    """One oriented bounding box per collision geom of ``body`` and its children. Boxes in the
    geoms' own frames stay tight for the rotated panels of cabinets and drawers. ``children=False``:
    the body's own geoms only."""
    d = sim.data._data
    out = []
    for g, pts in zip(_collision_geoms(sim, body, children), geom_clouds(sim, body, children)):
        axes = d.geom_xmat[g].reshape(3, 3)
        local = (pts - d.geom_xpos[g]) @ axes
        lo, hi = local.min(0), local.max(0)
        out.append(Box(d.geom_xpos[g] + axes @ ((lo + hi) / 2), axes.copy(), (hi - lo) / 2))
    return out


def _inside(box: Box, point: np.ndarray) -> bool:
    return bool(np.all(np.abs((point - box.centre) @ box.axes) <= box.half))


def hand_penetration(
    hand: tuple[np.ndarray, np.ndarray], grasp: Grasp, obstacles: list[Box], margin: float = 0.006
) -> float:
    """How deep (m) the open hand at ``grasp`` would sink into the obstacle boxes (the largest
    distance a vertex would have to move to leave the box it is in; 0 when clear). ``hand`` is
    (vertices in the grip-site frame, forearm vertices as world offsets from the grip site)."""
    local, arm = hand
    pts = np.concatenate([(Rotation.from_euler("z", grasp.yaw) * DOWN).apply(local), arm]) + grasp.pos
    worst = 0.0
    for b in obstacles:
        local = np.abs((pts - b.centre) @ b.axes)
        room = b.half + margin - local
        inside = np.all(room > 0, axis=1)
        if inside.any():
            worst = max(worst, float(room[inside].min(1).max()))
    return worst


# ---- the expert -------------------------------------------------------------------------------
class LiberoExpert(ChunkedPolicy):
    """Solves LIBERO ``In``/``On`` goals from privileged state; see the module docstring.

    Usage: ``expert.bind(env)`` once (``evaluate`` does it), then ``expert.reset()`` and
    ``env.step(expert.act(obs))`` each step. The script starts on the first ``act`` of an episode.

    Args:
        speed: cap on the normalised Δposition in free motion (1 = 5 cm per step).
        gain: proportional gain on the position error. The OSC covers only about a quarter of a
            commanded step per control step, so commanding a multiple of the error converges
            in fewer steps without overshooting.
        fine_speed: cap while descending to a grasp or a release.
        pos_tol: metres within which a waypoint counts as reached.
        attempts: grasp attempts per object before giving up.
        clearance: metres the carried object's bottom keeps above obstacles near the path.
    """

    uses_images = False

    def __init__(
        self,
        speed: float = 1.0,
        gain: float = 2.5,
        fine_speed: float = 0.5,
        pos_tol: float = 0.008,
        attempts: int = 3,
        clearance: float = 0.05,
    ) -> None:
        super().__init__(chunk_size=1)
        self.speed, self.gain, self.fine_speed, self.pos_tol = speed, gain, fine_speed, pos_tol
        self.attempts, self.clearance = attempts, clearance
        self._env = None
        self._script: Iterator[np.ndarray] | None = None
        self._episode = None
        self.log: list[str] = []
        """What the script did this episode (primitives, retries), for debugging and reports."""

    def __getstate__(self) -> dict[str, Any]:  # generators don't pickle (spawned eval workers)
        return {**self.__dict__, "_script": None, "_env": None, "_episode": None}

    # ---- binding --------------------------------------------------------------------------
    def bind(self, env: gym.Env) -> None:
        """Attach to an ivlr_gym LIBERO env (possibly wrapped)."""
        from ivlr_gym.envs.libero import LiberoEnv

        inner = getattr(env, "unwrapped", env)
        if not isinstance(inner, LiberoEnv):
            raise ValueError(f"LiberoExpert needs an ivlr_gym LIBERO env, got {type(inner).__name__}")
        self._env = inner

    def _reset_episode(self, seed: int | None) -> None:
        self._hand: tuple[np.ndarray, np.ndarray] | None = None
        self._tried: list[Grasp] = []
        self._slots: dict[str, np.ndarray] = {}
        self._script = None
        self._episode = None
        self._steps = 0
        self.log = []

    def predict_chunk(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self._env is None:
            raise RuntimeError("call LiberoExpert.bind(env) before acting")
        if self._script is None or self._episode is not self._env.episode:
            self._reset_episode(None)
            self._episode = self._env.episode
            self._script = self._run()
        self._steps += 1
        return next(self._script, self._hold(GRIPPER_OPEN))[None]

    def _note(self, text: str) -> None:
        self.log.append(f"[{self._steps}] {text}")

    # ---- simulator access ---------------------------------------------------------------------
    @property
    def _inner(self) -> Any:
        return self._env.backend.env

    def _eef(self) -> tuple[np.ndarray, Rotation]:
        o = self._env._raw_obs
        return np.array(o["robot0_eef_pos"]), Rotation.from_quat(o["robot0_eef_quat"])

    def _yaw(self) -> float:
        _, r = self._eef()
        return float((r * DOWN.inv()).as_euler("zyx")[0])

    def _body_pos(self, name: str) -> np.ndarray:
        inner = self._inner
        return np.array(inner.sim.data.body_xpos[inner.obj_body_id[name]])

    def _cloud(self, name: str) -> np.ndarray:
        inner = self._inner
        return object_cloud(inner.sim, inner.obj_body_id[name])

    def _goal_true(self, goal: Goal) -> bool:
        if isinstance(goal, TurnOnGoal):
            return bool(self._inner._eval_predicate(["turnon", goal.obj]))
        if isinstance(goal, ArticulationGoal):
            return bool(self._inner._eval_predicate([goal.predicate, goal.target]))
        return bool(self._inner._eval_predicate([goal.predicate, goal.obj, goal.target]))

    def _table_z(self) -> float:
        """Height of the surface the objects rest on (lowest object bottom)."""
        clouds = [self._cloud(n) for n in self._inner.objects_dict]
        return min(float(c[:, 2].min()) for c in clouds if len(c))

    def _robot_xy(self) -> np.ndarray:
        inner = self._inner
        return np.array(inner.sim.data.body_xpos[inner.sim.model.body_name2id("robot0_base")][:2])

    def _target(self, goal: PlaceGoal) -> tuple[np.ndarray, float, np.ndarray | None]:
        """Where the object's origin goes (xy and the support height) and, for a narrow site
        region, the region's horizontal axes (to align a flat object with it)."""
        inner = self._inner
        if goal.target in inner.object_sites_dict:
            site = inner.sim.model.site_name2id(goal.target)
            centre = np.array(inner.sim.data.site_xpos[site])
            size = np.array(inner.sim.model.site_size[site])
            axes = np.array(inner.sim.data.site_xmat[site]).reshape(3, 3)
            if goal.predicate == "in":
                # The region belongs to a container: drop the object from just above its rim.
                owner = next((n for n in inner.objects_dict if goal.target.startswith(n + "_")), None)
                if owner is not None:
                    rim = float(self._cloud(owner)[:, 2].max())
                else:  # a fixture's region: the rim of the part that holds it (the drawer, not the cabinet)
                    body = int(inner.sim.model._model.site_bodyid[site])
                    part = object_cloud(inner.sim, body)
                    rim = float(part[:, 2].max()) if len(part) else centre[2] + size[2]
                    if inner.sim.model._model.body_jntnum[body] > 0:  # a drawer: down to its floor,
                        # towards its front, so that the object clears the fixed part above it when it shuts
                        rim = centre[2] - float((np.abs(axes) @ size)[2])
                        parent = int(inner.sim.model._model.body_parentid[body])
                        front = np.array(inner.sim.data.body_xpos[body] - inner.sim.data.body_xpos[parent])[:2]
                        if np.linalg.norm(front) > 1e-6:
                            centre[:2] += DRAWER_FRONT_SHIFT * front / np.linalg.norm(front)
                surface = max(rim, centre[2] - size[2])
            else:
                surface = centre[2] + size[2]
                slot = self._slots.get(goal.obj)
                centre[:2] = (
                    slot if slot is not None else self._free_spot(goal, centre[:2], axes[:2, :2], size[:2], surface)
                )
            narrow = axes if size[0] > 1.5 * size[1] or size[1] > 1.5 * size[0] else None
            if narrow is not None:
                narrow = narrow[:, int(np.argmin(size[:2]))]
            return centre[:2], float(surface), narrow
        cloud = self._cloud(goal.target)
        return self._body_pos(goal.target)[:2], float(cloud[:, 2].max()), None

    def _plan_slots(self, goals: list[PlaceGoal]) -> dict[str, np.ndarray]:
        """Side-by-side spots for several objects bound for one site region (both moka pots on
        the stove): spread along the region axis where their footprints fit best."""
        inner = self._inner
        slots: dict[str, np.ndarray] = {}
        targets = {g.target for g in goals if g.predicate == "on" and g.target in inner.object_sites_dict}
        for target in targets:
            group = [g.obj for g in goals if g.predicate == "on" and g.target == target]
            if len(group) < 2:
                continue
            site = inner.sim.model.site_name2id(target)
            centre = np.array(inner.sim.data.site_xpos[site][:2])
            half = np.array(inner.sim.model.site_size[site][:2])
            axes = np.array(inner.sim.data.site_xmat[site]).reshape(3, 3)[:2, :2]
            clouds = [self._cloud(o)[:, :2] for o in group]
            width = [max(float(np.ptp(c @ axes[:, j])) for c in clouds) for j in range(2)]
            j = int(np.argmin([w * len(group) / (2 * h) for w, h in zip(width, half)]))
            reach = 0.8 * half[j]  # as far apart as the region allows, origins kept inside it
            for obj, off in zip(group, np.linspace(-reach, reach, len(group))):
                slots[obj] = centre + axes[:, j] * off
        return slots

    def _free_spot(
        self, goal: PlaceGoal, centre: np.ndarray, axes: np.ndarray, half: np.ndarray, surface: float
    ) -> np.ndarray:
        """The point of a site region where the carried object's footprint keeps the most room
        from objects already standing there (two moka pots on one stove), near the centre."""
        inner = self._inner
        obj = self._cloud(goal.obj)
        foot = obj[:, :2] - self._body_pos(goal.obj)[:2]
        others = [
            c[c[:, 2] > surface + 0.01][:, :2] for n in inner.objects_dict if n != goal.obj and len(c := self._cloud(n))
        ]
        others = [o for o in others if len(o)]
        if not others:
            return centre
        pts = np.concatenate(others)
        best, best_score = centre, -np.inf
        for a in np.linspace(-0.6, 0.6, 7):
            for b in np.linspace(-0.6, 0.6, 7):
                c = centre + axes @ (np.array([a, b]) * half)
                gap = np.min(np.linalg.norm((foot + c)[:, None, :] - pts[None, :, :], axis=2))
                score = min(gap, 0.03) - 0.1 * np.linalg.norm(c - centre)
                if score > best_score:
                    best, best_score = c, score
        return best

    # ---- primitives -----------------------------------------------------------------------
    def _action(
        self, pos: np.ndarray, yaw: float, grip: float, speed: float, tilt: np.ndarray | None = None
    ) -> np.ndarray:
        """Servo towards ``pos`` with the hand at ``hand_rotation(yaw, tilt)``."""
        p, r = self._eef()
        dp = np.clip(self.gain * (pos - p) / POS_SCALE, -speed, speed)
        rot = (hand_rotation(yaw, tilt) * r.inv()).as_rotvec()
        dr = np.clip(rot / ROT_SCALE, -1.0, 1.0)
        return np.concatenate([dp, dr, [grip]]).astype(np.float32)

    def _hold(self, grip: float) -> np.ndarray:
        return np.array([0, 0, 0, 0, 0, 0, grip], np.float32)

    def _move(
        self,
        pos: np.ndarray,
        yaw: float,
        grip: float,
        speed: float | None = None,
        tol: float | None = None,
        max_steps: int = 80,
        tilt: np.ndarray | None = None,
    ) -> Iterator[np.ndarray]:
        """Servo the grip site to ``pos`` with hand yaw ``yaw`` (and ``tilt``, see
        :func:`hand_rotation`) until within ``tol``."""
        speed = self.speed if speed is None else speed
        tol = self.pos_tol if tol is None else tol
        for _ in range(max_steps):
            p, r = self._eef()
            if np.linalg.norm(pos - p) < tol and self._turn_left(r, yaw, tilt) < 0.08:
                return
            yield self._action(pos, yaw, grip, speed, tilt)

    @staticmethod
    def _turn_left(r: Rotation, yaw: float, tilt: np.ndarray | None) -> float:
        """Radians between the hand's rotation ``r`` and the commanded one (fingers are symmetric,
        so a half turn about the pointing axis counts as none)."""
        if tilt is None:  # the yaw alone, as for every top-down motion
            return abs(wrap_yaw(float((r * DOWN.inv()).as_euler("zyx")[0]) - yaw, 0.0))
        target = hand_rotation(yaw, tilt)
        return min((target * r.inv()).magnitude(), (hand_rotation(yaw + np.pi, tilt) * r.inv()).magnitude())

    def _descend(self, pos: np.ndarray, yaw: float, grip: float, tol: float = 0.006) -> Iterator[np.ndarray]:
        """Fast to a few centimetres above ``pos``, then slowly the rest of the way."""
        p, _ = self._eef()
        if p[2] > pos[2] + 0.05:
            yield from self._move(pos + np.array([0, 0, 0.035]), yaw, grip, tol=0.015)
        yield from self._move(pos, yaw, grip, speed=self.fine_speed, tol=tol, max_steps=40)

    def _approach(self, pos: np.ndarray, yaw: float, target: str, target_top: float) -> Iterator[np.ndarray]:
        """Open hand to ``pos`` from above: rise to a height clearing ``target`` and whatever
        stands on the way, cross over at it while turning to ``yaw``, then descend."""
        p, _ = self._eef()
        path_top = self._obstacle_top(target, p[:2], pos[:2], margin=0.08)
        safe = max(target_top + 0.08, pos[2] + 0.08, path_top + 0.05)
        if p[2] < safe - 0.02:
            yield from self._move(np.array([p[0], p[1], safe]), self._yaw(), GRIPPER_OPEN, tol=0.03)
        yield from self._move(np.array([pos[0], pos[1], safe]), yaw, GRIPPER_OPEN, tol=0.015)
        yield from self._descend(pos, yaw, GRIPPER_OPEN)

    def _retreat(self, yaw: float) -> Iterator[np.ndarray]:
        """Open hand 8 cm straight up, away from what it just let go."""
        p, _ = self._eef()
        yield from self._move(p + np.array([0, 0, 0.08]), yaw, GRIPPER_OPEN, tol=0.02, max_steps=30)

    def _gripper(self, grip: float, steps: int = 12) -> Iterator[np.ndarray]:
        """Hold still while the fingers open or close."""
        p, _ = self._eef()
        yaw = self._yaw()
        for _ in range(steps):
            yield self._action(p, yaw, grip, self.fine_speed)

    def _run(self) -> Iterator[np.ndarray]:
        goals, unsupported = parse_goals([list(g) for g in self._inner.parsed_problem["goal_state"]])
        goals = self._with_openings(goals)
        self._slots = self._plan_slots([g for g in goals if isinstance(g, PlaceGoal)])
        missing = [p for p in unsupported if not self._inner._eval_predicate(p)]
        if missing:
            self._note(f"goal predicates the expert cannot do yet {missing}: not attempted")
        for goal in goals:
            if self._goal_true(goal):
                self._note(f"{goal}: already true")
                continue
            self._tried = []
            for attempt in range(self.attempts):
                done = yield from self._solve(goal)
                if done:
                    break
                self._note(f"{goal}: attempt {attempt + 1} failed")
        while True:
            yield self._hold(GRIPPER_OPEN)

    def _with_openings(self, goals: list[Goal]) -> list[Goal]:
        """``goals`` with an opening before each placement into a drawer that is shut ("open the
        top drawer and put the bowl inside" states only the placement as its goal)."""
        inner = self._inner
        out: list[Goal] = []
        for goal in goals:
            region = goal.target if isinstance(goal, PlaceGoal) and goal.predicate == "in" else None
            site = inner.object_sites_dict.get(region) if region else None
            opening = ArticulationGoal("open", region) if site is not None and list(site.joints) else None
            if opening is not None and opening not in out and not self._goal_true(opening):
                out.append(opening)
            out.append(goal)
        return out

    def _solve(self, goal: Goal) -> Iterator[np.ndarray]:
        """One attempt at ``goal`` with its primitive; returns whether it holds afterwards."""
        if isinstance(goal, TurnOnGoal):
            return (yield from self._turn_on(goal))
        if isinstance(goal, ArticulationGoal):
            return (yield from self._articulate(goal))
        return (yield from self._place(goal))

    def _turn_on(self, goal: TurnOnGoal) -> Iterator[np.ndarray]:
        """Grip the fixture's knob lever from above and twist the wrist until the hinge is 0.5 rad
        past the start of its "on" range (at least 0.6 rad of turn); returns whether the goal
        holds afterwards."""
        inner = self._inner
        fixture = inner.get_object(goal.obj)
        joint = fixture.joints[0]
        model, data = inner.sim.model, inner.sim.data
        jid = model.joint_name2id(joint)
        body = int(model._model.jnt_bodyid[jid])
        axis = data.body_xmat[body].reshape(3, 3) @ model._model.jnt_axis[jid]
        qpos = float(data.qpos[model.get_joint_qpos_addr(joint)])
        on_from = min(fixture.object_properties["articulation"]["default_turnon_ranges"])
        delta = (max(on_from + 0.5, qpos + 0.6) - qpos) * np.sign(axis[2] or 1.0)
        knob = object_cloud(inner.sim, body)
        cands = grasp_candidates(knob, current_yaw=0.0, depth=0.012)
        cands = [g for g in cands if g.kind == "centre"] or cands
        if not cands:
            self._note(f"{goal.obj}: no knob grasp")
            return False
        grasp = cands[min(len(self._tried), len(cands) - 1)]
        self._tried.append(grasp)
        # of the two equivalent finger yaws, take the one that keeps the twist inside the wrist range
        start = min((grasp.yaw + k * np.pi for k in (-1, 0, 1)), key=lambda y: max(abs(y), abs(y + delta)))
        self._note(f"{goal.obj}: knob grasp at {np.round(grasp.pos, 3).tolist()} yaw {start:.2f}, twist {delta:.2f}")
        yield from self._approach(grasp.pos, start, goal.obj, float(knob[:, 2].max()))
        yield from self._gripper(GRIPPER_CLOSE, 10)
        for _ in range(40):
            if self._goal_true(goal) and abs(wrap_yaw(self._yaw() - (start + delta), 0.0)) < 0.15:
                break
            yield self._action(grasp.pos, start + delta, GRIPPER_CLOSE, self.fine_speed)
        yield from self._gripper(GRIPPER_OPEN, 8)
        yield from self._retreat(self._yaw())
        return self._goal_true(goal)

    # ---- drawers and doors ------------------------------------------------------------------
    def _joint(self, goal: ArticulationGoal) -> Joint | None:
        """The joint ``goal`` moves and the qpos to drive it to, or None if the target has none."""
        inner = self._inner
        if goal.target in inner.object_sites_dict:
            site = inner.object_sites_dict[goal.target]
            joints, owner = list(site.joints), inner.get_object(site.parent_name)
        else:
            owner = inner.get_object(goal.target)
            joints = list(getattr(owner, "joints", []))
        if not joints:
            return None
        model, data = inner.sim.model, inner.sim.data
        jid = model.joint_name2id(joints[0])
        kinds = {2: "slide", 3: "hinge"}  # mjtJoint
        kind = kinds.get(int(model._model.jnt_type[jid]))
        ranges = owner.object_properties["articulation"].get(f"default_{goal.predicate}_ranges")
        if kind is None or not ranges:
            return None
        qpos = float(data.qpos[model.get_joint_qpos_addr(joints[0])])
        target = max(ranges, key=lambda q: abs(q - qpos))  # the far end of the range: robust to springback
        return Joint(
            name=joints[0],
            kind=kind,
            body=int(model._model.jnt_bodyid[jid]),
            anchor=np.array(data._data.xanchor[jid]),
            axis=np.array(data._data.xaxis[jid]),
            qpos=qpos,
            target=float(target),
        )

    def _articulate(self, goal: ArticulationGoal) -> Iterator[np.ndarray]:
        """Push a drawer shut (:meth:`_push_slide`) or swing a door (:meth:`_push_hinge`)."""
        joint = self._joint(goal)
        if joint is None:
            self._note(f"{goal.target}: no joint with a {goal.predicate} range")
            return False
        if joint.kind == "hinge" and abs(joint.axis[2]) < 0.9:
            self._note(f"{goal.target}: a hinge that is not vertical; not attempted")
            return False
        self._note(
            f"{goal.target}: {goal.predicate} {joint.kind} {joint.name} from {joint.qpos:.3f} to {joint.target:.3f}"
        )
        if joint.kind == "slide":
            push = self._push_slide if goal.predicate == "close" else self._pull_slide
        else:
            push = self._push_hinge
        yield from push(goal, joint)
        for _ in range(5):  # let it settle before judging
            yield self._hold(GRIPPER_CLOSE)
        return self._goal_true(goal)

    def _push_slide(self, goal: ArticulationGoal, joint: Joint) -> Iterator[np.ndarray]:
        """Push the drawer's front (its handle, the part that sticks out most) along the slide
        with closed fingers, the hand leaning :data:`PUSH_TILT` forward so that the palm stays
        behind the fingertips and clears the drawer above when this one is flush."""
        d = np.sign(joint.target - joint.qpos) * joint.axis
        flat = np.array([d[0], d[1], 0.0]) / (np.linalg.norm(d[:2]) + 1e-9)
        cloud = object_cloud(self._inner.sim, joint.body)
        along = cloud @ d
        face = cloud[along < along.min() + 0.004].mean(0)
        tilt = PUSH_TILT * np.cross([0.0, 0.0, -1.0], flat)
        yaw = yaw_closing_along(np.array([-flat[1], flat[0]]), self._yaw())
        # how far the leaning fingertips reach ahead of the grip site
        ahead = np.sin(PUSH_TILT) * FINGERTIP + np.cos(PUSH_TILT) * FINGER_HALF + 0.003
        contact = face - d * ahead
        start = contact - d * 0.05
        p, _ = self._eef()
        safe = max(p[2], start[2] + 0.08)
        yield from self._move(np.array([p[0], p[1], safe]), self._yaw(), GRIPPER_CLOSE, tol=0.03)
        yield from self._move(np.array([start[0], start[1], safe]), yaw, GRIPPER_CLOSE, tol=0.02, tilt=tilt)
        yield from self._move(start, yaw, GRIPPER_CLOSE, speed=self.fine_speed, tol=0.01, tilt=tilt)
        end = contact + d * (abs(joint.target - joint.qpos) + 0.01)
        yield from self._push_until(goal, end, yaw, tilt, max_steps=120)
        p, _ = self._eef()
        yield from self._move(
            p - d * 0.05 + np.array([0, 0, 0.05]), yaw, GRIPPER_CLOSE, tol=0.02, max_steps=30, tilt=tilt
        )

    def _pull_slide(self, goal: ArticulationGoal, joint: Joint) -> Iterator[np.ndarray]:
        """Open a drawer: the hand pointing at the drawer (horizontal), fingers closing up and down
        across its handle bar, pull along the slide, let go."""
        d = np.sign(joint.target - joint.qpos) * joint.axis  # where the drawer goes: towards us
        flat = np.array([d[0], d[1], 0.0]) / (np.linalg.norm(d[:2]) + 1e-9)
        cloud = object_cloud(self._inner.sim, joint.body)
        along = cloud @ d
        bar = cloud[along > along.max() - 0.01]  # the handle: what sticks out most towards us
        centre = bar.mean(0)
        centre[2] = (bar[:, 2].max() + bar[:, 2].min()) / 2
        inward = -flat
        tilt = (np.pi / 2) * np.cross([0.0, 0.0, -1.0], inward)
        yaw = yaw_closing_along(inward, self._yaw())
        grip = centre + inward * 0.004  # the pads a little beyond the bar's front face
        start = grip - inward * 0.08
        p, _ = self._eef()
        yield from self._gripper(GRIPPER_OPEN, 4)
        yield from self._move(
            np.array([start[0], start[1], max(p[2], start[2])]), yaw, GRIPPER_OPEN, tol=0.02, tilt=tilt, max_steps=100
        )
        yield from self._move(start, yaw, GRIPPER_OPEN, tol=0.01, tilt=tilt)
        yield from self._move(grip, yaw, GRIPPER_OPEN, speed=self.fine_speed, tol=0.006, tilt=tilt)
        for _ in range(12):
            yield self._action(grip, yaw, GRIPPER_CLOSE, self.fine_speed, tilt)
        end = grip + d * (abs(joint.target - joint.qpos) + 0.02)
        held = 0
        for _ in range(120):
            held = held + 1 if self._goal_true(goal) else 0
            if held >= 4:
                break
            yield self._action(end, yaw, GRIPPER_CLOSE, self.fine_speed, tilt)
        for _ in range(8):
            yield self._action(self._eef()[0], yaw, GRIPPER_OPEN, self.fine_speed, tilt)
        p, _ = self._eef()
        yield from self._move(
            p + flat * 0.05 + np.array([0, 0, 0.05]), yaw, GRIPPER_OPEN, tol=0.02, max_steps=30, tilt=tilt
        )
        yield from self._level(GRIPPER_OPEN)

    def _level(self, grip: float, max_steps: int = 40) -> Iterator[np.ndarray]:
        """Back to pointing down (after a tilted primitive), in place; the top-down motions
        check only their yaw."""
        p, _ = self._eef()
        yaw = self._yaw()
        for _ in range(max_steps):
            if (hand_rotation(yaw) * self._eef()[1].inv()).magnitude() < 0.08:
                return
            yield self._action(p + np.array([0, 0, 0.01]), yaw, grip, self.fine_speed)

    def _push_until(
        self, goal: ArticulationGoal, end: np.ndarray, yaw: float, tilt: np.ndarray | None, max_steps: int
    ) -> Iterator[np.ndarray]:
        """Push towards ``end`` until the goal has held for a few steps."""
        held = 0
        for _ in range(max_steps):
            held = held + 1 if self._goal_true(goal) else 0
            if held >= 4:
                return
            yield self._action(end, yaw, GRIPPER_CLOSE, self.fine_speed, tilt)

    def _push_hinge(self, goal: ArticulationGoal, joint: Joint) -> Iterator[np.ndarray]:
        """Swing a door about its vertical hinge: closed fingers against the face it moves away
        from, at 70 % of its width (off the handle near the free edge), the palm just above the
        door's top; then follow the arc, leading the door by a few degrees, until it holds."""
        inner = self._inner
        data = inner.sim.data
        sign = float(np.sign(joint.target - joint.qpos))
        u = joint.axis / np.linalg.norm(joint.axis)
        cloud = object_cloud(inner.sim, joint.body)
        rel = cloud - joint.anchor
        radial = rel.mean(0) - (rel.mean(0) @ u) * u
        e_r = radial / np.linalg.norm(radial)
        e_m = sign * np.cross(u, e_r)  # where the door goes
        rr, nn = rel @ e_r, rel @ e_m
        panel = rr < 0.85 * rr.max()  # the face, not the handle near the free edge
        grip = (
            joint.anchor
            + 0.7 * rr.max() * e_r
            + (nn[panel].min() - FINGER_HALF - 0.003) * e_m
            + (cloud[:, 2].max() - PALM_ABOVE_GRIP - 0.005 - joint.anchor[2]) * np.array([0, 0, 1.0])
        )
        yaw = yaw_closing_along(e_r, self._yaw())
        start = grip - e_m * 0.05
        p, _ = self._eef()
        safe = max(p[2], cloud[:, 2].max() + 0.08)
        yield from self._move(np.array([p[0], p[1], safe]), self._yaw(), GRIPPER_CLOSE, tol=0.03)
        yield from self._move(np.array([start[0], start[1], safe]), yaw, GRIPPER_CLOSE, tol=0.02)
        yield from self._move(start, yaw, GRIPPER_CLOSE, speed=self.fine_speed, tol=0.01)
        yield from self._move(grip, yaw, GRIPPER_CLOSE, speed=self.fine_speed, tol=0.01, max_steps=30)
        body0 = Rotation.from_matrix(np.array(data.body_xmat[joint.body]).reshape(3, 3))
        local = body0.inv().apply(grip - np.array(data.body_xpos[joint.body]))
        held = 0
        for _ in range(150):
            held = held + 1 if self._goal_true(goal) else 0
            if held >= 4:
                break
            body = Rotation.from_matrix(np.array(data.body_xmat[joint.body]).reshape(3, 3))
            riding = np.array(data.body_xpos[joint.body]) + body.apply(local)  # the grip point, carried by the door
            lead = Rotation.from_rotvec(u * sign * HINGE_LEAD)
            target = joint.anchor + lead.apply(riding - joint.anchor)
            along = (lead * body * body0.inv()).apply(e_r)
            yield self._action(target, yaw_closing_along(along, self._yaw()), GRIPPER_CLOSE, self.fine_speed)
        p, _ = self._eef()
        away = (body * body0.inv()).apply(e_m)
        yield from self._move(
            p - away * 0.05 + np.array([0, 0, 0.05]), self._yaw(), GRIPPER_CLOSE, tol=0.02, max_steps=30
        )

    def _place(self, goal: PlaceGoal) -> Iterator[np.ndarray]:
        """One attempt at ``goal``; returns whether it holds afterwards."""
        if goal.predicate == "in" and (opening := self._opening(goal.target)) is not None:
            return (yield from self._insert(goal, *opening))
        cloud = self._cloud(goal.obj)
        table = self._table_z()
        grasp = self._choose_grasp(goal, cloud, table)
        if grasp is None:
            self._note(f"{goal.obj}: no grasp left to try")
            return False
        self._note(f"{goal.obj}: {grasp.kind} grasp at {np.round(grasp.pos, 3).tolist()} yaw {grasp.yaw:.2f}")
        yield from self._approach(grasp.pos, grasp.yaw, goal.obj, float(cloud[:, 2].max()))
        self._note("at grasp")
        yield from self._gripper(GRIPPER_CLOSE)
        # lift until the object clears the target and anything near the path
        obj0 = self._body_pos(goal.obj)
        xy_t, surface, narrow = self._target(goal)
        bottom_off = float(cloud[:, 2].min()) - grasp.pos[2]  # object bottom relative to the grip site
        lift_z = max(self._obstacle_top(goal.obj, obj0[:2], xy_t), surface) + self.clearance - bottom_off
        if not (yield from self._lift(goal.obj, obj0, grasp.yaw, lift_z)):
            return False
        self._note("lifted")
        # carry: the object's origin over the target, keeping the grasp offset
        p, _ = self._eef()
        offset = self._body_pos(goal.obj) - p
        yaw = grasp.yaw
        if narrow is not None:  # the fingers close along the object's thin axis: align it
            yaw = wrap_yaw(np.arctan2(narrow[1], narrow[0]) - np.pi / 2, grasp.yaw)
            rot = Rotation.from_euler("z", yaw - grasp.yaw)
            offset = rot.apply(offset)
        carry = np.array([xy_t[0] - offset[0], xy_t[1] - offset[1], lift_z])
        yield from self._move(carry, yaw, GRIPPER_CLOSE, tol=0.01, max_steps=100)
        if self._body_pos(goal.obj)[2] - obj0[2] < 0.02:
            self._note(f"{goal.obj}: dropped while carrying")
            return False
        # re-centre with the offset as it is now (the object may have turned in the hand)
        p, _ = self._eef()
        offset = self._body_pos(goal.obj) - p
        carry = np.array([xy_t[0] - offset[0], xy_t[1] - offset[1], lift_z])
        yield from self._move(carry, yaw, GRIPPER_CLOSE, speed=self.fine_speed, tol=0.005, max_steps=30)
        self._note("over target")
        bottom = float(self._cloud(goal.obj)[:, 2].min())
        release = carry.copy()
        release[2] -= max(bottom - (surface + 0.01), 0.0)
        yield from self._descend(release, yaw, GRIPPER_CLOSE)
        self._note("releasing")
        yield from self._gripper(GRIPPER_OPEN, 10)
        yield from self._retreat(yaw)
        for _ in range(10):  # let the object settle before judging
            if self._goal_true(goal):
                return True
            yield self._hold(GRIPPER_OPEN)
        return self._goal_true(goal)

    # ---- closed containers (the microwave) ---------------------------------------------------
    def _owner_boxes(self, region: str) -> tuple[list[Box], np.ndarray, np.ndarray, np.ndarray] | None:
        """The fixed walls (no jointed parts) of the fixture a site region belongs to, and the
        region's centre, half size and axes; None when the region has no fixture owner."""
        inner = self._inner
        if region not in inner.object_sites_dict:
            return None
        owner = inner.object_sites_dict[region].parent_name
        if owner not in inner.fixtures_dict:
            return None
        model = inner.sim.model
        root = inner.obj_body_id[owner]
        bodies = _subtree(model._model, root)
        moving: set[int] = set()  # doors, drawers and whatever hangs on them
        for b in bodies:
            if model._model.body_jntnum[b] > 0:
                moving |= _subtree(model._model, b)
        walls = [box for b in bodies - moving for box in geom_boxes(inner.sim, b, children=False)]
        site = model.site_name2id(region)
        centre = np.array(inner.sim.data.site_xpos[site])
        return walls, centre, np.array(model.site_size[site]), np.array(inner.sim.data.site_xmat[site]).reshape(3, 3)

    def _opening(self, region: str) -> tuple[np.ndarray, np.ndarray, float] | None:
        """For a region with a roof over it (inside the microwave): the horizontal direction out
        of its open side, the point where the roof ends along it, and the floor's height; None for
        open containers (a basket, a drawer), which are filled from above."""
        found = self._owner_boxes(region)
        if found is None:
            return None
        walls, centre, half, axes = found
        roof = np.array([centre[0], centre[1], centre[2] + half[2] + 0.005])
        if not any(_inside(b, roof) for b in walls):
            return None
        best = None
        for k in (0, 1):
            for sign in (-1.0, 1.0):
                o = sign * np.array([axes[0, k], axes[1, k], 0.0])
                o /= np.linalg.norm(o)
                steps = np.arange(0.0, 0.4, 0.004)
                side = [centre + s * o for s in steps]
                if any(_inside(b, q) for b in walls for q in side):
                    continue  # a wall on this side
                covered = [s for s in steps if any(_inside(b, roof + s * o) for b in walls)]
                toward = float(o[:2] @ (self._robot_xy() - centre[:2]))
                if best is None or toward > best[0]:
                    best = (toward, o, roof + max(covered) * o)
        if best is None:
            return None
        under = [b for b in walls if _inside(b, np.array([centre[0], centre[1], b.centre[2]]))]
        floor = max(
            (float(b.centre[2] + np.abs(b.axes[2]) @ b.half) for b in under if b.centre[2] < centre[2]),
            default=centre[2] - half[2],
        )
        return best[1], best[2], floor

    def _insert(self, goal: PlaceGoal, out: np.ndarray, lip: np.ndarray, floor: float) -> Iterator[np.ndarray]:
        """Put ``goal.obj`` into a closed container through its open side: pinch its handle from
        above (the palm stays outside, beyond the roof's edge), carry it level with the floor,
        slide it in, let go. The object turns in the hand so that its handle faces out."""
        cloud = self._cloud(goal.obj)
        found = handle_grasp(cloud)
        if found is None:
            self._note(f"{goal.obj}: no handle to slide it into {goal.target} by")
            return False
        grasp, u = found
        turn = float(np.arctan2(out[1], out[0]) - np.arctan2(u[1], u[0]))
        turn = (turn + np.pi) % (2 * np.pi) - np.pi
        yaw_end = wrap_yaw(grasp.yaw + turn, grasp.yaw + turn)  # half a turn round if the wrist needs it
        self._note(
            f"{goal.obj}: handle grasp at {np.round(grasp.pos, 3).tolist()} yaw {grasp.yaw:.2f}, turn {turn:.2f}"
        )
        yield from self._approach(grasp.pos, grasp.yaw, goal.obj, float(cloud[:, 2].max()))
        yield from self._gripper(GRIPPER_CLOSE)
        obj0 = self._body_pos(goal.obj)
        p, _ = self._eef()
        rot = Rotation.from_euler("z", turn)
        offset = rot.apply(obj0 - p)  # object origin from the grip site, once turned
        bottom = float(cloud[:, 2].min()) - grasp.pos[2]
        grip_end = lip + out * (PALM_HALF + 0.008)
        grip_end[2] = floor + 0.018 - bottom  # a mug held by its handle tips forward: keep its lip off the floor edge
        target_xy, _, _ = self._target(goal)
        lateral = np.array([-out[1], out[0], 0.0])
        grip_end += lateral * float((np.append(target_xy, 0) - (grip_end + offset)) @ lateral)
        staging = grip_end + out * 0.12
        lift_z = max(
            self._obstacle_top(goal.obj, obj0[:2], staging[:2]) + self.clearance - bottom, staging[2], p[2] + 0.03
        )
        if not (yield from self._lift(goal.obj, obj0, grasp.yaw, lift_z)):
            return False
        yield from self._move(
            np.array([staging[0], staging[1], lift_z]), yaw_end, GRIPPER_CLOSE, tol=0.015, max_steps=100
        )
        yield from self._move(staging, yaw_end, GRIPPER_CLOSE, speed=self.fine_speed, tol=0.01)
        self._note("at the opening")
        yield from self._move(grip_end, yaw_end, GRIPPER_CLOSE, speed=self.fine_speed, tol=0.006, max_steps=80)
        yield from self._gripper(GRIPPER_OPEN, 10)
        p, _ = self._eef()
        yield from self._move(p + np.array([0, 0, 0.04]), yaw_end, GRIPPER_OPEN, tol=0.015, max_steps=30)
        yield from self._nudge_in(goal, out, lip, yaw_end)
        p, _ = self._eef()
        yield from self._move(p + out * 0.06, yaw_end, GRIPPER_OPEN, tol=0.02, max_steps=30)
        yield from self._retreat(yaw_end)
        for _ in range(10):
            if self._goal_true(goal):
                return True
            yield self._hold(GRIPPER_OPEN)
        return self._goal_true(goal)

    def _nudge_in(self, goal: PlaceGoal, out: np.ndarray, lip: np.ndarray, yaw: float) -> Iterator[np.ndarray]:
        """Push the object, by its outermost part (the handle), until its origin lies 1.5 cm
        inside the region — as far as the palm can follow without passing under the roof."""
        inner = self._inner
        site = inner.sim.model.site_name2id(goal.target)
        centre = np.array(inner.sim.data.site_xpos[site])
        axes = np.array(inner.sim.data.site_xmat[site]).reshape(3, 3)
        reach = float(np.abs(axes.T @ out) @ np.array(inner.sim.model.site_size[site]))
        need = float((centre - out * (reach - 0.015) - self._body_pos(goal.obj)) @ -out)  # metres still to go
        if need <= 0:
            return
        cloud = self._cloud(goal.obj)
        along = cloud @ out
        face = cloud[along > along.max() - 0.005]
        contact = face.mean(0) + out * (FINGER_HALF + 0.012)
        contact[2] = float(np.median(face[:, 2]))
        deepest = float(lip @ -out) - PALM_HALF - 0.003  # the grip site may go this far in
        end = contact - out * (need + 0.012 + 0.005)
        end -= out * min(0.0, deepest - float(end @ -out))  # (never past it)
        self._note(f"{goal.obj}: nudged {need:.3f} m in")
        yield from self._gripper(GRIPPER_CLOSE, 6)
        p, _ = self._eef()
        yield from self._move(np.array([contact[0], contact[1], p[2]]), yaw, GRIPPER_CLOSE, tol=0.01, max_steps=40)
        yield from self._move(contact, yaw, GRIPPER_CLOSE, speed=self.fine_speed, tol=0.008, max_steps=40)
        yield from self._move(end, yaw, GRIPPER_CLOSE, speed=self.fine_speed, tol=0.006, max_steps=60)
        yield from self._gripper(GRIPPER_OPEN, 4)

    def _lift(self, obj: str, obj0: np.ndarray, yaw: float, lift_z: float) -> Iterator[np.ndarray]:
        """Just grasped ``obj`` (resting at ``obj0``): up 3 cm slowly, then to ``lift_z``; returns
        whether it came along (if not, the fingers open again)."""
        p, _ = self._eef()
        yield from self._move(p + np.array([0, 0, 0.03]), yaw, GRIPPER_CLOSE, speed=self.fine_speed, tol=0.01)
        yield from self._move(np.array([p[0], p[1], lift_z]), yaw, GRIPPER_CLOSE, tol=0.02)
        if self._body_pos(obj)[2] - obj0[2] < 0.02:
            self._note(f"{obj}: not lifted")
            yield from self._gripper(GRIPPER_OPEN, 8)
            return False
        return True

    def _hand_local(self) -> tuple[np.ndarray, np.ndarray]:
        """The open hand's collision vertices in the grip-site frame, and the forearm's (link 6)
        as world-frame offsets from the grip site. Taken on the first grasp of an episode, when
        the fingers are open; link 6 sits above joint 7, so it does not turn with the hand's yaw."""
        if self._hand is None:
            inner = self._inner
            model = inner.sim.model
            p, r = self._eef()
            hand = object_cloud(inner.sim, model.body_name2id("robot0_link7"))
            link6 = np.concatenate(geom_clouds(inner.sim, model.body_name2id("robot0_link6"), children=False))
            self._hand = (r.inv().apply(hand - p), link6 - p)
        return self._hand

    def _choose_grasp(self, goal: PlaceGoal, cloud: np.ndarray, table: float) -> Grasp | None:
        """The most preferred grasp whose hand clears the neighbours and that was not tried yet."""
        inner = self._inner
        obstacles = [
            part
            for n in list(inner.objects_dict) + list(inner.fixtures_dict)
            if n != goal.obj
            for part in geom_boxes(inner.sim, inner.obj_body_id[n])
        ]
        cands = grasp_candidates(cloud, robot_xy=self._robot_xy(), current_yaw=self._yaw(), table_z=table)
        cands = [
            g
            for g in cands
            if not any(np.linalg.norm(g.pos - t.pos) < 0.01 and abs(wrap_yaw(g.yaw - t.yaw)) < 0.2 for t in self._tried)
        ]
        if not cands:
            return None
        depth = [hand_penetration(self._hand_local(), g, obstacles) for g in cands]
        best = next((g for g, d in zip(cands, depth) if d <= 0.0), cands[int(np.argmin(depth))])
        self._tried.append(best)
        return best

    def _obstacle_top(self, exclude: str, start: np.ndarray, end: np.ndarray, margin: float = 0.12) -> float:
        """Highest top of objects/fixtures other than ``exclude`` (the carried or handled one)
        within ``margin`` of the path; the top of ``exclude`` when nothing is near."""
        inner = self._inner
        top = -np.inf
        seg = end - start
        for name in list(inner.objects_dict) + list(inner.fixtures_dict):
            if name == exclude:
                continue
            c = self._cloud(name)
            if not len(c):
                continue
            xy = c[:, :2]
            t = np.clip(((xy - start) @ seg) / (seg @ seg + 1e-9), 0, 1)
            d = np.linalg.norm(xy - (start + t[:, None] * seg), axis=1)
            if d.min() < margin:
                top = max(top, float(c[:, 2].max()))
        return top if np.isfinite(top) else float(self._cloud(exclude)[:, 2].max())
