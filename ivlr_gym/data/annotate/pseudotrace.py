"""Pseudo-traces (paper §3.4, Appendix A): demos → UVD stages → captions → filters → traces.jsonl.

For every demo of an HDF5 file:

1. camera-view normalisation of its third-person frames (:data:`VIEW_TRANSFORMS`; e.g. the
   180° rotation LIBERO's agentview needs), recorded as metadata;
2. UVD boundaries on those frames (:func:`ivlr_gym.data.annotate.uvd.segment_frames`); the keyframe of
   each stage is its segment's last frame;
3. one record per segment from the captioner (default: privileged state);
4. :func:`ivlr_gym.data.annotate.filters.apply_filters` against the scene's objects and the instruction;
5. one JSON line in ``traces.jsonl`` beside the HDF5.

Why JSON lines and keyframe *indices* rather than images: the frames are already in the HDF5;
storing indices keeps the annotation file small, diffable and re-linkable to the demo, and
:func:`load_traces` cuts the keyframes out again (after the same view transform).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from ivlr_gym.data.annotate.captioners import Captioner, make_captioner
from ivlr_gym.data.annotate.embedders import Embedder
from ivlr_gym.data.annotate.filters import FilterConfig, apply_filters
from ivlr_gym.data.annotate.uvd import UVDConfig, segment_frames, segments
from ivlr_gym.data.io.demo import Demo, read_demos
from ivlr_gym.errors import TraceFormatError
from ivlr_gym.images import VIEW_TRANSFORMS as IMAGE_VIEW_TRANSFORMS
from ivlr_gym.images import view_transform
from ivlr_gym.trace import Trace
from ivlr_gym.writer_lock import writer_lock

TRACES_FILE = "traces.jsonl"

DEFAULT_MIN_INTERVAL = 12
"""UVD minimum stage length (frames) used here. UVD's own 18 was tuned on longer videos; the
ManiSkill expert demos are ~90–130 frames at 20 Hz with a ~18–25-frame lift stage, and at 18
UVD merges the grasp into the lift in some demos (boundary 61 dropped for one 79 frames on)."""

VIEW_TRANSFORMS = tuple(IMAGE_VIEW_TRANSFORMS)
"""Camera-view normalisations applied before segmentation and captioning (:mod:`ivlr_gym.images`)."""


def normalize_view(frames: np.ndarray, transform: str) -> np.ndarray:
    """Apply a :data:`VIEW_TRANSFORMS` entry to uint8 (L, H, W, 3) frames."""
    return view_transform(frames, transform)


def default_traces_path(h5_path: str | Path) -> Path:
    """``traces.jsonl`` beside the HDF5 file, or inside a LeRobotDataset folder (which LeRobot
    ignores: it reads only meta/, data/ and videos/)."""
    path = Path(h5_path)
    return path / TRACES_FILE if path.is_dir() else path.with_name(TRACES_FILE)


@dataclass
class TraceBuildReport:
    """What :func:`build_traces` did."""

    out_path: str
    demos: int = 0
    stages_raw: int = 0
    stages_kept: int = 0
    rejections: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0

    def summary(self) -> str:
        rej = ", ".join(f"{k}={v}" for k, v in sorted(self.rejections.items())) or "none"
        return (
            f"{self.demos} demos, kept {self.stages_kept}/{self.stages_raw} stages "
            f"(rejected: {rej}) in {self.seconds:.1f} s → {self.out_path}"
        )


def trace_line(
    demo: Demo,
    captioner: Captioner,
    embedder: Embedder | None = None,
    uvd: UVDConfig | None = None,
    camera: str | None = None,
    view_transform: str = "none",
    filter_config: FilterConfig | None = None,
) -> dict[str, Any]:
    """The ``traces.jsonl`` entry (a dict) for one demo."""
    uvd = uvd or UVDConfig(min_interval=DEFAULT_MIN_INTERVAL)
    frames = normalize_view(demo.frames(camera), view_transform)
    boundaries = segment_frames(frames, embedder, uvd)
    segs = segments(boundaries)
    raw = captioner.caption(demo, segs, frames)
    kept, report = apply_filters(raw, captioner.scene_objects(demo), demo.instruction, filter_config)
    camera_key = camera or next((k for k in demo.obs if demo.obs[k] is demo.frames()), None)
    return {
        "demo_id": demo.demo_id,
        "env_id": demo.env_id,
        "instruction": demo.instruction,
        "annotator": captioner.name,
        "stages": kept,
        "boundaries": [int(b) for b in boundaries],
        "keyframe_indices": [r["keyframe_index"] for r in kept],
        "raw": [r if isinstance(r, dict) else str(r) for r in raw],
        "filter": {
            "summary": report.summary(),
            "total": report.total,
            "kept": report.kept,
            "counts": {k: v for k, v in report.counts.items() if v},
            "rejected": [{"stage_id": s, "reason": r} for s, r in report.rejected],
            "details": list(report.details),
        },
        "preprocessing": {
            "camera": camera_key,
            "view_transform": view_transform,
            "frame_shape": list(frames.shape[1:]),
        },
        "uvd": {**asdict(uvd), "embedder": type(embedder).__name__ if embedder else "PooledColorEmbedder"},
    }


def build_traces(
    h5_path: str | Path,
    out_jsonl: str | Path | None = None,
    embedder: Embedder | None = None,
    captioner: Captioner | str | None = None,
    min_interval: int | None = None,
    uvd: UVDConfig | None = None,
    camera: str | None = None,
    view_transform: str = "none",
    ids: Sequence[str] | None = None,
    max_stages: int | None = None,
    filter_config: FilterConfig | None = None,
    vlm_path: str | Path | None = None,
    lerobot_mapping: Any = None,
) -> TraceBuildReport:
    """Annotate every demo of ``h5_path`` (an HDF5 file or a LeRobotDataset folder) and write
    ``traces.jsonl`` (overwritten).

    Args:
        out_jsonl: default ``traces.jsonl`` beside the HDF5.
        embedder: UVD embedder (default the weight-free :class:`PooledColorEmbedder`).
        captioner: a :class:`Captioner`, a name of :data:`ivlr_gym.data.annotate.captioners.CAPTIONERS`
            (``"vlm:DIR"`` names the model folder too), or None (privileged state; the VLM when
            ``vlm_path`` is given).
        min_interval: UVD's minimum stage length in frames (default :data:`DEFAULT_MIN_INTERVAL`).
        uvd: full UVD settings (``min_interval`` overrides its field when given).
        max_stages: at most this many stages per demo (UVD's ``keypoint_num``: the boundaries are
            found from the goal backwards, so the earliest stages merge into the first), e.g. a
            model's ``max_stages`` for demos with recoveries, whose traces run longer.
        camera: obs key of the frames to segment (default the third-person camera).
        view_transform: a :data:`VIEW_TRANSFORMS` entry applied before UVD and captioning.
        vlm_path: local model folder of the ``"vlm"`` captioner
            (:class:`ivlr_gym.data.annotate.vlm_captioner.VLMCaptioner`).
        lerobot_mapping: how a LeRobotDataset's features map to cameras/state/action
            (:func:`ivlr_gym.data.read_demos`); None detects it.
    """
    if view_transform not in VIEW_TRANSFORMS:
        raise ValueError(f"unknown view transform {view_transform!r}; use one of {VIEW_TRANSFORMS}")
    t0 = time.perf_counter()
    if vlm_path is not None:
        if captioner not in (None, "vlm"):
            raise ValueError(f"vlm_path (--vlm-path) goes with captioner 'vlm', not {captioner!r}")
        cap = make_captioner("vlm", model_path=str(vlm_path))
    else:
        cap = make_captioner(captioner)
    cfg = uvd or UVDConfig(min_interval=DEFAULT_MIN_INTERVAL)
    if min_interval is not None:
        cfg = UVDConfig(**{**asdict(cfg), "min_interval": int(min_interval)})
    if max_stages is not None:
        if isinstance(max_stages, bool) or not isinstance(max_stages, int) or max_stages < 1:
            raise ValueError(f"max_stages (--max-stages) must be an integer >= 1, got {max_stages!r}")
        cfg = UVDConfig(**{**asdict(cfg), "max_boundaries": max_stages - 1})
    out = Path(out_jsonl) if out_jsonl is not None else default_traces_path(h5_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out_jsonl is None and out.is_file():  # never overwrite another demo file's traces unasked
        try:
            earlier = read_trace_lines(out)
        except TraceFormatError:
            earlier = []  # unreadable: rebuilding it is the fix its error names
        try:
            check_built_from(earlier, out, h5_path)
        except TraceFormatError as exc:
            raise TraceFormatError(f"{exc} (building them here would overwrite those)") from None
    report = TraceBuildReport(out_path=str(out))
    tmp = out.with_suffix(out.suffix + ".partial")
    with writer_lock(out, "traces build", folder=False), tmp.open("w") as f:
        for demo in read_demos(h5_path, ids=ids, lerobot_mapping=lerobot_mapping):
            line = trace_line(demo, cap, embedder, cfg, camera, view_transform, filter_config)
            line["source"] = str(Path(h5_path).name)
            f.write(json.dumps(line) + "\n")
            report.demos += 1
            report.stages_raw += line["filter"]["total"]
            report.stages_kept += line["filter"]["kept"]
            for reason, n in line["filter"]["counts"].items():
                report.rejections[reason] = report.rejections.get(reason, 0) + n
        tmp.replace(out)
    report.seconds = time.perf_counter() - t0
    return report


def read_trace_lines(jsonl: str | Path) -> list[dict[str, Any]]:
    """The parsed lines of a ``traces.jsonl``."""
    path = Path(jsonl)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist; build it with `ivlr-gym traces build FILE.hdf5`")
    lines: list[dict[str, Any]] = []
    seen: dict[str, int] = {}
    for n, text in enumerate(path.read_text().splitlines(), 1):
        if not text.strip():
            continue
        try:
            line = json.loads(text)
        except json.JSONDecodeError as exc:
            raise TraceFormatError(f"{path}:{n} is not JSON ({exc}); rebuild the file") from exc
        if not isinstance(line, dict):
            raise TraceFormatError(f"{path}:{n} is not a trace record (a JSON object), got {type(line).__name__}")
        for key, kind in (("demo_id", str), ("stages", list)):
            if not isinstance(line.get(key), kind):
                raise TraceFormatError(
                    f"{path}:{n}: field {key!r} is missing or not a {kind.__name__} (got {line.get(key)!r}); "
                    "rebuild the file with `ivlr-gym traces build`"
                )
        for i, stage in enumerate(line["stages"]):
            if not isinstance(stage, dict) or "keyframe_index" not in stage:
                raise TraceFormatError(f"{path}:{n}: stages[{i}] has no 'keyframe_index' (got {stage!r})")
        if line["demo_id"] in seen:
            raise TraceFormatError(
                f"{path}:{n}: demo {line['demo_id']!r} already has a trace (line {seen[line['demo_id']]}); a traces "
                "file holds one per demo: rebuild it with `ivlr-gym traces build`"
            )
        seen[line["demo_id"]] = n
        lines.append(line)
    return lines


def check_built_from(lines: Sequence[dict[str, Any]], jsonl: str | Path, h5_path: str | Path) -> None:
    """Refuse traces found beside ``h5_path`` that :func:`build_traces` made from another demo
    file (their ``source``): two demo files in one folder share the default ``traces.jsonl``."""
    name = Path(h5_path).name
    other = sorted({str(line["source"]) for line in lines if line.get("source") not in (None, name)})
    if other:
        raise TraceFormatError(
            f"{jsonl} holds the traces of {other[0]}, not of {name}: build {name}'s with "
            f"`ivlr-gym traces build {h5_path} --out OTHER.jsonl` and give that file (data.traces / --traces)"
        )


def load_traces(
    jsonl: str | Path, h5_path: str | Path, ids: Sequence[str] | None = None, lerobot_mapping: Any = None
) -> list[tuple[Demo, Trace]]:
    """(Demo, Trace) pairs; each stage's keyframe is cut from the demo's (normalised) frames."""
    lines = read_trace_lines(jsonl)
    if Path(jsonl) == default_traces_path(h5_path):  # found beside the demos: they must be theirs
        check_built_from(lines, jsonl, h5_path)
    if ids is not None:
        wanted = set(ids)
        available = [line["demo_id"] for line in lines]
        lines = [line for line in lines if line["demo_id"] in wanted]
        missing = wanted - {line["demo_id"] for line in lines}
        if missing:
            raise TraceFormatError(
                f"{jsonl} has no trace for demo(s) {sorted(missing)}; {describe_ids(available, missing)}"
            )
    ids = [line["demo_id"] for line in lines]
    demos = {d.demo_id: d for d in read_demos(h5_path, ids=ids, lerobot_mapping=lerobot_mapping)}
    return [(demos[line["demo_id"]], trace_from_line(line, demos[line["demo_id"]], where=str(jsonl))) for line in lines]


def describe_ids(available: Sequence[str], missing: Iterable[str] = (), show: int = 12) -> str:
    """``"did you mean 'task0_init0'? its 70 demo ids: task0_init0, task0_init1, … task6_init9"``
    — what a miss reports, so the ids there are can be read off the error."""
    import difflib

    close = sorted({m for name in missing for m in difflib.get_close_matches(name, available, n=1, cutoff=0.5)})
    hint = f"did you mean {', '.join(map(repr, close))}? " if close else ""
    if not available:
        return hint + "it holds no traces"
    shown = list(available[:show])
    tail = f", … {available[-1]}" if len(available) > show else ""
    return f"{hint}its {len(available)} demo ids: {', '.join(shown)}{tail}"


def trace_from_line(line: dict[str, Any], demo: Demo, where: str = "trace line") -> Trace:
    """The :class:`Trace` of one ``traces.jsonl`` entry: each stage's keyframe cut from the
    demo's frames after the line's view transform (what training reads, and what an
    oracle-trace evaluation hands the policy)."""
    pre = line.get("preprocessing", {})
    frames = normalize_view(demo.frames(pre.get("camera")), pre.get("view_transform", "none"))
    keyframes = []
    for rec in line["stages"]:
        k = rec["keyframe_index"]
        if k is not None and not 0 <= k < len(frames):
            raise TraceFormatError(
                f"{where}: demo {demo.demo_id!r} stage {rec['stage_id']} keyframe_index {k} is "
                f"outside its {len(frames)} frames; the traces were built from another file"
            )
        keyframes.append(None if k is None else np.array(frames[k]))
    return Trace.from_records(
        line["stages"],
        keyframes=keyframes,
        instruction=line.get("instruction", demo.instruction),
        metadata={
            "demo_id": demo.demo_id,
            "annotator": line.get("annotator"),
            "filter": line.get("filter", {}).get("summary"),
            "preprocessing": pre,
        },
    )
