"""The interleaved vision–language trace: stages of (caption, keyframe) plus the appendix record.

A :class:`Trace` moves between four forms:

* Python objects (``Trace``/``Stage``),
* the paper's appendix JSON records (``to_records`` / ``from_records``; keyframes as PNG files
  beside ``trace.json`` when saved to a folder),
* fixed-shape observation arrays (``to_obs`` / ``from_obs``) — what the trace wrapper puts in
  every observation so that vector envs and stable-baselines3 can carry it,
* a storyboard image (``storyboard``) for people to look at.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, Sequence, runtime_checkable

import gymnasium as gym
import numpy as np

from ivlr_gym.contract import CAPTION_BYTES, decode_text, encode_text
from ivlr_gym.errors import TraceFormatError

RECORD_FIELDS: dict[str, type | tuple[type, ...]] = {
    "stage_id": int,
    "caption": str,
    "objects": list,
    "gripper_action": str,
    "spatial_relation": str,
    "keyframe_index": (int, type(None)),
}
"""The appendix JSON schema: field → accepted Python type(s)."""

TEXT_KEY = "trace_text"
"""(S, 128) uint8: each stage's caption, UTF-8, zero padded."""
KEYFRAMES_KEY = "trace_keyframes"
"""(S, h, w, 3) uint8: each stage's keyframe (zeros where absent)."""
STAGE_MASK_KEY = "trace_stage_mask"
"""(S,) int8: 1 where stage i exists."""
KEYFRAME_MASK_KEY = "trace_keyframe_mask"
"""(S,) int8: 1 where stage i has a keyframe."""
OBS_KEYS = (TEXT_KEY, KEYFRAMES_KEY, STAGE_MASK_KEY, KEYFRAME_MASK_KEY)
"""Every observation key the trace adds; S = the trace wrapper's ``max_stages``."""


@dataclass
class Stage:
    """One semantic–geometric primitive: a textual subgoal and the keyframe that anchors it."""

    caption: str
    keyframe: np.ndarray | None = None
    """uint8 (H, W, 3) RGB image of the state that completes the stage; None if absent."""
    objects: list[str] = field(default_factory=list)
    gripper_action: str = ""
    spatial_relation: str = ""
    keyframe_index: int | None = None
    """Frame index of the keyframe in the demonstration it was annotated from (pseudo-traces)."""

    def __post_init__(self) -> None:
        if not isinstance(self.caption, str):
            raise TraceFormatError(f"Stage.caption must be a str, got {type(self.caption).__name__}")
        if self.keyframe is not None:
            kf = np.asarray(self.keyframe)
            if kf.ndim != 3 or kf.shape[2] != 3:
                raise TraceFormatError(f"Stage.keyframe must be (H, W, 3), got shape {kf.shape}")
            if kf.dtype != np.uint8:
                raise TraceFormatError(f"Stage.keyframe must be uint8, got {kf.dtype}")
            self.keyframe = kf
        self.objects = [str(o) for o in self.objects]

    def record(self, stage_id: int) -> dict[str, Any]:
        return {
            "stage_id": stage_id,
            "caption": self.caption,
            "objects": list(self.objects),
            "gripper_action": self.gripper_action,
            "spatial_relation": self.spatial_relation,
            "keyframe_index": self.keyframe_index,
        }


def validate_record(record: Any, where: str = "record") -> dict[str, Any]:
    """Check one appendix JSON record; raise TraceFormatError naming the bad field."""
    if not isinstance(record, dict):
        raise TraceFormatError(f"{where}: expected a JSON object, got {type(record).__name__}")
    missing = [k for k in RECORD_FIELDS if k not in record]
    if missing:
        raise TraceFormatError(f"{where}: missing field(s) {missing}; schema is {list(RECORD_FIELDS)}")
    for key, kind in RECORD_FIELDS.items():
        value = record[key]
        if isinstance(value, bool) or not isinstance(value, kind):
            raise TraceFormatError(f"{where}: field {key!r} has type {type(value).__name__}, expected {kind}")
    if not all(isinstance(o, str) for o in record["objects"]):
        raise TraceFormatError(f"{where}: 'objects' must be a list of strings")
    return record


