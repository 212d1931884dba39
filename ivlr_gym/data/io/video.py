"""MP4 camera streams through PyAV: what LeRobotDataset stores its cameras in.

Why PyAV and not imageio-ffmpeg: a LeRobot v3.0 video file holds many episodes back to back,
so a reader must seek to an episode's first timestamp and decode only its frames; PyAV gives
the frame timestamps and seeks, and decodes in-process (no pipe, no subprocess per file).

Frames are uint8 (L, H, W, 3) RGB. Timestamps are ``frame_index / fps`` from the file's start,
exactly what LeRobot's ``from_timestamp + timestamp`` lookups expect.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from ivlr_gym.errors import IVLRError


class VideoError(IVLRError, ValueError):
    """A video file that cannot be read or written as asked; the message names the file."""


@dataclass(frozen=True)
class VideoEncoding:
    """How camera streams are encoded. Defaults are LeRobot's (``RGBEncoderConfig``): AV1
    through SVT-AV1, yuv420p, a keyframe every 2 frames (cheap random access), CRF 30."""

    codec: str = "libsvtav1"
    pix_fmt: str = "yuv420p"
    gop: int = 2
    crf: int = 30
    preset: int | None = 12
    """SVT-AV1 speed preset (higher is faster); ignored by other codecs."""

    def options(self) -> dict[str, str]:
        opts = {"g": str(self.gop), "crf": str(self.crf)}
        if self.codec == "libsvtav1" and self.preset is not None:
            opts["preset"] = str(self.preset)
        return opts

    def info(self) -> dict[str, Any]:
        """The ``video.*`` entries LeRobot's info.json records for a video feature."""
        return {
            "video.codec": {"libsvtav1": "av1", "libx264": "h264"}.get(self.codec, self.codec),
            "video.pix_fmt": self.pix_fmt,
            "video.g": self.gop,
            "video.crf": self.crf,
        }


def _av():
    try:
        import av
    except ImportError as exc:  # pragma: no cover - a declared dependency of the data extra
        raise VideoError("reading or writing LeRobot videos needs PyAV: pip install 'ivlr-gym[data]'") from exc
    av.logging.set_level(av.logging.ERROR)
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole configuration per file otherwise
    return av


class VideoWriter:
    """Encode uint8 (H, W, 3) frames one at a time into ``path``; frame ``i`` gets timestamp
    ``i / fps``. Written to ``<path>.partial`` and renamed by :meth:`close`, so an interrupted
    encode never leaves a truncated file under the real name."""

    def __init__(self, path: str | Path, fps: int, encoding: VideoEncoding = VideoEncoding()) -> None:
        self.path, self.fps, self.encoding = Path(path), int(fps), encoding
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(self.path.name + ".partial")
        self._container = _av().open(str(self._tmp), "w", format="mp4")
        self._stream = None
        self.frames = 0

    def write(self, frame: np.ndarray) -> None:
        av = _av()
        frame = np.ascontiguousarray(frame)
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[-1] != 3:
            self.abort()
            raise VideoError(f"{self.path}: frames must be uint8 (H, W, 3), got {frame.shape} {frame.dtype}")
        if self._stream is None:
            stream = self._container.add_stream(self.encoding.codec, rate=self.fps, options=self.encoding.options())
            stream.width, stream.height = frame.shape[1], frame.shape[0]
            stream.pix_fmt = self.encoding.pix_fmt
            stream.codec_context.time_base = Fraction(1, self.fps)
            self._stream = stream
        vf = av.VideoFrame.from_ndarray(frame, format="rgb24")
        vf.pts, vf.time_base = self.frames, Fraction(1, self.fps)
        self._container.mux(self._stream.encode(vf))
        self.frames += 1

    def close(self) -> int:
        """Flush, close and rename into place; returns the number of frames written."""
        if self._stream is None:
            self.abort()
            raise VideoError(f"{self.path}: no frames to write")
        self._container.mux(self._stream.encode(None))
        self._container.close()
        self._tmp.replace(self.path)
        return self.frames

    def abort(self) -> None:
        self._container.close()
        self._tmp.unlink(missing_ok=True)


def write_video(
    path: str | Path, frames: Iterable[np.ndarray], fps: int, encoding: VideoEncoding = VideoEncoding()
) -> int:
    """Encode uint8 (H, W, 3) frames into ``path`` (see :class:`VideoWriter`); returns their number."""
    writer = VideoWriter(path, fps, encoding)
    try:
        for frame in frames:
            writer.write(frame)
    except BaseException:
        writer.abort()
        raise
    return writer.close()


@dataclass
class VideoReader:
    """Decode spans of frames of one file by timestamp, keeping the file open between spans.

    Consecutive spans (the episodes of a v3.0 file, read in order) continue decoding where the
    last one stopped; any other span seeks to the keyframe before it.
    """

    path: Path
    _container: Any = field(default=None, init=False, repr=False)
    _frames: Any = field(default=None, init=False, repr=False)
    _pending: Any = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        if not self.path.is_file():
            raise VideoError(f"video file {self.path} does not exist; the dataset's videos/ folder is incomplete")

    def _open(self) -> None:
        av = _av()
        try:
            self._container = av.open(str(self.path))
        except Exception as exc:  # av.error.InvalidDataError and friends
            raise VideoError(f"{self.path} cannot be opened as a video ({exc})") from exc
        stream = self._container.streams.video[0]
        stream.thread_type = "AUTO"
        self._stream = stream

    def _seek(self, seconds: float) -> None:
        if self._container is None:
            self._open()
        stream = self._stream
        self._container.seek(max(0, int(seconds / stream.time_base)), stream=stream, backward=True, any_frame=False)
        self._frames = self._container.decode(stream)
        self._pending = None

    def read(self, start: float, count: int, fps: int) -> np.ndarray:
        """``count`` frames with timestamps ``start + i / fps``, uint8 (count, H, W, 3)."""
        half = 0.5 / fps
        if self._pending is None or self._pending.time is None or abs(self._pending.time - start) > half:
            self._seek(start)
        out: list[np.ndarray | None] = [None] * count
        got = 0
        while got < count:
            frame = self._pending if self._pending is not None else next(self._frames, None)
            self._pending = None
            if frame is None:
                break
            i = int(round((frame.time - start) * fps))
            if i < 0:
                continue
            if i >= count:
                self._pending = frame  # the next span's first frame
                break
            out[i] = frame.to_ndarray(format="rgb24")
            got += 1
        else:
            self._pending = next(self._frames, None)
        missing = [i for i, f in enumerate(out) if f is None]
        if missing:
            raise VideoError(
                f"{self.path}: no frame at timestamp(s) {[round(start + i / fps, 4) for i in missing[:5]]} "
                f"({len(missing)} of {count} missing); the file is shorter than its metadata says"
            )
        return np.stack(out)

    def close(self) -> None:
        if self._container is not None:
            self._container.close()
            self._container = None

    def __enter__(self) -> "VideoReader":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_video(path: str | Path, fps: int, start: float = 0.0, count: int | None = None) -> np.ndarray:
    """Frames of ``path`` from ``start`` seconds (all of them when ``count`` is None)."""
    if count is None:
        av = _av()
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            frames = [f.to_ndarray(format="rgb24") for f in container.decode(stream) if f.time >= start - 0.5 / fps]
        return np.stack(frames)
    with VideoReader(Path(path)) as reader:
        return reader.read(start, count, fps)
