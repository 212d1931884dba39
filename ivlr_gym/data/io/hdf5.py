"""Demos in HDF5 files: the LIBERO/robomimic layout (read and written) and ManiSkill3
trajectory files (read only): two formats of :mod:`ivlr_gym.data.io.formats`.

On-disk layout written by :func:`write_demos` — the LIBERO/robomimic one, so the original
LIBERO datasets load unchanged and files written here load in LIBERO/robomimic tooling::

    data                      group; attrs: env_name, problem_info (JSON, with
                              "language_instruction"), env_args (JSON), bddl_file_name,
                              num_demos, total (= sum of num_samples)
    data/demo_<k>             group; attrs: num_samples (= T, the number of actions)
    data/demo_<k>/actions     (T, A) float
    data/demo_<k>/obs/<key>   (T or T+1, ...) e.g. agentview_rgb, eye_in_hand_rgb uint8
                              (T, H, W, 3); ee_states, gripper_states, joint_states
    data/demo_<k>/states      (T, D) simulator state (optional)
    data/demo_<k>/rewards     (T,)   (optional)
    data/demo_<k>/dones       (T,)   (optional)
    data/demo_<k>/privileged/<key>   ivlr-gym addition: per-step privileged state (object
                              poses, contact flags, ...) that a policy must not see but
                              annotators and scripted labels may; robomimic ignores it
    data/demo_<k>/<other>     any other per-step dataset (LIBERO's robot_states, ...),
                              kept as ``Demo.extras``

ivlr-gym also writes per-demo attrs ``ivlr_demo_id``, ``ivlr_instruction``, ``ivlr_env_id``,
``ivlr_success`` and ``ivlr_metadata`` (JSON) so that demos of several tasks can share a file
and ids survive the robomimic ``demo_<k>`` naming. Files without them (the originals) read
with the instruction from ``problem_info``, the env id from ``env_name``/``env_args`` and
success from ``dones[-1]`` (LIBERO keeps successful demos only).

Nested keys are joined with ``/`` (``obs["sensor_data/base_camera/rgb"]``); writing such a
key creates the nested groups again.

ManiSkill3 trajectory files (``RecordEpisode``: ``traj_<k>/{actions, obs, env_states,
terminated, truncated, success, rewards}`` plus the sibling ``.json`` with ``env_info`` and
``episodes``) are read by :func:`read_maniskill`. Their observations have T+1 steps (the
final observation is kept, which UVD needs as the goal frame); ``env_states`` becomes
``privileged["env_states/..."]``.
"""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Sequence

import numpy as np

from ivlr_gym.data.io.demo_record import (
    RESERVED_METADATA,
    Demo,
    DemoFormatError,
    _json_default,
)

if TYPE_CHECKING:  # h5py is imported inside the functions that need it
    import h5py

_DEMO_NAME = re.compile(r"^demo_(\d+)$")
_PARTIAL = "_partial_"
_DEMO_ATTR_KEYS = ("ivlr_demo_id", "ivlr_instruction", "ivlr_env_id", "ivlr_success", "ivlr_metadata")
_STANDARD_DATASETS = ("actions", "obs", "states", "rewards", "dones", "privileged")


def write_demos(
    path: str | Path,
    demos: Iterable[Demo],
    append: bool = True,
    compression: str | None = "gzip",
) -> list[str]:
    """Write demos into a LIBERO/robomimic HDF5 file; return the ids actually written.

    Args:
        path: the ``.hdf5`` file (parent folders are created).
        demos: the demos; ones whose id is already in the file (or earlier in ``demos``) are
            skipped, so re-running an interrupted collection resumes it.
        append: False truncates an existing file first.
        compression: h5py compression for image arrays (uint8 with 4 dims); None for none.

    Each demo is written under a temporary name and renamed when complete, so a crash never
    leaves a half-written ``demo_<k>`` (leftovers are removed by the next call).

    Raises:
        DemoFormatError: ``path`` exists but is not a LIBERO-layout file, or metadata is not
            JSON-serialisable.
    """
    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    written: list[str] = []
    with _open(path, "a" if append else "w") as f:
        if "data" in f and not isinstance(f["data"], h5py.Group):
            raise DemoFormatError(f"{path}: 'data' is not a group; not a LIBERO/robomimic file")
        if "data" not in f and any(k.startswith("traj_") for k in f):
            raise DemoFormatError(f"{path} is a ManiSkill3 trajectory file; write LIBERO-layout demos to a new file")
        data = f.require_group("data")
        for name in [n for n in data if n.startswith(_PARTIAL)]:
            del data[name]
        present = {_stored_id(data[n], n): n for n in _demo_names(data)}
        shape = _file_shape(data, present) if present else None
        for demo in demos:
            if not isinstance(demo, Demo):
                raise DemoFormatError(f"{path}: write_demos takes Demo objects, got {type(demo).__name__}")
            if demo.demo_id in present:
                continue
            shape = _check_shape(shape, _demo_shape(demo), path, demo.demo_id)
            if "problem_info" not in data.attrs:
                _write_file_attrs(data, demo)
            name = _free_name(data, demo.demo_id)
            tmp = _PARTIAL + name
            _write_demo(data.create_group(tmp), demo, compression, path)
            data.move(tmp, name)
            present[demo.demo_id] = name
            written.append(demo.demo_id)
            data.attrs["num_demos"] = len(present)
            data.attrs["total"] = int(sum(int(data[n].attrs["num_samples"]) for n in present.values()))
            f.flush()
        if "num_demos" not in data.attrs:
            data.attrs["num_demos"] = 0
            data.attrs["total"] = 0
    return written


