"""``ivlr-gym bench eval|render``: where an evaluation episode's wall time goes, and where a
camera render's goes.

``bench eval`` runs the real evaluator (``ivlr_gym.evaluate`` with an ``out_dir`` and trace
storyboards, as the main job does) for a shipped policy and splits the wall time of the run into
exclusive parts, measured by light timers put around the methods that do each thing — on the
instances (or, for the record writer and the storyboard, the class) for the duration of the run,
so nothing behaves differently:

* ``reset``: ``env.reset`` minus the trace generation and the rendering inside it;
* ``trace``: the policy's ``generate_trace`` (called by the trace wrapper at reset);
* ``physics``: the adapter's backend step (``_backend_step``) minus the rendering inside it
  (LIBERO samples its cameras inside its step);
* ``rendering``: ManiSkill's camera capture (``_render``: SAPIEN's scene update, both cameras'
  picture, read-back, conversion); LIBERO's ``MjSim.render`` calls (MuJoCo's scene update,
  offscreen render and pixel read-back, once per camera);
* ``policy``: ``policy.act``;
* ``records`` / ``storyboard`` / ``video``: the harness writing ``episodes.jsonl``, the trace
  storyboards and videos;
* ``harness``: the rest — the wrappers, the adapter's own step code (action check, success,
  grasp, observation copies), the evaluator's loop and set-up.

The parts add up to the wall time by construction (``harness`` is wall minus the rest, never
negative since the timed parts are exclusive). The ratio printed is wall / (physics + rendering
+ policy + trace); the goal is ≤ 1.3.

``bench render`` profiles one render of both cameras on each suite, stage by stage (see
:func:`profile_maniskill_render` and :func:`profile_libero_render`).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from collections import defaultdict
from typing import Any, Callable

import numpy as np

DEFAULT_CHECKPOINT = "checkpoints/pushcube/full"
EVAL_ENVS = {
    "IVLR-ManiSkill-PushCube-v0": {"image_size": 64},
    "IVLR-LiberoLong-v0": {"task_id": 0, "image_size": 128},
}
"""The envs of ``bench eval`` and their make kwargs: PushCube at the shipped policy's 64 px; a
LIBERO-Long task at the 128 px the LIBERO figures of the README use (the policy resizes)."""
PARTS = ("reset", "trace", "physics", "rendering", "policy", "records", "storyboard", "video", "harness")
CORE = ("physics", "rendering", "policy", "trace")
"""The denominator of the ratio: what an episode cannot do without."""


class SplitTimer:
    """Exclusive timers around methods: a timed call nested in another timed call (a render
    inside a reset) counts for its own part only, and is subtracted from the outer one."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._stack: list[list[float]] = []
        self._patches: list[tuple[Any, str, bool, Any]] = []

    def wrap(self, obj: Any, name: str, part: str) -> None:
        """Time ``obj.name`` (an instance's method, or a class's function) as ``part``."""
        inner = getattr(obj, name)
        own = name in vars(obj)
        original = vars(obj).get(name)

        def timed(*args, **kwargs):
            frame = [0.0]
            self._stack.append(frame)
            t0 = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                dt = time.perf_counter() - t0
                self._stack.pop()
                self.seconds[part] += dt - frame[0]
                self.calls[part] += 1
                if self._stack:
                    self._stack[-1][0] += dt

        setattr(obj, name, timed)  # on an instance it shadows the method; on a class it replaces it
        self._patches.append((obj, name, own, original))

    def restore(self) -> None:
        for obj, name, own, original in reversed(self._patches):
            if own:
                setattr(obj, name, original)
            else:
                delattr(obj, name)
        self._patches.clear()


def _instrument(timer: SplitTimer, env: Any, policy: Any) -> None:
    """Timers on the adapter under ``env``, the outer reset, the policy and the harness writers."""
    import imageio.v2

    from ivlr_gym.envs.libero import LiberoEnv
    from ivlr_gym.evaluation import runner
    from ivlr_gym.trace import Trace

    base = env.unwrapped
    timer.wrap(env, "reset", "reset")
    timer.wrap(policy, "generate_trace", "trace")
    timer.wrap(policy, "act", "policy")
    timer.wrap(base, "_backend_step", "physics")
    if isinstance(base, LiberoEnv):  # cameras are sampled inside LIBERO's step: time MuJoCo's render
        timer.wrap(base.backend.env.sim, "render", "rendering")
    else:
        timer.wrap(base, "_render", "rendering")
    timer.wrap(runner._Writer, "write", "records")
    timer.wrap(Trace, "storyboard", "storyboard")
    timer.wrap(imageio.v2, "mimsave", "video")


