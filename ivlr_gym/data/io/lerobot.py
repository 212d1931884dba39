"""LeRobotDataset folders (v2.0/v2.1 and v3.0) ↔ :class:`~ivlr_gym.data.io.demo.Demo`.

Why: most LIBERO training data in use is a LeRobotDataset (``lerobot/libero``,
``HuggingFaceVLA/libero``, ``physical-intelligence/libero``), and LeRobot users train their
policies from that format. The ``lerobot`` package cannot read them here (it pins an older
torch), so this module reads the published layouts with pyarrow and PyAV:

* v2.x — ``meta/info.json``, ``meta/episodes.jsonl``, ``meta/tasks.jsonl``, one parquet file
  and one mp4 per camera per episode (paths from ``info.json``'s templates);
* v3.0 — ``meta/info.json``, ``meta/tasks.parquet``, ``meta/episodes/chunk-*/file-*.parquet``
  (each episode's data file, row range and per-camera video file and time span), chunked data
  and video files holding many episodes each.

Cameras are ``video`` features (mp4) or ``image`` features (PNG bytes inside the parquet).

**Mapping.** A :class:`LeRobotMapping` says which features are which camera, where the 8-D
harness state (end-effector xyz + axis-angle, two finger positions) and the 7-D action are,
how frames are oriented and which gripper sign the actions use; the known public LIBERO
conversions are in :data:`KNOWN_MAPPINGS` and detected from their feature names. Folders
written by :func:`write_lerobot` carry ``meta/ivlr_demos.jsonl``, which restores the original
demos exactly (ids, env, every observation key, the final observation).

**Conventions.** Frames keep their stored orientation and the demo records it as
``metadata["image_convention"]`` (``openvla`` = rotated 180° from MuJoCo's raw rows: what
LeRobot's own LIBERO processor undoes at evaluation); training converts them to the env's.
Actions are converted to the harness's sign (−1 opens, +1 closes) when read.
"""

from __future__ import annotations

import hashlib
import io
import json
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from ivlr_gym.contract import ACTION_DIM
from ivlr_gym.data.io.demo_record import Demo, DemoFormatError, _json_default
from ivlr_gym.data.io.video import VideoEncoding, VideoReader, VideoWriter

INFO_PATH = "meta/info.json"
IVLR_PATH = "meta/ivlr_demos.jsonl"
"""ivlr-gym's per-episode record (demo id, env, success, metadata, original keys and lengths)."""
V3_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V3_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
V3_EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DEFAULT_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
GRIPPER_CONVENTIONS = ("close_positive", "open_positive", "open_one")
"""Action gripper signs: ``close_positive`` −1 open / +1 close (LIBERO, the harness);
``open_positive`` +1 open / −1 close (ManiSkill's raw controller); ``open_one`` 1 open / 0 close
(OpenVLA's training transform)."""
STATE_NAMES = ["x", "y", "z", "axis_angle1", "axis_angle2", "axis_angle3", "gripper_left", "gripper_right"]
ACTION_NAMES = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]


class LeRobotFormatError(DemoFormatError):
    """A LeRobotDataset folder that cannot be read as demos; the message names the file/feature."""


@dataclass(frozen=True)
class LeRobotMapping:
    """Which LeRobot features are the harness's cameras, state and action, and their conventions."""

    cameras: dict[str, str]
    """LeRobot feature → Demo camera key (``agentview_rgb`` third person, ``eye_in_hand_rgb`` wrist);
    features not in the dataset are skipped, but at least one must be there."""
    action: str = "action"
    state: str | None = "observation.state"
    state_layout: dict[str, tuple[int, int]] = field(
        default_factory=lambda: {"ee_states": (0, 6), "gripper_states": (6, 8)}
    )
    """Demo obs key → [start, stop) slice of the state feature."""
    image_convention: str = "openvla"
    gripper: str = "close_positive"
    extra_obs: dict[str, str] = field(default_factory=dict)
    """More LeRobot features → Demo obs keys (e.g. joint positions)."""

    def __post_init__(self) -> None:
        from ivlr_gym.images import IMAGE_CONVENTIONS

        if self.image_convention not in IMAGE_CONVENTIONS:
            raise ValueError(f"image_convention={self.image_convention!r}; choose one of {IMAGE_CONVENTIONS}")
        if self.gripper not in GRIPPER_CONVENTIONS:
            raise ValueError(f"gripper={self.gripper!r}; choose one of {GRIPPER_CONVENTIONS}")
        if not self.cameras:
            raise ValueError("a LeRobotMapping needs at least one camera feature")

    @classmethod
    def from_dict(cls, spec: dict[str, Any]) -> "LeRobotMapping":
        """From JSON/YAML (``state_layout`` slices as 2-lists); unknown keys are an error."""
        known = {f for f in cls.__dataclass_fields__}
        unknown = sorted(set(spec) - known)
        if unknown:
            raise ValueError(f"unknown LeRobot mapping key(s) {unknown}; known: {sorted(known)}")
        spec = dict(spec)
        if "state_layout" in spec:
            spec["state_layout"] = {k: tuple(v) for k, v in spec["state_layout"].items()}
        return cls(**spec)


KNOWN_MAPPINGS: dict[str, LeRobotMapping] = {
    # lerobot/libero (mp4) and HuggingFaceVLA/libero (PNG): LeRobot's LIBERO conversions, v3.0.
    # LeRobot's LiberoProcessorStep flips env frames 180° and builds the state as eef pos +
    # axis-angle + gripper qpos to match them; actions are LIBERO's (−1 open, +1 close).
    "lerobot-libero": LeRobotMapping(
        cameras={
            "observation.images.image": "agentview_rgb",
            "observation.images.image2": "eye_in_hand_rgb",
            "observation.images.wrist_image": "eye_in_hand_rgb",
        },
    ),
    # physical-intelligence/libero: openpi's conversion of OpenVLA's modified_libero_rlds
    # (frames rotated 180° by OpenVLA's regeneration script), PNG images, v2.0.
    "openpi-libero": LeRobotMapping(
        cameras={"image": "agentview_rgb", "wrist_image": "eye_in_hand_rgb"},
        action="actions",
        state="state",
    ),
}