def _demo_shape(demo: Demo) -> dict[str, Any]:
    """What every demo of one file shares: the env and each camera's frame shape."""
    cams = {k: tuple(v.shape[1:]) for k, v in demo.obs.items() if v.dtype == np.uint8 and v.ndim == 4}
    return {"env": demo.env_id, "cameras": cams}


def _file_shape(data: "h5py.Group", present: dict[str, str]) -> dict[str, Any]:
    import h5py

    first = data[next(iter(present.values()))]
    cams: dict[str, tuple[int, ...]] = {}
    obs = first.get("obs")
    if isinstance(obs, h5py.Group):

        def camera(name: str, node: Any) -> None:
            if isinstance(node, h5py.Dataset) and node.dtype == np.uint8 and node.ndim == 4:
                cams[name] = tuple(node.shape[1:])

        obs.visititems(camera)
    env = _attr(first.attrs.get("ivlr_env_id", data.attrs.get("env_name", "")))
    return {"env": env, "cameras": cams}


def _check_shape(have: dict[str, Any] | None, new: dict[str, Any], path: Path, demo_id: str) -> dict[str, Any]:
    """Refuse a demo of another env, camera set or image size than the file's demos (training
    would reject the mixed file later); return the file's shape."""
    if have is None:
        return new

    def cams(c: dict[str, tuple]) -> str:
        return ", ".join(f"{k} {'x'.join(map(str, v))}" for k, v in sorted(c.items())) or "no cameras"

    if have["env"] and new["env"] and have["env"] != new["env"]:
        raise DemoFormatError(
            f"{path} holds demos of {have['env']!r}; demo {demo_id!r} is of {new['env']!r}: write it to another file"
        )
    if have["cameras"] != new["cameras"]:
        raise DemoFormatError(
            f"{path} holds demos with cameras [{cams(have['cameras'])}]; demo {demo_id!r} has [{cams(new['cameras'])}] "
            "(another --image-size or camera set): write it to another file"
        )
    return have


def _write_file_attrs(data: "h5py.Group", demo: Demo) -> None:
    data.attrs["env_name"] = demo.env_id
    data.attrs["problem_info"] = json.dumps(
        {"problem_name": demo.env_id, "domain_name": "", "language_instruction": demo.instruction}
    )
    data.attrs["env_args"] = json.dumps({"type": 1, "env_name": demo.env_id, "env_kwargs": {}})
    data.attrs["bddl_file_name"] = ""
    for key, value in demo.metadata.get("hdf5_attrs", {}).get("data", {}).items():
        if key not in ("num_demos", "total"):
            data.attrs[key] = value


def _write_demo(g: "h5py.Group", demo: Demo, compression: str | None, path: Path) -> None:
    def put(group: "h5py.Group", name: str, arr: np.ndarray) -> None:
        image = arr.dtype == np.uint8 and arr.ndim == 4
        group.create_dataset(name, data=arr, compression=compression if image else None)

    put(g, "actions", demo.actions)
    obs = g.create_group("obs")
    for key, arr in demo.obs.items():
        put(obs, key, arr)
    for name in ("states", "rewards", "dones"):
        if getattr(demo, name) is not None:
            put(g, name, getattr(demo, name))
    if demo.privileged:
        priv = g.create_group("privileged")
        for key, arr in demo.privileged.items():
            priv.create_dataset(key, data=arr)
    for key, arr in demo.extras.items():
        if key.split("/", 1)[0] in _STANDARD_DATASETS:
            raise DemoFormatError(
                f"demo {demo.demo_id!r}: extras key {key!r} collides with {_STANDARD_DATASETS}; rename it"
            )
        put(g, key, arr)
    for key, value in demo.metadata.get("hdf5_attrs", {}).get("demo", {}).items():
        g.attrs[key] = value
    g.attrs["num_samples"] = demo.num_steps
    g.attrs["ivlr_demo_id"] = demo.demo_id
    g.attrs["ivlr_instruction"] = demo.instruction
    g.attrs["ivlr_env_id"] = demo.env_id
    g.attrs["ivlr_success"] = demo.success
    user = {k: v for k, v in demo.metadata.items() if k not in RESERVED_METADATA}
    try:
        g.attrs["ivlr_metadata"] = json.dumps(user, default=_json_default)
    except TypeError as exc:
        raise DemoFormatError(
            f"{path}: demo {demo.demo_id!r} metadata is not JSON-serialisable ({exc}); "
            "keep arrays in Demo.privileged/extras, not metadata"
        ) from exc