def bench_eval_env(
    env_id: str,
    checkpoint: str = DEFAULT_CHECKPOINT,
    episodes: int = 2,
    step_budget: int | None = None,
    seed: int = 0,
    video: bool = False,
    **make_kwargs: Any,
) -> dict[str, Any]:
    """Split the wall time of ``episodes`` evaluation episodes of ``checkpoint`` on ``env_id``.

    Env creation, simulator start-up, the first render and the policy's load happen before the
    clock starts (once per evaluation, not per episode). Returns the seconds per part (totals over the
    episodes), ``wall_s``, per-episode means, counts and the ratio.
    """
    import gymnasium as gym

    from ivlr_gym.entry_points import IVLR_POLICY, load_entry_point
    from ivlr_gym.evaluation import evaluate
    from ivlr_gym.evaluation.runner import prepare_env
    from ivlr_gym.registration import register_envs

    register_envs()
    kwargs = {**EVAL_ENVS.get(env_id, {}), **make_kwargs}
    if step_budget is not None:
        kwargs["step_budget"] = step_budget
    env = gym.make(env_id, **kwargs)
    policy = load_entry_point(IVLR_POLICY).from_pretrained(checkpoint)
    env = prepare_env(env, policy)  # the trace wrapper with the policy as generator, as evaluate() does
    env.unwrapped.warm_up()  # simulator start-up (LIBERO's model build, SAPIEN's scene) is not an episode's
    # nor is the first render (SAPIEN/lavapipe compiles its pipelines then: ≈ 10–40 s here) or the
    # first trace (torch's warm-up): one untimed reset outside the evaluated episodes
    env.reset(seed=seed + 10**6)
    timer = SplitTimer()
    _instrument(timer, env, policy)
    out_dir = tempfile.mkdtemp(prefix="ivlr-bench-eval-")
    try:
        t0 = time.perf_counter()
        result = evaluate(
            policy, env, episodes=episodes, seed=seed, out_dir=out_dir, storyboard=True, video=video,
            progress=False, on_error="raise",
        )  # fmt: skip
        wall = time.perf_counter() - t0
    finally:
        timer.restore()
        env.close()
    parts = {p: timer.seconds.get(p, 0.0) for p in PARTS if p != "harness"}
    parts["harness"] = wall - sum(parts.values())
    steps = sum(r.length for r in result.records)
    core = sum(parts[p] for p in CORE)
    return {
        "env_id": env_id, "make_kwargs": kwargs, "checkpoint": checkpoint, "episodes": len(result.records),
        "steps": steps, "success": sum(r.success for r in result.records), "wall_s": wall, "parts_s": parts,
        "calls": {p: timer.calls.get(p, 0) for p in PARTS if p != "harness"},
        "per_episode_s": {p: v / max(len(result.records), 1) for p, v in {**parts, "wall": wall}.items()},
        "ms_per_render_call": 1e3 * parts["rendering"] / max(timer.calls.get("rendering", 0), 1),
        "ms_per_physics_step": 1e3 * parts["physics"] / max(timer.calls.get("physics", 0), 1),
        "ratio": wall / core if core > 0 else float("nan"),
        "ratio_without_reset": (wall - parts["reset"]) / core if core > 0 else float("nan"),
        "out_dir": out_dir,
    }  # fmt: skip


def bench_eval(
    env_ids: list[str] | None = None, checkpoint: str | None = None, episodes: int = 2, step_budget: int | None = None
) -> list[tuple[str, dict[str, Any]]]:
    rows = []
    for env_id in env_ids or list(EVAL_ENVS):
        rows.append((env_id, bench_eval_env(env_id, checkpoint or DEFAULT_CHECKPOINT, episodes, step_budget)))
    return rows