# ---- reading the metadata -------------------------------------------------------------------
def is_lerobot_dataset(path: str | Path) -> bool:
    """True for a folder with ``meta/info.json`` (the mark of a LeRobotDataset)."""
    return (Path(path) / INFO_PATH).is_file()


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise
    except json.JSONDecodeError as exc:
        raise LeRobotFormatError(f"{path} is not valid JSON ({exc})") from exc


def _read_jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        raise LeRobotFormatError(f"{path} does not exist; a v2.x LeRobotDataset lists its episodes and tasks there")
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise LeRobotFormatError(f"{path}:{n} is not valid JSON ({exc})") from exc
    return out


def _pq():
    try:
        import pyarrow.parquet as pq
    except ImportError as exc:  # pragma: no cover - a declared dependency of the data extra
        raise LeRobotFormatError("reading LeRobot datasets needs pyarrow: pip install 'ivlr-gym[data]'") from exc
    return _CheckedParquet(pq)


class _CheckedParquet:
    """``pyarrow.parquet`` whose readers name the file when it is truncated or not parquet
    (pyarrow's own error names neither the file nor what to do)."""

    def __init__(self, pq: Any) -> None:
        self._pq = pq

    def __getattr__(self, name: str) -> Any:
        return getattr(self._pq, name)

    def read_table(self, path: Any, *args: Any, **kwargs: Any) -> Any:
        return self._read("read_table", path, *args, **kwargs)

    def read_schema(self, path: Any, *args: Any, **kwargs: Any) -> Any:
        return self._read("read_schema", path, *args, **kwargs)

    def _read(self, fn: str, path: Any, *args: Any, **kwargs: Any) -> Any:
        try:
            return getattr(self._pq, fn)(path, *args, **kwargs)
        except FileNotFoundError:
            raise
        except (OSError, ValueError) as exc:  # ArrowInvalid is a ValueError, ArrowIOError an OSError
            raise LeRobotFormatError(
                f"{path} is not a readable parquet file ({exc}); the dataset is truncated or damaged: "
                "re-download or re-convert it"
            ) from exc


@dataclass
class _Episode:
    index: int
    length: int
    tasks: list[str]
    data_file: Path
    videos: dict[str, tuple[Path, float]]
    """camera feature → (mp4 file, timestamp of the episode's first frame in it)."""
    row_range: tuple[int, int] | None = None
    """Global ``index`` range [from, to) of the episode's rows (v3.0)."""


@dataclass
class LeRobotInfo:
    """A dataset folder's ``meta/info.json`` and episode table, read once."""

    root: Path
    info: dict[str, Any]
    episodes: list[_Episode]
    tasks: dict[int, str]
    ivlr: list[dict] | None
    """``meta/ivlr_demos.jsonl`` when ivlr-gym wrote the folder."""

    @property
    def version(self) -> str:
        return str(self.info.get("codebase_version", ""))

    @property
    def fps(self) -> int:
        return int(self.info["fps"])

    @property
    def features(self) -> dict[str, dict]:
        return self.info["features"]

    def describe_features(self) -> str:
        return ", ".join(
            f"{k} {f.get('dtype')} {list(f.get('shape', []))}"
            for k, f in self.features.items()
            if k not in DEFAULT_FEATURES
        )

    def demo_id(self, i: int) -> str:
        return self.ivlr[i]["demo_id"] if self.ivlr is not None else f"episode_{self.episodes[i].index:06d}"


def read_info(root: str | Path) -> LeRobotInfo:
    """Read the metadata of a LeRobotDataset folder (v2.0, v2.1 or v3.0).

    Raises:
        FileNotFoundError: no ``meta/info.json`` (the message says what a LeRobotDataset holds).
        LeRobotFormatError: an unsupported version or a malformed metadata file.
    """
    root = Path(root)
    info_path = root / INFO_PATH
    if not info_path.is_file():
        raise FileNotFoundError(
            f"{info_path} does not exist: {root} is not a LeRobotDataset folder (meta/info.json, "
            "meta/episodes…, data/, videos/); give an HDF5 demo file or a LeRobotDataset root"
        )
    info = _read_json(info_path)
    for key in ("codebase_version", "fps", "features"):
        if key not in info:
            raise LeRobotFormatError(f"{info_path} has no {key!r} (keys: {sorted(info)})")
    version = str(info["codebase_version"])
    if version.startswith("v2."):
        episodes, tasks = _episodes_v2(root, info)
    elif version.startswith("v3."):
        episodes, tasks = _episodes_v3(root, info)
    else:
        raise LeRobotFormatError(f"{info_path}: codebase_version {version!r}; ivlr-gym reads v2.0, v2.1 and v3.0")
    ivlr = None
    if (root / IVLR_PATH).is_file():
        ivlr = _read_jsonl(root / IVLR_PATH)
        if len(ivlr) != len(episodes):
            raise LeRobotFormatError(f"{root / IVLR_PATH} has {len(ivlr)} lines for {len(episodes)} episodes")
    return LeRobotInfo(root, info, episodes, tasks, ivlr)


def _video_keys(info: dict) -> list[str]:
    return [k for k, f in info["features"].items() if f.get("dtype") == "video"]