def _free_name(data: "h5py.Group", demo_id: str) -> str:
    if _DEMO_NAME.match(demo_id) and demo_id not in data:
        return demo_id
    used = [int(m.group(1)) for n in data if (m := _DEMO_NAME.match(n))]
    return f"demo_{max(used) + 1 if used else 0}"


# ---- reading ------------------------------------------------------------------------------
def layout(path: Path) -> str | None:
    """``"libero"`` or ``"maniskill"`` for an HDF5 file of that layout, else None: how the
    format registry recognises a file, so it never raises."""
    import h5py

    if not path.is_file():
        return None
    try:
        with h5py.File(path, "r") as f:
            return _layout(f)
    except OSError:
        return None


def describe(path: Path) -> str:
    """What a file of neither layout is, for the error that no demo format matches it."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            return (
                "neither a LIBERO/robomimic file (no 'data' group) nor a ManiSkill3 trajectory "
                f"file (no 'traj_<k>' groups); top-level keys: {sorted(f)[:10]}"
            )
    except OSError as exc:
        return f"cannot be opened as HDF5 ({exc})"


def file_identity(path: Path) -> dict[str, Any]:
    """The file's path, size and modification time (for caches keyed on the data)."""
    st = path.stat()
    return {"path": str(path.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def read_libero(path: Path, keys: Sequence[str] | None = None, ids: Sequence[str] | None = None) -> list[Demo]:
    """The demos of a LIBERO/robomimic file (``keys``/``ids`` as in :func:`~ivlr_gym.data.io.demo.read_demos`)."""
    with _open(path, "r") as f:
        return _read_libero(f, path, keys, ids)


def libero_ids(path: Path) -> list[str]:
    """Stored ids (``ivlr_demo_id``, else the group name) in ``demo_<k>`` order, no array read."""
    with _open(path, "r") as f:
        data = f["data"]
        return [_stored_id(data[n], n) for n in _demo_names(data)]


def libero_obs_keys(path: Path) -> list[str]:
    with _open(path, "r") as f:
        data = f["data"]
        names = _demo_names(data)
        return sorted(_leaf_names(data[names[0]]["obs"])) if names else []


def read_maniskill(path: Path, keys: Sequence[str] | None = None, ids: Sequence[str] | None = None) -> list[Demo]:
    """The episodes of a ManiSkill3 trajectory file and its sibling ``.json``."""
    with _open(path, "r") as f:
        return _read_maniskill(f, path, keys, ids)


def maniskill_ids(path: Path) -> list[str]:
    """The ``traj_<k>`` names in the order of the sibling JSON's episodes."""
    with _open(path, "r") as f:
        return [name for name, _ in _maniskill_episodes(path, f)[1]]


def maniskill_obs_keys(path: Path) -> list[str]:
    with _open(path, "r") as f:
        name = _maniskill_episodes(path, f)[1][0][0]
        obs = f[name].get("obs")
        return sorted(_leaf_names(obs)) if obs is not None and hasattr(obs, "visititems") else ["state"]


def _open(path: Path, mode: str) -> "h5py.File":
    import h5py

    if mode == "r" and not path.exists():
        raise FileNotFoundError(f"{path} does not exist; write it with ivlr_gym.data.write_demos")
    if path.is_dir():
        raise DemoFormatError(
            f"{path} is a folder without meta/info.json: neither an HDF5 demo file nor a LeRobotDataset"
        )
    try:
        return h5py.File(path, mode)
    except OSError as exc:
        raise DemoFormatError(f"{path} cannot be opened as HDF5 ({exc})") from exc


def _layout(f: "h5py.File") -> str | None:
    import h5py

    if isinstance(f.get("data"), h5py.Group):
        return "libero"
    if any(k.startswith("traj_") for k in f):
        return "maniskill"
    return None


def _demo_names(data: "h5py.Group") -> list[str]:
    names = [n for n in data if _DEMO_NAME.match(n)]
    return sorted(names, key=lambda n: int(n[5:]))


def _stored_id(group: "h5py.Group", name: str) -> str:
    return _attr(group.attrs.get("ivlr_demo_id", name))


def _attr(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def _json_attr(attrs: dict[str, Any], key: str, path: Path) -> dict[str, Any]:
    if key not in attrs:
        return {}
    try:
        value = json.loads(attrs[key])
    except (TypeError, json.JSONDecodeError) as exc:
        raise DemoFormatError(f"{path}: data attr {key!r} is not JSON ({exc})") from exc
    return value if isinstance(value, dict) else {}


def _flatten(node: "h5py.Group | h5py.Dataset", prefix: str = "") -> dict[str, np.ndarray]:
    import h5py

    if isinstance(node, h5py.Dataset):
        return {prefix: node[()]}
    out: dict[str, np.ndarray] = {}
    for key in node:
        out.update(_flatten(node[key], f"{prefix}/{key}" if prefix else key))
    return out


def _select(group: "h5py.Group", keys: Sequence[str] | None, where: str) -> dict[str, np.ndarray]:
    import h5py

    if keys is None:
        return _flatten(group)
    out: dict[str, np.ndarray] = {}
    for key in keys:
        node = group.get(key)
        if node is None:
            raise DemoFormatError(f"{where} has no observation {key!r}; keys there: {sorted(_leaf_names(group))}")
        out.update(_flatten(node, key) if isinstance(node, h5py.Group) else {key: node[()]})
    return out


def _leaf_names(group: "h5py.Group") -> list[str]:
    names: list[str] = []
    group.visititems(lambda name, obj: names.append(name) if hasattr(obj, "shape") else None)
    return names


def _read_libero(f: "h5py.File", path: Path, keys: Sequence[str] | None, ids: Sequence[str] | None) -> list[Demo]:
    import h5py

    data = f["data"]
    file_attrs = {k: _attr(v) for k, v in data.attrs.items()}
    problem_info = _json_attr(file_attrs, "problem_info", path)
    env_args = _json_attr(file_attrs, "env_args", path)
    language = problem_info.get("language_instruction", "")
    if isinstance(language, list):
        language = " ".join(str(w) for w in language)
    default_env = str(file_attrs.get("env_name") or env_args.get("env_name", ""))
    data_attrs = {k: v for k, v in file_attrs.items() if k not in ("num_demos", "total")}
    wanted = None if ids is None else set(ids)
    demos = []
    for name in _demo_names(data):
        g = data[name]
        demo_id = _stored_id(g, name)
        if wanted is not None and demo_id not in wanted:
            continue
        where = f"{path}: data/{name}"
        if not isinstance(g.get("actions"), h5py.Dataset):
            raise DemoFormatError(f"{where} has no 'actions' dataset (keys: {sorted(g)})")
        if not isinstance(g.get("obs"), h5py.Group):
            raise DemoFormatError(f"{where} has no 'obs' group (keys: {sorted(g)})")
        attrs = {k: _attr(v) for k, v in g.attrs.items()}
        dones = g["dones"][()] if "dones" in g else None
        ended = bool(dones[-1]) if dones is not None and len(dones) else True
        success = attrs.get("ivlr_success", ended)  # LIBERO keeps successful demos only
        metadata = json.loads(attrs["ivlr_metadata"]) if "ivlr_metadata" in attrs else {}
        metadata["source"] = {"format": "libero", "path": str(path), "group": f"data/{name}"}
        metadata["hdf5_attrs"] = {
            "data": data_attrs,
            "demo": {k: v for k, v in attrs.items() if k != "num_samples" and k not in _DEMO_ATTR_KEYS},
        }
        extras = {}
        for key in g:
            if key not in _STANDARD_DATASETS and key != "obs":
                extras.update(_flatten(g[key], key))
        try:
            demo = Demo(
                demo_id=demo_id,
                actions=g["actions"][()],
                obs=_select(g["obs"], keys, f"{where}/obs"),
                instruction=attrs.get("ivlr_instruction", language),
                env_id=attrs.get("ivlr_env_id", default_env),
                success=bool(success),
                states=g["states"][()] if "states" in g else None,
                rewards=g["rewards"][()] if "rewards" in g else None,
                dones=dones,
                privileged=_flatten(g["privileged"]) if "privileged" in g else {},
                extras=extras,
                metadata=metadata,
            )
        except DemoFormatError as exc:
            raise DemoFormatError(f"{where}: {exc}") from exc
        if "num_samples" in attrs and int(attrs["num_samples"]) != demo.num_steps:
            raise DemoFormatError(
                f"{where}: attr num_samples={attrs['num_samples']} but actions has {demo.num_steps} rows"
            )
        demos.append(demo)
    return demos


def _maniskill_episodes(path: Path, f: "h5py.File") -> tuple[dict[str, Any], list[tuple[str, dict[str, Any]]]]:
    """The sibling JSON and its (group name, episode info) pairs, checked against the file."""
    json_path = path.with_suffix(".json")
    if not json_path.exists():
        raise FileNotFoundError(
            f"{json_path} does not exist; a ManiSkill3 trajectory file {path.name} needs its "
            "sibling .json (env_info, episodes) written by RecordEpisode"
        )
    try:
        meta = json.loads(json_path.read_text())
    except json.JSONDecodeError as exc:
        raise DemoFormatError(f"{json_path} is not valid JSON ({exc})") from exc
    episodes = meta.get("episodes") if isinstance(meta, dict) else None
    if not isinstance(episodes, list):
        raise DemoFormatError(f"{json_path} has no 'episodes' list (keys: {sorted(meta)[:10]})")
    out = []
    for i, ep in enumerate(episodes):
        if not isinstance(ep, dict) or "episode_id" not in ep:
            raise DemoFormatError(f"{json_path}: episodes[{i}] has no 'episode_id'")
        name = f"traj_{ep['episode_id']}"
        if name not in f:
            raise DemoFormatError(f"{path} has no group {name!r} listed in {json_path.name} episodes[{i}]")
        out.append((name, ep))
    return meta, out


def _read_maniskill(f: "h5py.File", path: Path, keys: Sequence[str] | None, ids: Sequence[str] | None) -> list[Demo]:
    import h5py

    meta, episodes = _maniskill_episodes(path, f)
    env_info = meta.get("env_info") or {}
    env_id = str(env_info.get("env_id", ""))
    instruction = str(meta.get("instruction") or _default_instruction(env_id, path))
    wanted = None if ids is None else set(ids)
    demos = []
    for name, ep in episodes:
        if wanted is not None and name not in wanted:
            continue
        g = f[name]
        where = f"{path}: {name}"
        if not isinstance(g.get("actions"), h5py.Dataset):
            raise DemoFormatError(
                f"{where}: 'actions' must be one dataset (got {type(g.get('actions')).__name__}); "
                "dict actions are not supported"
            )
        if "obs" not in g:
            obs = {}
        elif isinstance(g["obs"], h5py.Dataset):
            obs = {"state": g["obs"][()]} if keys is None or "state" in keys else {}
        else:
            obs = _select(g["obs"], keys, f"{where}/obs")
        extras = {k: g[k][()] for k in ("terminated", "truncated", "success", "fail") if k in g}
        success = ep.get("success", bool(extras["success"][-1]) if "success" in extras else False)
        try:
            demo = Demo(
                demo_id=name,
                actions=g["actions"][()],
                obs=obs,
                instruction=str(ep.get("instruction", instruction)),
                env_id=env_id,
                success=bool(success),
                rewards=g["rewards"][()] if "rewards" in g else None,
                privileged=_flatten(g["env_states"], "env_states") if "env_states" in g else {},
                extras=extras,
                metadata={
                    "source": {"format": "maniskill", "path": str(path), "group": name},
                    "maniskill": {
                        "episode": ep,
                        "env_info": env_info,
                        "source_type": meta.get("source_type"),
                    },
                },
            )
        except DemoFormatError as exc:
            raise DemoFormatError(f"{where}: {exc}") from exc
        demos.append(demo)
    return demos


def _default_instruction(env_id: str, path: Path) -> str:
    """The harness instruction of a ManiSkill trajectory file's task; a file whose JSON names no
    instruction and no task the harness knows gets "" with a warning naming the file — a demo
    never loses its instruction silently."""
    from ivlr_gym.envs.maniskill import INSTRUCTIONS  # numpy-only; the simulator loads only in make

    instruction = INSTRUCTIONS.get(env_id)
    if instruction is None:
        warnings.warn(
            f"{path}: no 'instruction' in its JSON and env_id {env_id or '(none recorded)'!r} is not a task the "
            f"harness knows ({', '.join(sorted(INSTRUCTIONS))}); its demos get an empty instruction",
            UserWarning,
            stacklevel=3,
        )
        return ""
    return instruction