def print_eval(rows: list[tuple[str, dict[str, Any]]]) -> None:
    print("ratio = wall / (physics + rendering + policy + trace), goal <= 1.3; seconds per episode")
    print("| env | episodes × steps | wall | " + " | ".join(PARTS) + " | ratio (w/o reset) |")
    print("|---|---|---|" + "---|" * len(PARTS) + "---|")
    for env_id, r in rows:
        per = r["per_episode_s"]
        cells = " | ".join(f"{per[p]:.3f}" for p in PARTS)
        steps = r["steps"] / max(r["episodes"], 1)
        print(f"| {env_id} | {r['episodes']} × {steps:.0f} | {per['wall']:.3f} | {cells} | "
              f"**{r['ratio']:.3f}** ({r['ratio_without_reset']:.3f}) |")  # fmt: skip
    for env_id, r in rows:
        print(f"{env_id}: {r['calls']['rendering']} render calls, {r['ms_per_render_call']:.1f} ms each; "
              f"{r['calls']['physics']} backend steps, {r['ms_per_physics_step']:.1f} ms each")  # fmt: skip


# ---- rendering profile -----------------------------------------------------------------------
def _median_ms(fn: Callable[[], Any], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def profile_maniskill_render(image_size: int = 64, repeats: int = 10, wrist: bool = True) -> dict[str, float]:
    """One render of both PushCube cameras, stage by stage (SAPIEN 3.0): ``scene.update_render``
    (pose sync into the render scene), each camera's ``take_picture`` (the Vulkan draw on
    lavapipe) with and without the wrist camera's housing mesh, ``get_picture`` (read-back to a
    tensor) and the conversion to numpy; the adapter's whole render, exact
    (``low_poly_housing=False``) and with the decimated housing (the default), each against
    ManiSkill's own sensor path in ABBA pairs; the triangles drawn, and a state-only step."""
    import gymnasium as gym

    from ivlr_gym.registration import register_envs

    register_envs()
    env = gym.make("IVLR-ManiSkill-PushCube-v0", image_size=image_size, wrist=wrist, low_poly_housing=False)
    env.reset(seed=0)
    base = env.unwrapped
    ms = base.backend
    scene = ms.scene
    cams = list(scene.sensors.values())
    names = [c.config.shader_config.texture_names for c in cams]
    out: dict[str, float] = {"cameras": float(len(cams)), "image_size": float(image_size)}
    from ivlr_gym.bench.timing import paired

    # the adapter's render vs ManiSkill's own sensor path (what the adapter called before the
    # wrist camera drew without its housing): same frames, ABBA pairs
    per = lambda fn: lambda: _median_ms(fn, 2) / 1e3  # noqa: E731
    old, new, ratio = paired(per(ms._get_obs_sensor_data), per(base._render), pairs=max(2, repeats // 2))
    out.update(maniskill_sensor_path_ms=1e3 * old, adapter_render_ms=1e3 * new, adapter_vs_maniskill_ratio=ratio)

    def low_poly_render():
        base.low_poly_housing = True
        try:
            return base._render()
        finally:
            base.low_poly_housing = False

    low_poly_render()  # the decimation (or cache read) and the copy's first upload, untimed
    old, new, ratio = paired(per(ms._get_obs_sensor_data), per(low_poly_render), pairs=max(2, repeats // 2))
    out.update(
        low_poly_maniskill_sensor_path_ms=1e3 * old, low_poly_render_ms=1e3 * new, low_poly_vs_maniskill_ratio=ratio
    )
    out["update_render_ms"] = _median_ms(
        lambda: scene.update_render(update_sensors=True, update_human_render_cameras=False), repeats
    )
    for i, cam in enumerate(cams):
        out[f"cam{i}_take_picture_ms"] = _median_ms(cam.camera.take_picture, repeats)
        textures = [t for t, mods in names[i].items() if "rgb" in mods]
        out[f"cam{i}_get_picture_ms"] = _median_ms(lambda cam=cam, t=textures: cam.camera.get_picture(t), repeats)
        data = cam.get_obs(position=False, segmentation=False)
        out[f"cam{i}_to_numpy_ms"] = _median_ms(
            lambda d=data: np.ascontiguousarray(d["rgb"][0].cpu().numpy(), dtype=np.uint8), repeats
        )
        out[f"cam{i}_get_obs_ms"] = _median_ms(lambda cam=cam: cam.get_obs(position=False, segmentation=False), repeats)
    housing = [b for b, _ in base._wrist_housing()]
    for i, cam in enumerate(cams):
        for body in housing:
            body.visibility = 0.0
        out[f"cam{i}_take_picture_no_housing_ms"] = _median_ms(cam.camera.take_picture, repeats)
        for body in housing:
            body.visibility = 1.0
    tris = {}
    for sub in scene.sub_scenes:
        for body in sub.render_system.render_bodies:
            name = body.entity.name if body.entity is not None else "?"
            name = body.name if body.name == base.LOW_POLY_NAME else name
            tris[name] = tris.get(name, 0) + sum(
                len(p.get_triangles()) for s in body.render_shapes for p in getattr(s, "parts", [])
            )
    out["low_poly_housing_triangles_k"] = tris.pop(base.LOW_POLY_NAME, 0) / 1e3
    out["scene_triangles_k"] = sum(tris.values()) / 1e3
    out["housing_triangles_k"] = tris.get(base.WRIST_MOUNT_HIDDEN, 0) / 1e3
    shader = cams[0].config.shader_config
    out["shader"] = getattr(cams[0].config, "shader_pack", None) or str(getattr(shader, "shader_pack", "?"))
    zero = np.zeros(7, np.float32)
    base.request_images(False)
    out["state_step_ms"] = _median_ms(lambda: env.step(zero), repeats)
    env.close()
    return out


def profile_libero_render(image_size: int = 128, repeats: int = 10) -> dict[str, float]:
    """One render of LIBERO-Long task 0's two cameras, stage by stage (MuJoCo 2.3 offscreen on
    EGL): ``mjv_updateScene`` (pose sync into the render scene), ``mjr_render`` (the GL draw:
    Mesa llvmpipe on this CPU) and ``mjr_readPixels`` (the read-back), per camera; the whole
    ``MjSim.render`` call and a camera-free step for comparison."""
    import gymnasium as gym
    import mujoco

    from ivlr_gym.envs.libero import CAMERAS
    from ivlr_gym.registration import register_envs

    register_envs()
    env = gym.make("IVLR-LiberoLong-v0", task_id=0, image_size=image_size)
    env.reset(seed=0, options={"task_id": 0, "episode": 0})
    base = env.unwrapped
    sim = base.backend.env.sim
    ctx = sim._render_context_offscreen
    out: dict[str, float] = {"image_size": float(image_size), "ngeom": float(sim.model._model.ngeom)}
    h = w = image_size
    for key, cam in CAMERAS.items():
        name = cam.replace("_image", "")
        cid = sim.model.camera_name2id(name)
        out[f"{key}_sim_render_ms"] = _median_ms(lambda n=name: sim.render(camera_name=n, width=w, height=h), repeats)
        ctx.cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        ctx.cam.fixedcamid = cid
        viewport = mujoco.MjrRect(0, 0, w, h)
        m, d = sim.model._model, sim.data._data
        out[f"{key}_update_scene_ms"] = _median_ms(
            lambda: mujoco.mjv_updateScene(m, d, ctx.vopt, ctx.pert, ctx.cam, mujoco.mjtCatBit.mjCAT_ALL, ctx.scn),
            repeats,
        )
        out[f"{key}_mjr_render_ms"] = _median_ms(lambda: mujoco.mjr_render(viewport, ctx.scn, ctx.con), repeats)
        rgb = np.empty((h, w, 3), np.uint8)
        out[f"{key}_read_pixels_ms"] = _median_ms(lambda: mujoco.mjr_readPixels(rgb, None, viewport, ctx.con), repeats)
    out["scene_geoms"] = float(ctx.scn.ngeom)
    m = sim.model._model
    out["model_mesh_triangles_k"] = float(m.nmeshface) / 1e3
    out["shadow_casting_lights"] = float(sum(bool(x) for x in m.light_castshadow))
    out["shadow_map_size"] = float(m.vis.quality.shadowsize)
    out["offscreen_buffer"] = f"{ctx.con.offWidth}x{ctx.con.offHeight}"
    out["offscreen_samples"] = float(m.vis.quality.offsamples)
    # what each costly feature adds (these change the frames: a measurement, not an option)
    for flag in ("SHADOW", "REFLECTION"):
        f = getattr(mujoco.mjtRndFlag, f"mjRND_{flag}")
        was = ctx.scn.flags[f]
        out[f"{flag.lower()}s_on"] = float(was)
        ctx.scn.flags[f] = 0
        try:
            out[f"wrist_image_mjr_render_without_{flag.lower()}s_ms"] = _median_ms(
                lambda: mujoco.mjr_render(viewport, ctx.scn, ctx.con), repeats
            )
        finally:
            ctx.scn.flags[f] = was
    zero = np.zeros(7, np.float32)
    zero[6] = -1
    base.request_images(False)
    out["camera_free_step_ms"] = _median_ms(lambda: env.step(zero), repeats)
    base.request_images(True)
    out["two_camera_step_ms"] = _median_ms(lambda: env.step(zero), repeats)
    env.close()
    return out


def compare_libero_low_poly(image_size: int = 64, pairs: int = 8) -> dict[str, float]:
    """LIBERO-Long task 0's two cameras drawn with the official meshes and with the decimated
    ones (``low_poly_meshes=True``), side by side in one env (ABBA pairs; the meshes are swapped
    and uploaded between the timed draws), the triangles drawn and the frames' mean absolute
    difference (grey levels of 255)."""
    import gymnasium as gym

    from ivlr_gym.bench.timing import paired
    from ivlr_gym.envs.mujoco_meshes import decimate_visual_meshes, upload_meshes, visual_only_meshes
    from ivlr_gym.registration import register_envs

    register_envs()
    env = gym.make("IVLR-LiberoLong-v0", task_id=0, image_size=image_size)
    env.reset(options={"episode": 0})
    base = env.unwrapped
    sim = base.backend.env.sim
    m = sim.model._model
    fields = ("mesh_face", "mesh_facenormal", "mesh_facetexcoord", "mesh_normal", "mesh_facenum")
    triangles = lambda: sum(int(m.mesh_facenum[i]) for i in visual_only_meshes(m)) / 1e3  # noqa: E731
    out = {"image_size": float(image_size), "official_visual_triangles_k": triangles()}
    official = {f: getattr(m, f).copy() for f in fields}
    meshes = decimate_visual_meshes(m).meshes
    low = {f: getattr(m, f).copy() for f in fields}
    out["low_poly_visual_triangles_k"] = triangles()

    def drawn_with(arrays: dict[str, np.ndarray]) -> Callable[[], float]:
        def timed() -> float:
            for f in fields:
                getattr(m, f)[:] = arrays[f]
            upload_meshes(m, sim._render_context_offscreen, meshes)
            return _median_ms(base._render_now, 3) / 1e3

        return timed

    t_official, t_low, ratio = paired(drawn_with(official), drawn_with(low), pairs=pairs)
    out.update(
        official_two_cameras_ms=1e3 * t_official, low_poly_two_cameras_ms=1e3 * t_low, low_poly_vs_official_ratio=ratio
    )
    frames = []
    for arrays in (official, low):
        drawn_with(arrays)()
        frames.append(base._render_now())
    for cam in frames[0]:
        diff = np.abs(frames[0][cam].astype(int) - frames[1][cam].astype(int))
        out[f"{cam}_mean_abs_difference"] = float(diff.mean())
    env.close()
    return out


def print_render(rows: list[tuple[str, dict[str, Any]]]) -> None:
    for name, res in rows:
        print(f"{name}:")
        for k, v in res.items():
            print(f"  {k}: {v:.2f}" if isinstance(v, float) else f"  {k}: {v}")


def main(what: str, args: Any) -> int:
    if what == "eval":
        envs = getattr(args, "env", None) or None
        rows = bench_eval(envs, getattr(args, "checkpoint", None), args.eval_episodes, args.step_budget)
        print_eval(rows)
        return 0
    if what == "render":
        rows = [("ManiSkill PushCube, both cameras, 64 px (median ms)", profile_maniskill_render())]
        if not getattr(args, "skip_libero", False):
            rows.append(("LIBERO-Long task 0, both cameras, 128 px (median ms)", profile_libero_render()))
            rows.append(("LIBERO-Long task 0, official vs decimated meshes, 64 px", compare_libero_low_poly()))
        print_render(rows)
        return 0
    raise SystemExit(f"unknown benchmark {what!r}")