def _episodes_v2(root: Path, info: dict) -> tuple[list[_Episode], dict[int, str]]:
    tasks = {int(t["task_index"]): str(t["task"]) for t in _read_jsonl(root / "meta/tasks.jsonl")}
    chunks = int(info.get("chunks_size", 1000))
    data_tpl = info.get("data_path", "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet")
    video_tpl = info.get("video_path")
    episodes = []
    for rec in sorted(_read_jsonl(root / "meta/episodes.jsonl"), key=lambda r: int(r["episode_index"])):
        i = int(rec["episode_index"])
        fmt = {"episode_chunk": i // chunks, "episode_index": i}
        videos = {k: (root / video_tpl.format(video_key=k, **fmt), 0.0) for k in _video_keys(info)} if video_tpl else {}
        episodes.append(
            _Episode(
                i, int(rec["length"]), [str(t) for t in rec.get("tasks", [])], root / data_tpl.format(**fmt), videos
            )
        )
    return episodes, tasks


def _episodes_v3(root: Path, info: dict) -> tuple[list[_Episode], dict[int, str]]:
    pq = _pq()
    tasks_path = root / "meta/tasks.parquet"
    if not tasks_path.is_file():
        raise LeRobotFormatError(f"{tasks_path} does not exist; a v3.0 LeRobotDataset keeps its task strings there")
    pt = pq.read_table(tasks_path)
    table = pt.to_pydict()
    # the task strings are the pandas index: a column "task", or "__index_level_0__" when
    # LeRobot's pandas wrote the index unnamed (its reader names it "task" afterwards)
    pandas_meta = json.loads((pt.schema.metadata or {}).get(b"pandas", b"{}"))
    index_cols = [c for c in pandas_meta.get("index_columns", []) if isinstance(c, str)]
    text = "task" if "task" in table else next((c for c in index_cols if c in table), None)
    if "task_index" not in table or text is None:
        raise LeRobotFormatError(
            f"{tasks_path} needs a task_index column and the task strings (column or pandas index), has {sorted(table)}"
        )
    tasks = {int(i): str(t) for i, t in zip(table["task_index"], table[text])}
    files = sorted((root / "meta/episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise LeRobotFormatError(f"{root / 'meta/episodes'} holds no chunk-*/file-*.parquet episode tables")
    data_tpl = info.get("data_path", V3_DATA_PATH)
    video_tpl = info.get("video_path") or V3_VIDEO_PATH
    cams = _video_keys(info)
    wanted = [
        "episode_index",
        "length",
        "tasks",
        "data/chunk_index",
        "data/file_index",
        "dataset_from_index",
        "dataset_to_index",
    ]
    wanted += [f"videos/{k}/{c}" for k in cams for c in ("chunk_index", "file_index", "from_timestamp")]
    episodes = []
    for path in files:
        names = pq.read_schema(path).names
        missing = [c for c in wanted if c not in names]
        if missing:
            raise LeRobotFormatError(f"{path} has no column(s) {missing}; not a v3.0 episode table")
        rows = pq.read_table(path, columns=wanted).to_pylist()
        for r in rows:
            data_file = root / data_tpl.format(chunk_index=r["data/chunk_index"], file_index=r["data/file_index"])
            videos = {
                k: (
                    root
                    / video_tpl.format(
                        video_key=k, chunk_index=r[f"videos/{k}/chunk_index"], file_index=r[f"videos/{k}/file_index"]
                    ),
                    float(r[f"videos/{k}/from_timestamp"]),
                )
                for k in cams
            }
            episodes.append(
                _Episode(
                    int(r["episode_index"]),
                    int(r["length"]),
                    [str(t) for t in r["tasks"] or []],
                    data_file,
                    videos,
                    (int(r["dataset_from_index"]), int(r["dataset_to_index"])),
                )
            )
    episodes.sort(key=lambda e: e.index)
    return episodes, tasks


def lerobot_demo_ids(root: str | Path) -> list[str]:
    """Demo ids of a folder without reading any frame (``episode_000042`` unless ivlr-gym wrote it)."""
    meta = read_info(root)
    return [meta.demo_id(i) for i in range(len(meta.episodes))]


def lerobot_obs_keys(root: "str | Path | LeRobotInfo", mapping: LeRobotMapping | str | dict | None = None) -> list[str]:
    """The Demo observation keys reading this folder gives (no frame decoded)."""
    meta = root if isinstance(root, LeRobotInfo) else read_info(root)
    if meta.ivlr is not None:
        first = meta.ivlr[0] if meta.ivlr else {"obs": {}, "state": {}}
        return sorted(set(first["obs"].values()) | set(first.get("state", {})))
    m = resolve_mapping(meta, mapping)
    keys = {m.cameras[k] for k in m.cameras if k in meta.features}
    if m.state is not None:
        keys |= set(m.state_layout)
    keys |= {v for k, v in m.extra_obs.items() if k in meta.features}
    return sorted(keys)


def source_identity(root: str | Path) -> dict[str, Any]:
    """What makes a folder's contents what they are (for caches keyed on the data): the size
    and modification time of every file under meta/, data/, videos/ and images/."""
    root = Path(root)
    h = hashlib.sha256()
    n = 0
    for sub in ("meta", "data", "videos", "images"):
        for p in sorted((root / sub).rglob("*")):
            if p.is_file():
                st = p.stat()
                h.update(f"{p.relative_to(root)}:{st.st_size}:{st.st_mtime_ns};".encode())
                n += 1
    return {"path": str(root.resolve()), "files": n, "digest": h.hexdigest()[:16]}


# ---- the mapping ----------------------------------------------------------------------------
def resolve_mapping(meta: LeRobotInfo, mapping: LeRobotMapping | str | dict | None) -> LeRobotMapping:
    """The mapping to read ``meta`` with: given (object, name of a known one, or dict), else detected.

    Raises:
        LeRobotFormatError: nothing given and no known layout matches, naming the features found.
    """
    if isinstance(mapping, LeRobotMapping):
        return mapping
    if isinstance(mapping, dict):
        return LeRobotMapping.from_dict(mapping)
    if isinstance(mapping, str):
        if mapping not in KNOWN_MAPPINGS:
            raise ValueError(f"unknown LeRobot mapping {mapping!r}; known: {sorted(KNOWN_MAPPINGS)}")
        return KNOWN_MAPPINGS[mapping]
    feats = meta.features
    for name, m in KNOWN_MAPPINGS.items():
        if m.action in feats and any(c in feats for c in m.cameras) and (m.state is None or m.state in feats):
            return m
    raise LeRobotFormatError(
        f"{meta.root}: no known feature layout ({', '.join(KNOWN_MAPPINGS)}) matches its features "
        f"[{meta.describe_features()}]; pass a mapping, e.g. "
        "LeRobotMapping(cameras={'observation.images.front': 'agentview_rgb'}, action='action', "
        "state='observation.state') or data.lerobot_mapping in the training config"
    )


def _check_mapping(meta: LeRobotInfo, m: LeRobotMapping) -> None:
    feats = meta.features
    where = f"{meta.root}"
    act = feats.get(m.action)
    if act is None:
        raise LeRobotFormatError(f"{where}: no action feature {m.action!r}; features: [{meta.describe_features()}]")
    if list(act.get("shape", [])) != [ACTION_DIM]:
        raise LeRobotFormatError(
            f"{where}: action feature {m.action!r} has shape {list(act.get('shape', []))}, but the harness "
            f"acts with {ACTION_DIM}-D delta end-effector actions (Δpos 3, Δrot axis-angle 3, gripper 1); "
            f"features found: [{meta.describe_features()}]. Convert the actions (e.g. joint or absolute "
            "poses to deltas) before training on this dataset"
        )
    if not any(c in feats for c in m.cameras):
        raise LeRobotFormatError(
            f"{where}: none of the mapped cameras {sorted(m.cameras)} is a feature; "
            f"features: [{meta.describe_features()}]"
        )
    if m.state is not None:
        st = feats.get(m.state)
        if st is None:
            raise LeRobotFormatError(f"{where}: no state feature {m.state!r}; features: [{meta.describe_features()}]")
        width = int(np.prod(st.get("shape", [0])))
        stop = max(b for _, b in m.state_layout.values())
        if width < stop:
            raise LeRobotFormatError(
                f"{where}: state feature {m.state!r} has {width} dims; the mapping slices up to {stop} "
                f"({m.state_layout}); give a state_layout that fits"
            )


def convert_gripper(actions: np.ndarray, convention: str) -> np.ndarray:
    """Actions with their last column in the harness's sign (−1 opens, +1 closes)."""
    out = np.array(actions, dtype=np.float32, copy=True)
    if convention == "open_positive":
        out[:, -1] = -out[:, -1]
    elif convention == "open_one":
        out[:, -1] = 1.0 - 2.0 * out[:, -1]
    elif convention != "close_positive":
        raise ValueError(f"gripper convention {convention!r}; choose one of {GRIPPER_CONVENTIONS}")
    return out


# ---- reading episodes -----------------------------------------------------------------------
def read_lerobot(
    root: str | Path,
    keys: Sequence[str] | None = None,
    ids: Sequence[str] | None = None,
    mapping: LeRobotMapping | str | dict | None = None,
) -> list[Demo]:
    """Read episodes of a LeRobotDataset folder as demos (see the module docstring).

    Args:
        root: the dataset folder (``meta/info.json`` inside).
        keys: Demo observation keys to load (None: all); cameras not asked for are not decoded.
        ids: demo ids to load, in dataset order (None: all).
        mapping: a :class:`LeRobotMapping`, the name of a known one, or a dict; None detects it
            (ignored for folders ivlr-gym wrote, which record their own).
    """
    meta = read_info(root)
    index = {meta.demo_id(i): i for i in range(len(meta.episodes))}
    if ids is not None:
        missing = [d for d in ids if d not in index]
        if missing:
            raise LeRobotFormatError(f"{meta.root}: no episode(s) {missing[:10]}; ids there: {list(index)[:10]}…")
        order = sorted(index[d] for d in set(ids))
    else:
        order = list(range(len(meta.episodes)))
    mapping = None if meta.ivlr is not None else resolve_mapping(meta, mapping)
    if keys is not None:
        have = lerobot_obs_keys(meta, mapping)
        unknown = [k for k in keys if k not in have and not any(h.startswith(k + "/") for h in have)]
        if unknown:
            raise LeRobotFormatError(f"{meta.root} has no observation(s) {unknown}; keys there: {have}")
    reader = _Reader(meta, mapping, keys, order)
    try:
        return [reader.demo(i) for i in order]
    finally:
        reader.close()


class _Reader:
    """Reads episodes of one folder, keeping parquet tables and video files open across them."""

    def __init__(
        self, meta: LeRobotInfo, mapping: LeRobotMapping | None, keys: Sequence[str] | None, order: Sequence[int]
    ) -> None:
        self.meta, self.mapping = meta, mapping
        self.keys = None if keys is None else set(keys)
        self._wanted_episodes = [meta.episodes[i].index for i in order]
        self._tables: dict[tuple, Any] = {}
        self._videos: dict[Path, VideoReader] = {}
        if mapping is not None:
            _check_mapping(meta, mapping)

    def close(self) -> None:
        for v in self._videos.values():
            v.close()

    def _wanted(self, demo_key: str) -> bool:
        return self.keys is None or demo_key in self.keys or any(demo_key.startswith(k + "/") for k in self.keys)

    def _rows(self, ep: _Episode, columns: list[str]) -> dict[str, Any]:
        """The episode's rows of ``columns`` (a file's table is read once, for all its episodes)."""
        import pyarrow.compute as pc

        if not ep.data_file.is_file():
            raise LeRobotFormatError(f"{ep.data_file} does not exist; episode {ep.index}'s data file is missing")
        key = (ep.data_file, tuple(columns))
        table = self._tables.get(key)
        if table is None:  # only the columns and episodes asked for (row groups are pruned)
            pq = _pq()
            names = pq.read_schema(ep.data_file).names
            missing = [c for c in columns if c not in names]
            if missing:
                raise LeRobotFormatError(f"{ep.data_file} has no column(s) {missing}; columns: {names}")
            self._tables.clear()
            if "episode_index" in names:
                table = pq.read_table(
                    ep.data_file,
                    columns=list(dict.fromkeys([*columns, "episode_index"])),
                    filters=[("episode_index", "in", self._wanted_episodes)],
                )
            else:  # v2.x files hold one episode each
                table = pq.read_table(ep.data_file, columns=columns)
            self._tables[key] = table
        rows = (
            table.filter(pc.equal(table["episode_index"], ep.index)) if "episode_index" in table.column_names else table
        )
        if rows.num_rows != ep.length:
            raise LeRobotFormatError(
                f"{ep.data_file}: episode {ep.index} has {rows.num_rows} rows, its metadata says {ep.length}"
            )
        return {c: rows[c] for c in columns}

    def _frames(self, ep: _Episode, feature: str, column: Any | None) -> np.ndarray:
        ft = self.meta.features[feature]
        if ft["dtype"] == "video":
            path, start = ep.videos[feature]
            reader = self._videos.get(path)
            if reader is None:
                reader = self._videos[path] = VideoReader(path)
            return reader.read(start, ep.length, self.meta.fps)
        return _decode_images(column, self.meta.root, feature)

    def demo(self, i: int) -> Demo:
        ep = self.meta.episodes[i]
        rec = self.meta.ivlr[i] if self.meta.ivlr is not None else None
        return self._ivlr_demo(ep, rec) if rec is not None else self._mapped_demo(ep)

    def _mapped_demo(self, ep: _Episode) -> Demo:
        m, feats = self.mapping, self.meta.features
        cams: dict[str, str] = {}
        for f, k in m.cameras.items():  # several features may name one camera: the first present wins
            if f in feats and self._wanted(k) and k not in cams.values():
                cams[f] = k
        columns = [
            m.action,
            *([m.state] if m.state is not None else []),
            *(f for f in m.extra_obs if f in feats),
            *(["task_index"] if "task_index" in feats else []),
            *(f for f in cams if feats[f]["dtype"] != "video"),
        ]
        rows = self._rows(ep, list(dict.fromkeys(columns)))
        obs: dict[str, np.ndarray] = {}
        for f, k in cams.items():
            obs[k] = self._frames(ep, f, rows.get(f))
        if m.state is not None:
            state = _vector(rows[m.state])
            for key, (a, b) in m.state_layout.items():
                if self._wanted(key):
                    obs[key] = state[:, a:b]
        for f, k in m.extra_obs.items():
            if f in feats and self._wanted(k):
                obs[k] = _vector(rows[f])
        task = ep.tasks[0] if ep.tasks else ""
        if "task_index" in rows:
            first = rows["task_index"][0].as_py()
            task = self.meta.tasks.get(int(first), task)
        return Demo(
            demo_id=f"episode_{ep.index:06d}",
            actions=convert_gripper(_vector(rows[m.action]), m.gripper),
            obs=obs,
            instruction=task,
            metadata={
                "image_convention": m.image_convention,
                "fps": self.meta.fps,
                "source": self._source(ep),
                "lerobot_mapping": _mapping_dict(m),
            },
        )

    def _source(self, ep: _Episode) -> dict[str, Any]:
        """Where a demo read from this dataset came from (its ``metadata["source"]``)."""
        return {
            "format": "lerobot",
            "path": str(self.meta.root),
            "episode_index": ep.index,
            "codebase_version": self.meta.version,
        }

    def _ivlr_demo(self, ep: _Episode, rec: dict) -> Demo:
        feats = self.meta.features
        lengths, shapes, dtypes = rec["lengths"], rec.get("shapes", {}), rec.get("dtypes", {})
        obs_map = {f: k for f, k in rec["obs"].items() if self._wanted(k)}
        state = {k: v for k, v in rec.get("state", {}).items() if self._wanted(k)}
        cams = [f for f in obs_map if feats[f]["dtype"] in ("video", "image")]
        columns = [
            "action",
            *rec["privileged"],
            *rec["arrays"],
            *(f for f in obs_map if f not in cams),
            *(f for f in cams if feats[f]["dtype"] == "image"),
            *(["observation.state"] if state else []),
            *(["task_index"] if "task_index" in feats else []),
        ]
        rows = self._rows(ep, list(dict.fromkeys(columns)))

        def column(f: str) -> np.ndarray:
            arr = self._frames(ep, f, rows.get(f)) if f in cams else _vector(rows[f])
            if f in shapes:
                arr = arr.reshape(len(arr), *shapes[f])
            if f in dtypes:
                arr = arr.astype(dtypes[f], copy=False)
            return arr[: lengths.get(f, len(arr))]

        obs = {k: column(f) for f, k in obs_map.items()}
        if state:
            full = column("observation.state")
            obs.update({k: full[:, a:b] for k, (a, b) in state.items()})
        arrays = {name: column(f) for f, name in rec["arrays"].items()}
        task = (ep.tasks or [""])[0]
        if "task_index" in rows:
            task = self.meta.tasks.get(int(rows["task_index"][0].as_py()), task)
        return Demo(
            demo_id=rec["demo_id"],
            actions=column("action"),
            obs=obs,
            instruction=task,
            env_id=rec.get("env_id", ""),
            success=bool(rec.get("success", True)),
            states=arrays.get("states"),
            rewards=arrays.get("rewards"),
            dones=arrays.get("dones"),
            privileged={k: column(f) for f, k in rec["privileged"].items()},
            metadata={
                **rec.get("metadata", {}),
                "fps": self.meta.fps,
                "source": self._source(ep),
            },
        )


def _mapping_dict(m: LeRobotMapping) -> dict[str, Any]:
    d = asdict(m)
    d["state_layout"] = {k: list(v) for k, v in m.state_layout.items()}
    return d


def _vector(column: Any) -> np.ndarray:
    """A parquet column of scalars or fixed-length lists → (L, D) or (L,) float/int array."""
    import pyarrow as pa

    col = column.combine_chunks() if hasattr(column, "combine_chunks") else column
    if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
        flat = col.flatten().to_numpy(zero_copy_only=False)
        return flat.reshape(len(col), -1) if len(col) else flat.reshape(0, 0)
    return col.to_numpy(zero_copy_only=False)


def _decode_images(column: Any, root: Path, feature: str) -> np.ndarray:
    """``image`` features: structs of PNG/JPEG ``bytes`` (or a ``path`` under the root)."""
    from PIL import Image

    out = []
    for item in column.to_pylist():
        if item is None:
            raise LeRobotFormatError(f"{root}: feature {feature!r} has an empty image")
        data = item.get("bytes") if isinstance(item, dict) else item
        if data is None:
            path = item.get("path")
            if not path or not (root / path).is_file():
                raise LeRobotFormatError(
                    f"{root}: image of {feature!r} has neither bytes nor an existing path ({path!r})"
                )
            data = (root / path).read_bytes()
        with Image.open(io.BytesIO(data)) as im:
            out.append(np.asarray(im.convert("RGB")))
    return np.stack(out)


# ---- writing ------------------------------------------------------------------------------
CAMERA_FEATURES = {"agentview_rgb": "observation.images.image", "eye_in_hand_rgb": "observation.images.wrist_image"}
"""Demo camera key → the feature name LeRobot's LIBERO datasets use for it."""


def _feature_name(prefix: str, key: str) -> str:
    return f"{prefix}.{key.replace('/', '.')}"


def write_lerobot(
    root: str | Path,
    demos: Iterable[Demo],
    fps: int | None = None,
    video: bool = True,
    encoding: VideoEncoding = VideoEncoding(),
    robot_type: str | None = None,
    overwrite: bool = False,
) -> Path:
    """Write demos as a LeRobotDataset v3.0 folder that LeRobot loads unchanged.

    Each demo becomes one episode of ``L`` frames, ``L`` its number of observations: cameras as
    mp4 (``video=True``, LeRobot's AV1 defaults) or PNG inside the parquet (``video=False``,
    lossless), ``observation.state`` = ``ee_states`` + ``gripper_states`` (the 8-D LIBERO
    layout), every other observation and privileged array as its own feature, ``action``.
    A demo with a final observation (T + 1 frames, ManiSkill) gets a last row whose action holds
    the pose (zero deltas, same gripper) and ``next.done``; ``meta/ivlr_demos.jsonl`` records it
    so :func:`read_lerobot` gives back the original demo. Also writes ``meta/stats.json``
    (min/max/mean/std/count and q01…q99 per feature, images per channel in [0, 1]).

    Written into ``<root>.partial`` and renamed when complete.
    """
    root = Path(root)
    if root.exists() and not overwrite:
        raise FileExistsError(f"{root} exists; pass overwrite=True (--overwrite) or choose another folder")
    tmp = root.with_name(root.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    writer = _Writer(tmp, fps, video, encoding)
    try:
        for demo in demos:
            writer.add(demo)
        writer.finish(robot_type)
    except BaseException:
        writer.abort()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if root.exists():
        shutil.rmtree(root)
    tmp.replace(root)
    return root


class _Writer:
    """Accumulates episodes into one data file, one mp4 per camera and the metadata tables."""

    def __init__(self, root: Path, fps: int | None, video: bool, encoding: VideoEncoding) -> None:
        self.root, self.fps, self.video, self.encoding = root, fps, video, encoding
        self.features: dict[str, dict] | None = None
        self.layout: dict[str, Any] | None = None
        self.columns: dict[str, list] = {}
        self.encoders: dict[str, VideoWriter] = {}
        """Camera feature → its mp4, fed episode by episode (frames are never all in memory)."""
        self.image_shape: dict[str, tuple[int, int]] = {}
        self.image_samples: dict[str, list[np.ndarray]] = {}
        """Every 10th frame of each camera, for the dataset's image statistics."""
        self.episodes: list[dict] = []
        self.ivlr: list[dict] = []
        self.tasks: dict[str, int] = {}
        self.total = 0

    def _layout_of(self, demo: Demo) -> dict[str, Any]:
        """Feature name → where it comes from in a demo; fixed by the first demo."""
        cams = {
            k: CAMERA_FEATURES.get(k, _feature_name("observation.images", k))
            for k, v in demo.obs.items()
            if v.ndim == 4 and v.dtype == np.uint8
        }
        state = (
            all(k in demo.obs for k in ("ee_states", "gripper_states"))
            and demo.obs["ee_states"].shape[-1] + demo.obs["gripper_states"].shape[-1] == 8
        )
        obs = {
            k: _feature_name("observation", k)
            for k in demo.obs
            if k not in cams and not (state and k in ("ee_states", "gripper_states"))
        }
        priv = {k: _feature_name("privileged", k) for k in demo.privileged}
        arrays = {
            n: {"rewards": "next.reward", "dones": "next.done", "states": "observation.sim_state"}[n]
            for n in ("states", "rewards", "dones")
            if getattr(demo, n) is not None
        }
        return {"cameras": cams, "state": state, "obs": obs, "privileged": priv, "arrays": arrays}

    def add(self, demo: Demo) -> None:
        if self.layout is None:
            self.layout = self._layout_of(demo)
            if self.fps is None:
                self.fps = int(demo.metadata.get("fps") or 20)  # ManiSkill and LIBERO control at 20 Hz
        lay = self.layout
        if self._layout_of(demo) != lay:
            raise LeRobotFormatError(
                f"demo {demo.demo_id!r} has other observation keys than the first demo ({sorted(demo.obs)}); "
                "one LeRobotDataset holds demos of one layout"
            )
        t = demo.num_steps
        length = len(next(iter(demo.obs.values()))) if demo.obs else t
        final = length == t + 1
        actions = demo.actions
        if final:  # a last row for the final observation: hold the pose, keep the gripper
            hold = np.zeros((1, actions.shape[1]), np.float32)
            hold[0, -1] = actions[-1, -1] if t else -1.0
            actions = np.concatenate([actions, hold])
        lengths = {"action": t}
        row: dict[str, np.ndarray] = {"action": actions}
        shapes: dict[str, list[int]] = {}
        dtypes: dict[str, str] = {}

        def put(feature: str, arr: np.ndarray) -> None:
            arr = np.asarray(arr)
            lengths[feature] = len(arr)
            dtypes[feature] = arr.dtype.str
            if len(arr) < length:  # per-step arrays of T rows: repeat the last for the final row
                arr = np.concatenate([arr, arr[-1:].repeat(length - len(arr), 0)])
            if arr.ndim > 2:
                shapes[feature] = list(arr.shape[1:])
                arr = arr.reshape(len(arr), -1)
            row[feature] = arr

        if lay["state"]:
            put(
                "observation.state",
                np.concatenate([demo.obs["ee_states"], demo.obs["gripper_states"]], -1).astype(np.float32),
            )
        for k, f in lay["obs"].items():
            put(f, demo.obs[k])
        for k, f in lay["privileged"].items():
            put(f, demo.privileged[k])
        for n, f in lay["arrays"].items():
            put(f, getattr(demo, n))
            if n == "dones":
                row[f] = row[f].astype(bool)  # LeRobot's next.done is bool; the original dtype is recorded
        if "next.done" not in row:
            done = np.zeros(length, bool)
            done[-1] = True
            row["next.done"] = done
        task = self.tasks.setdefault(demo.instruction, len(self.tasks))
        idx = len(self.episodes)
        row.update(
            {
                "timestamp": (np.arange(length) / self.fps).astype(np.float32),
                "frame_index": np.arange(length, dtype=np.int64),
                "episode_index": np.full(length, idx, np.int64),
                "index": np.arange(self.total, self.total + length, dtype=np.int64),
                "task_index": np.full(length, task, np.int64),
            }
        )
        ep = {
            "episode_index": idx,
            "tasks": [demo.instruction],
            "length": length,
            "data/chunk_index": 0,
            "data/file_index": 0,
            "dataset_from_index": self.total,
            "dataset_to_index": self.total + length,
        }
        ep.update(_flat_stats(row))
        for k, f in lay["cameras"].items():
            frames = demo.obs[k]
            self.image_shape[f] = frames.shape[1:3]
            self.image_samples.setdefault(f, []).append(frames[::10])
            ep.update({f"stats/{f}/{name}": np.asarray(v).tolist() for name, v in _image_stats(frames).items()})
            if self.video:
                if f not in self.encoders:
                    self.encoders[f] = VideoWriter(
                        self.root / V3_VIDEO_PATH.format(video_key=f, chunk_index=0, file_index=0),
                        self.fps,
                        self.encoding,
                    )
                start = self.encoders[f].frames
                for frame in frames:
                    self.encoders[f].write(frame)
                ep.update(
                    {
                        f"videos/{f}/chunk_index": 0,
                        f"videos/{f}/file_index": 0,
                        f"videos/{f}/from_timestamp": start / self.fps,
                        f"videos/{f}/to_timestamp": (start + length) / self.fps,
                    }
                )
            else:
                row[f] = np.array([_png(im) for im in frames], dtype=object)
            lengths[f] = len(frames)
        for key, arr in row.items():
            self.columns.setdefault(key, []).append(arr)
        self.episodes.append(ep)
        meta = {k: v for k, v in demo.metadata.items() if k not in ("source", "hdf5_attrs", "fps")}
        meta.setdefault("image_convention", _convention_of(demo))
        obs = {f: k for k, f in lay["cameras"].items()} | {f: k for k, f in lay["obs"].items()}
        split = demo.obs["ee_states"].shape[-1] if lay["state"] else 0
        self.ivlr.append(
            {
                "demo_id": demo.demo_id,
                "env_id": demo.env_id,
                "success": demo.success,
                "obs": obs,
                "state": {"ee_states": [0, split], "gripper_states": [split, 8]} if lay["state"] else {},
                "privileged": {f: k for k, f in lay["privileged"].items()},
                "arrays": {f: n for n, f in lay["arrays"].items()},
                "lengths": lengths,
                "shapes": shapes,
                "dtypes": dtypes,
                "metadata": json.loads(json.dumps(meta, default=_json_default)),
            }
        )
        self.total += length

    def finish(self, robot_type: str | None) -> None:
        import pyarrow as pa

        pq = _pq()
        if not self.episodes:
            raise LeRobotFormatError("no demos to write")
        self.features = self._features()
        data = {k: np.concatenate(v) for k, v in self.columns.items()}
        schema_fields, arrays = [], []
        for name, ft in self.features.items():
            if ft["dtype"] == "video":
                continue
            arr = data[name]
            if ft["dtype"] == "image":
                col = pa.array(
                    [{"bytes": b, "path": None} for b in arr],
                    type=pa.struct([("bytes", pa.binary()), ("path", pa.string())]),
                )
            elif tuple(ft["shape"]) == (1,):
                col = pa.array(arr.reshape(-1).astype(ft["dtype"]))
            else:
                flat = pa.array(arr.reshape(-1).astype(ft["dtype"]))
                col = pa.FixedSizeListArray.from_arrays(flat, int(ft["shape"][0]))
            schema_fields.append(pa.field(name, col.type))
            arrays.append(col)
        hf = {"info": {"features": {n: _hf_feature(ft) for n, ft in self.features.items() if ft["dtype"] != "video"}}}
        schema = pa.schema(schema_fields, metadata={"huggingface": json.dumps(hf)})
        path = self.root / V3_DATA_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        table = pa.Table.from_arrays(arrays, schema=schema)
        with pq.ParquetWriter(path, schema, compression="snappy") as out:  # a row group per episode, like LeRobot
            for ep in self.episodes:
                out.write_table(table.slice(ep["dataset_from_index"], ep["length"]))
        for encoder in self.encoders.values():
            encoder.close()
        self._write_meta(robot_type, data)

    def abort(self) -> None:
        for encoder in self.encoders.values():
            encoder.abort()

    def _features(self) -> dict[str, dict]:
        lay, feats = self.layout, {}
        first = {k: v[0] for k, v in self.columns.items()}
        for k, f in lay["cameras"].items():
            h, w = self.image_shape[f]
            feats[f] = {
                "dtype": "video" if self.video else "image",
                "shape": [int(h), int(w), 3],
                "names": ["height", "width", "channels"],
            }
            if self.video:
                feats[f]["info"] = {
                    "video.height": int(h),
                    "video.width": int(w),
                    "video.channels": 3,
                    "video.fps": float(self.fps),
                    **self.encoding.info(),
                    "video.is_depth_map": False,
                    "has_audio": False,
                }
        for name, arr in first.items():
            if name in DEFAULT_FEATURES or name in feats:
                continue
            dtype = (
                "bool"
                if arr.dtype == np.bool_
                else (
                    "int64"
                    if np.issubdtype(arr.dtype, np.integer)
                    else ("float64" if arr.dtype == np.float64 else "float32")
                )
            )
            width = 1 if arr.ndim == 1 else int(arr.shape[1])
            names = STATE_NAMES if name == "observation.state" else ACTION_NAMES if name == "action" else None
            feats[name] = {"dtype": dtype, "shape": [width], "names": names}
        feats.update(
            {
                "timestamp": {"dtype": "float32", "shape": [1], "names": None},
                "frame_index": {"dtype": "int64", "shape": [1], "names": None},
                "episode_index": {"dtype": "int64", "shape": [1], "names": None},
                "index": {"dtype": "int64", "shape": [1], "names": None},
                "task_index": {"dtype": "int64", "shape": [1], "names": None},
            }
        )
        return feats

    def _write_meta(self, robot_type: str | None, data: dict[str, np.ndarray]) -> None:
        import pyarrow as pa

        pq = _pq()
        meta = self.root / "meta"
        meta.mkdir(parents=True, exist_ok=True)
        info = {
            "codebase_version": "v3.0",
            "robot_type": robot_type,
            "total_episodes": len(self.episodes),
            "total_frames": self.total,
            "total_tasks": len(self.tasks),
            "chunks_size": 1000,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": int(self.fps),
            "splits": {"train": f"0:{len(self.episodes)}"},
            "data_path": V3_DATA_PATH,
            "video_path": V3_VIDEO_PATH if self.video else None,
            "features": self.features,
        }
        (meta / "info.json").write_text(json.dumps(info, indent=4))
        tasks = sorted(self.tasks.items(), key=lambda kv: kv[1])
        pandas_meta = {
            "index_columns": ["task"],
            "column_indexes": [],
            "columns": [
                {
                    "name": "task_index",
                    "field_name": "task_index",
                    "pandas_type": "int64",
                    "numpy_type": "int64",
                    "metadata": None,
                },
                {
                    "name": "task",
                    "field_name": "task",
                    "pandas_type": "unicode",
                    "numpy_type": "object",
                    "metadata": None,
                },
            ],
            "creator": {"library": "pyarrow", "version": pa.__version__},
            "pandas_version": "2.2.3",
        }
        table = pa.table(
            {
                "task_index": pa.array([i for _, i in tasks], pa.int64()),
                "task": pa.array([t for t, _ in tasks], pa.string()),
            }
        )
        pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}), meta / "tasks.parquet")
        episodes = pa.Table.from_pylist(self.episodes)
        path = self.root / V3_EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(episodes, path)
        stats = {
            name: _stats(data[name])
            for name, ft in self.features.items()
            if ft["dtype"] not in ("video", "image") and name in data
        }
        for k, f in self.layout["cameras"].items():
            stats[f] = _image_stats(np.concatenate(self.image_samples[f]))
        (meta / "stats.json").write_text(json.dumps(_jsonable(stats), indent=4))
        (meta / "ivlr_demos.jsonl").write_text("".join(json.dumps(r) + "\n" for r in self.ivlr))


def _convention_of(demo: Demo) -> str:
    from ivlr_gym.images import image_convention_of

    return image_convention_of(demo)


def _hf_feature(ft: dict) -> dict:
    """The ``datasets`` feature spec LeRobot derives from a LeRobot feature (parquet metadata)."""
    if ft["dtype"] == "image":
        return {"_type": "Image"}
    value = {"dtype": ft["dtype"], "_type": "Value"}
    if tuple(ft["shape"]) == (1,):
        return value
    return {"feature": value, "length": int(ft["shape"][0]), "_type": "Sequence"}


def _png(image: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    return buf.getvalue()


QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)


def _stats(arr: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's per-feature statistics over frames (axis 0)."""
    x = np.asarray(arr, dtype=np.float64)
    x = x.reshape(len(x), -1)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    for q in QUANTILES:
        out[f"q{int(q * 100):02d}"] = np.quantile(x, q, axis=0)
    return out


def _image_stats(frames: np.ndarray, max_frames: int = 1000) -> dict[str, np.ndarray]:
    """Per-channel statistics of frames in [0, 1], shaped (3, 1, 1) like LeRobot's."""
    step = max(1, len(frames) // max_frames)
    x = frames[::step].astype(np.float32) / 255.0
    px = x.reshape(-1, 3).astype(np.float64)
    out = {"min": px.min(0), "max": px.max(0), "mean": px.mean(0), "std": px.std(0)}
    for q in QUANTILES:
        out[f"q{int(q * 100):02d}"] = np.quantile(px, q, axis=0)
    out = {k: v.reshape(3, 1, 1) for k, v in out.items()}
    out["count"] = np.array([len(x)])
    return out


def _flat_stats(row: dict[str, np.ndarray]) -> dict[str, Any]:
    """Per-episode ``stats/<feature>/<stat>`` columns of the episode table (lists)."""
    return {f"stats/{name}/{s}": np.asarray(v).tolist() for name, arr in row.items() for s, v in _stats(arr).items()}


def _jsonable(stats: dict) -> dict:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}