@dataclass
class Trace:
    """A full-horizon plan: ordered stages, the instruction it was made for, free metadata."""

    stages: list[Stage]
    instruction: str = ""
    metadata: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.stages)

    def drop_stages(self, rate: float, rng: np.random.Generator) -> "Trace":
        """The trace without ``round(rate · len)`` of its stages (drawn by ``rng``), order kept:
        ``rate=1`` is the empty trace, a policy's "no plan" control at evaluation."""
        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"drop_stages rate must be in [0, 1], got {rate}")
        n = int(round(rate * len(self.stages)))
        dropped = set(rng.choice(len(self.stages), size=n, replace=False).tolist()) if n else set()
        stages = [s for i, s in enumerate(self.stages) if i not in dropped]
        return Trace(
            stages, instruction=self.instruction, metadata={**self.metadata, "dropped_stages": sorted(dropped)}
        )

    # ---- appendix JSON ------------------------------------------------------------------
    def to_records(self) -> list[dict[str, Any]]:
        return [s.record(i) for i, s in enumerate(self.stages)]

    @classmethod
    def from_records(
        cls,
        records: Sequence[dict[str, Any]],
        keyframes: Sequence[np.ndarray | None] | None = None,
        instruction: str = "",
        metadata: dict[str, Any] | None = None,
    ) -> "Trace":
        stages = []
        for i, rec in enumerate(records):
            validate_record(rec, where=f"stage {i}")
            kf = keyframes[i] if keyframes is not None else None
            stages.append(
                Stage(
                    caption=rec["caption"],
                    keyframe=kf,
                    objects=rec["objects"],
                    gripper_action=rec["gripper_action"],
                    spatial_relation=rec["spatial_relation"],
                    keyframe_index=rec["keyframe_index"],
                )
            )
        return cls(stages, instruction=instruction, metadata=dict(metadata or {}))

    def to_json(self) -> str:
        return json.dumps({"instruction": self.instruction, "metadata": self.metadata, "stages": self.to_records()})

    @classmethod
    def from_json(cls, text: str) -> "Trace":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise TraceFormatError(f"trace JSON does not parse: {exc}") from exc
        if not isinstance(data, dict) or not isinstance(data.get("stages"), list):
            raise TraceFormatError("trace JSON must be an object with a 'stages' list")
        return cls.from_records(data["stages"], instruction=data.get("instruction", ""), metadata=data.get("metadata"))

    def save(self, folder: str | os.PathLike) -> Path:
        """Write ``trace.json`` and one ``keyframe_<i>.png`` per stage that has a keyframe."""
        from PIL import Image

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        for i, stage in enumerate(self.stages):
            if stage.keyframe is not None:
                Image.fromarray(stage.keyframe).save(folder / f"keyframe_{i:02d}.png")
        (folder / "trace.json").write_text(self.to_json())
        return folder

    @classmethod
    def load(cls, folder: str | os.PathLike) -> "Trace":
        from PIL import Image

        folder = Path(folder)
        path = folder / "trace.json"
        if not path.exists():
            raise TraceFormatError(f"{path} does not exist; a saved trace folder holds trace.json")
        trace = cls.from_json(path.read_text())
        for i, stage in enumerate(trace.stages):
            png = folder / f"keyframe_{i:02d}.png"
            if png.exists():
                stage.keyframe = np.asarray(Image.open(png).convert("RGB"), dtype=np.uint8)
        return trace

    # ---- observation arrays -------------------------------------------------------------
    def to_obs(self, max_stages: int, keyframe_size: tuple[int, int]) -> dict[str, np.ndarray]:
        """Fixed-shape arrays: captions (S, 128) bytes, keyframes (S, h, w, 3), two masks.

        Stages beyond ``max_stages`` are dropped and counted in ``metadata`` by the caller's
        choice; keyframes are resized to ``keyframe_size`` (h, w).
        """
        h, w = keyframe_size
        text = np.zeros((max_stages, CAPTION_BYTES), np.uint8)
        frames = np.zeros((max_stages, h, w, 3), np.uint8)
        stage_mask = np.zeros(max_stages, np.int8)
        kf_mask = np.zeros(max_stages, np.int8)
        for i, stage in enumerate(self.stages[:max_stages]):
            text[i] = encode_text(stage.caption, CAPTION_BYTES)
            stage_mask[i] = 1
            if stage.keyframe is not None:
                frames[i] = resize_image(stage.keyframe, (h, w))
                kf_mask[i] = 1
        return {TEXT_KEY: text, KEYFRAMES_KEY: frames, STAGE_MASK_KEY: stage_mask, KEYFRAME_MASK_KEY: kf_mask}

    @classmethod
    def from_obs(cls, obs: dict[str, np.ndarray], instruction: str = "") -> "Trace":
        """Rebuild the stages a policy sees in obs (a masked keyframe becomes ``None``)."""
        missing = [k for k in OBS_KEYS if k not in obs]
        if missing:
            raise TraceFormatError(
                f"observation has no trace keys {missing}; wrap the env with "
                "wrappers.TraceWrapper or pass trace_generator= to gym.make"
            )
        stages = []
        for i in np.flatnonzero(np.asarray(obs[STAGE_MASK_KEY])):
            kf = np.array(obs[KEYFRAMES_KEY][i]) if obs[KEYFRAME_MASK_KEY][i] else None
            stages.append(Stage(caption=decode_text(obs[TEXT_KEY][i]), keyframe=kf))
        return cls(stages, instruction=instruction)

    # ---- storyboard ---------------------------------------------------------------------
    def storyboard(self, path: str | os.PathLike | None = None, tile: int = 160) -> np.ndarray:
        """One image: the keyframes left to right with their captions under them."""
        from PIL import Image, ImageDraw

        n = max(len(self.stages), 1)
        caption_h = 64
        header_h = 24 if self.instruction else 0
        board = Image.new("RGB", (n * tile, header_h + tile + caption_h), "white")
        draw = ImageDraw.Draw(board)
        if self.instruction:
            draw_words(draw, (4, 4), self.instruction[:160], "black")
        for i, stage in enumerate(self.stages):
            x = i * tile
            if stage.keyframe is not None:
                board.paste(Image.fromarray(resize_image(stage.keyframe, (tile, tile))), (x, header_h))
            else:
                draw.rectangle([x, header_h, x + tile - 1, header_h + tile - 1], fill=(200, 200, 200))
            lines = _wrap(f"{i + 1}. {stage.caption}", width=max(tile // 7, 8))[:4]
            for j, line in enumerate(lines):
                draw_words(draw, (x + 4, header_h + tile + 2 + 14 * j), line, "black")
        image = np.asarray(board, dtype=np.uint8)
        if path is not None:
            board.save(path)
        return image


def episode_storyboard(
    path: str | os.PathLike | None,
    obs0: np.ndarray | None,
    rows: Sequence[tuple[str, Trace]],
    last_frame: np.ndarray | None = None,
    outcome: bool | None = None,
    instruction: str = "",
    tile: int = 160,
) -> np.ndarray:
    """One image of an evaluation episode: o_0 on the left, each labelled trace row (the one the
    policy acted on first, e.g. the oracle trace under it) as its :meth:`Trace.storyboard`, and
    the last frame on the right with the outcome (success / fail) — so a failure can be read as
    a bad plan or a bad execution of a good one."""
    from PIL import Image, ImageDraw

    label_h, header_h = 16, 24
    # one header for the whole board: each row's storyboard is drawn without its instruction
    boards = [(label, Image.fromarray(Trace(trace.stages).storyboard(tile=tile))) for label, trace in rows]
    body_h = max(tile + 20, sum(label_h + b.height for _, b in boards))
    width = tile + max([b.width for _, b in boards] or [tile]) + tile
    board = Image.new("RGB", (width, header_h + body_h), "white")
    draw = ImageDraw.Draw(board)
    draw_words(draw, (4, 4), instruction[:200], "black")

    def frame(image: np.ndarray | None, x: int, text: str, colour: str) -> None:
        if image is not None:
            board.paste(Image.fromarray(resize_image(np.asarray(image, np.uint8), (tile, tile))), (x, header_h))
        else:
            draw.rectangle([x, header_h, x + tile - 1, header_h + tile - 1], fill=(200, 200, 200))
        draw_words(draw, (x + 4, header_h + tile + 2), text, colour)

    frame(obs0, 0, "o_0", "black")
    y = header_h
    for label, image in boards:
        draw_words(draw, (tile + 4, y + 2), label, "blue")
        board.paste(image, (tile, y + label_h))
        y += label_h + image.height
    result = {True: ("last frame: success", "green"), False: ("last frame: fail", "red")}.get(
        outcome, ("last frame", "black")
    )
    frame(last_frame, width - tile, *result)
    image = np.asarray(board, dtype=np.uint8)
    if path is not None:
        board.save(path)
    return image


@runtime_checkable
class TraceHook(Protocol):
    """What core code needs of the wrapper that caches an episode's trace
    (:class:`wrappers.trace.TraceWrapper` is one): checked by shape, never by class, so core
    does not import the wrapper layer."""

    trace_generator: Any

    @property
    def trace(self) -> Trace | None: ...

    def set_trace(self, trace: Trace) -> None: ...


def find_wrapper(env: Any, kind: type) -> Any:
    """The outermost wrapper in ``env``'s chain that is a ``kind`` (a class or a runtime
    protocol), if any."""
    while isinstance(env, gym.Wrapper):
        if isinstance(env, kind):
            return env
        env = env.env
    return None


def find_trace_hook(env: Any) -> TraceHook | None:
    """The outermost :class:`TraceHook` in ``env``'s wrapper chain, if any."""
    return find_wrapper(env, TraceHook)


def resize_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize uint8 RGB to (h, w) with bilinear filtering (no-op when already that size)."""
    h, w = size
    if image.shape[:2] == (h, w):
        return np.array(image, dtype=np.uint8)
    from PIL import Image

    return np.asarray(Image.fromarray(image).resize((w, h), Image.BILINEAR), dtype=np.uint8)


MIN_SPACE_PX = 5
"""The gap between two words on a storyboard: PIL's default font draws a space 2 px wide, which
reads as no space at all ("alphabetsoup")."""


def draw_words(draw: Any, xy: tuple[int, int], text: str, fill: str) -> None:
    """Draw ``text`` word by word, at least :data:`MIN_SPACE_PX` apart, so its spaces survive."""
    x, y = xy
    gap = max(draw.textlength(" "), MIN_SPACE_PX)
    for word in text.split():
        draw.text((x, y), word, fill=fill)
        x += draw.textlength(word) + gap


def _wrap(text: str, width: int) -> list[str]:
    words, lines, line = text.split(), [], ""
    for word in words:
        if line and len(line) + 1 + len(word) > width:
            lines.append(line)
            line = word
        else:
            line = f"{line} {word}".strip()
    if line:
        lines.append(line)
    return lines
