"""A VLM stage annotator (paper Appendix A): one clip per UVD segment → one raw JSON answer.

:class:`VLMCaptioner` sends an image-text-to-text model (Qwen2.5-VL / Qwen3-VL class, or any
``AutoModelForImageTextToText`` whose processor has a chat template) the task instruction,
a few ordered frames of one segment and the segment's keyframe index, and asks for one record
in the appendix schema (:data:`ivlr_gym.trace.RECORD_FIELDS`). It returns the raw answers:
:func:`ivlr_gym.data.annotate.filters.apply_filters` parses them and logs what it rejects, so a
malformed answer costs one stage, never the build.

Why these choices:

* weights come from a local folder only (``local_files_only=True``): builds are
  reproducible and never reach a hub in the middle of a run;
* greedy decoding (``do_sample=False``, one beam, fixed seed) so the same demo gives the same
  annotation twice;
* a few evenly spaced frames per segment, the keyframe (segment's last frame) always last:
  long clips would otherwise cost thousands of image tokens per stage.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from ivlr_gym.data.annotate.captioners import PrivilegedStateCaptioner
from ivlr_gym.errors import MissingModelError, SetupError
from ivlr_gym.trace import RECORD_FIELDS

if TYPE_CHECKING:
    from ivlr_gym.data.io.demo import Demo

EXAMPLE_MODEL = "Qwen/Qwen2.5-VL-7B-Instruct"
"""The checkpoint the download hint names (any chat image-text-to-text model works)."""

DTYPES = ("auto", "float32", "bfloat16", "float16")
WEIGHT_FILES = (
    "model.safetensors", "model.safetensors.index.json", "pytorch_model.bin", "pytorch_model.bin.index.json",
)  # fmt: skip


@dataclass
class VLMCaptionerConfig:
    """Settings of :class:`VLMCaptioner`."""

    model_path: str | os.PathLike
    """Local folder holding the model and its processor (``save_pretrained`` layout)."""
    max_new_tokens: int = 160
    """Answer length cap; one appendix record is ~60–100 tokens."""
    frames_per_segment: int = 4
    """Frames sent per segment, evenly spaced, the keyframe (last frame) always included."""
    image_size: int = 256
    """Longest side (pixels) of every frame sent; 0 sends frames at their recorded size."""
    dtype: str = "auto"
    """One of :data:`DTYPES`; "auto": bfloat16 on CUDA, float32 on CPU."""
    device: str = "auto"
    """torch device; "auto": cuda if available, else cpu."""
    seed: int = 0
    """Seeded before each generation (greedy decoding needs none; kept for exotic heads)."""
    list_scene_objects: bool = True
    """Name the scene's objects in the prompt when they are known (helps consistent names)."""

    def __post_init__(self) -> None:
        if self.max_new_tokens < 1:
            raise ValueError(f"VLMCaptionerConfig.max_new_tokens must be >= 1, got {self.max_new_tokens}")
        if self.frames_per_segment < 1:
            raise ValueError(
                f"VLMCaptionerConfig.frames_per_segment must be >= 1 (the keyframe), got {self.frames_per_segment}"
            )
        if self.image_size < 0:
            raise ValueError(f"VLMCaptionerConfig.image_size must be >= 0 (0: as recorded), got {self.image_size}")
        if self.dtype not in DTYPES:
            raise ValueError(f"VLMCaptionerConfig.dtype must be one of {DTYPES}, got {self.dtype!r}")


# ---- prompt -------------------------------------------------------------------------------
def sample_frames(first: int, last: int, n: int) -> list[int]:
    """Up to ``n`` evenly spaced frame indices of ``first..last`` (inclusive), ending on ``last``."""
    first, last = int(first), int(last)
    if last < first:
        raise ValueError(f"empty segment ({first}, {last})")
    if n <= 1:
        return [last]
    picks = np.linspace(first, last, min(n, last - first + 1)).round().astype(int)
    return sorted({int(i) for i in picks} | {last})


def build_prompt(
    instruction: str,
    stage_id: int,
    keyframe_index: int,
    frame_indices: Sequence[int],
    num_stages: int | None = None,
    scene_objects: Sequence[str] | None = None,
) -> str:
    """The annotation request for one segment (the frames go before it in the message)."""
    frames = ", ".join(str(int(i)) for i in frame_indices)
    stage = f"stage {stage_id}" + (f" of {num_stages} (counted from 0)" if num_stages else "")
    lines = [
        "You are a robotics video annotator.",
        f'Task instruction given to the robot: "{instruction}"',
        f"The images are one segmented clip of the demonstration: {stage}, shown as "
        f"frames {frames} in time order. The last image, frame {keyframe_index}, is the "
        "keyframe: the first stable frame after the stage's interaction is complete.",
    ]
    if scene_objects:
        lines.append("Objects in the scene: " + ", ".join(scene_objects) + ".")
    lines += [
        "Describe only this stage:",
        '- "caption": one concise imperative sentence for the state the stage reaches, e.g. '
        '"grasp the mug by its handle" or "place the object inside the target container". '
        "It may mention the gripper, but must name the task object or the spatial relation.",
        '- "objects": the task objects this stage involves, named as in the instruction. '
        "List only objects you can see in the frames; do not guess unseen ones.",
        '- "gripper_action": the gripper-object interaction that completes the stage, e.g. '
        '"close" (grasp), "open" (release), "hold" (carry) or "none".',
        '- "spatial_relation": the relation that completes the stage, e.g. '
        '"red cube on top of green cube", or "" if there is none.',
        "Do not describe the camera, the background or the lighting.",
        f"Output ONLY one valid JSON object, without any other text, with exactly the fields "
        f"{', '.join(RECORD_FIELDS)}. Copy stage_id and keyframe_index from here:",
        json.dumps(
            {
                "stage_id": int(stage_id),
                "caption": "...",
                "objects": ["..."],
                "gripper_action": "...",
                "spatial_relation": "...",
                "keyframe_index": int(keyframe_index),
            }
        ),
    ]
    return "\n".join(lines)


def build_messages(images: Sequence[Any], frame_indices: Sequence[int], prompt: str) -> list[dict[str, Any]]:
    """One user turn: each frame labelled with its index, then the request. No system turn,
    since some chat templates (Gemma, LLaVA) do not accept one."""
    content: list[dict[str, Any]] = []
    for index, image in zip(frame_indices, images):
        content.append({"type": "text", "text": f"Frame {int(index)}:"})
        content.append({"type": "image", "image": image})
    content.append({"type": "text", "text": prompt})
    return [{"role": "user", "content": content}]


# ---- model folder -------------------------------------------------------------------------
def check_model_dir(path: str | os.PathLike) -> Path:
    """``path`` as a Path if it holds a model config and weights; else :class:`MissingModelError`."""
    folder = Path(path).expanduser()
    hint = (
        f"download a chat vision-language model on a machine with internet, e.g. "
        f"`huggingface-cli download {EXAMPLE_MODEL} --local-dir {folder}`, copy the folder here "
        f"and pass it with --vlm-path {folder}"
    )
    if not folder.is_dir():
        raise MissingModelError(f"VLM folder {folder} does not exist; {hint}")
    names = sorted(p.name for p in folder.iterdir())
    has_weights = any((folder / w).exists() for w in WEIGHT_FILES) or any(n.endswith(".safetensors") for n in names)
    if not (folder / "config.json").exists() or not has_weights:
        shown = ", ".join(names[:12]) + (" ..." if len(names) > 12 else "") or "nothing"
        raise MissingModelError(
            f"{folder} holds no model (needs config.json and *.safetensors weights; found {shown}); {hint}"
        )
    return folder


# ---- the captioner ------------------------------------------------------------------------
class VLMCaptioner:
    """Stage records from a local vision-language model; see the module docstring.

    Example (needs a model folder):
        >>> cap = VLMCaptioner("models/Qwen2.5-VL-7B-Instruct")  # doctest: +SKIP
        >>> cap.caption(demo, [(0, 19), (20, 41)], demo.frames())  # doctest: +SKIP
        ['{"stage_id": 0, "caption": "grasp the red cube", ...}', ...]
    """

    def __init__(self, config: VLMCaptionerConfig | str | os.PathLike, **overrides: Any):
        if not isinstance(config, VLMCaptionerConfig):
            config = VLMCaptionerConfig(model_path=config, **overrides)
        elif overrides:
            raise TypeError("pass either a VLMCaptionerConfig or a model path with keyword overrides")
        self.config = config
        self.model_dir = check_model_dir(config.model_path)
        self.name = f"vlm:{self.model_dir.resolve().name}"
        self.processor: Any = None
        self.model: Any = None

    # ---- loading --------------------------------------------------------------------------
    def _device_dtype(self) -> tuple[str, Any]:
        import torch

        device = self.config.device
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        dtype = self.config.dtype
        if dtype == "auto":
            dtype = "bfloat16" if device.startswith("cuda") else "float32"
        return device, getattr(torch, dtype)

    def load(self) -> "VLMCaptioner":
        """Load processor and model (done on first :meth:`caption`; call early to fail fast)."""
        if self.model is not None:
            return self
        try:
            from transformers import AutoModelForImageTextToText, AutoProcessor
        except ImportError as exc:  # pragma: no cover - transformers is a dependency here
            raise SetupError(f"VLMCaptioner needs transformers ({exc}); pip install transformers") from exc
        device, dtype = self._device_dtype()
        where = str(self.model_dir)
        try:
            processor = AutoProcessor.from_pretrained(where, local_files_only=True)
        except ImportError as exc:
            raise SetupError(
                f"the processor of {where} needs a package that is missing: {str(exc).strip().splitlines()[0]} "
                "(Qwen-VL processors need torchvision: pip install torchvision matching your torch)"
            ) from exc
        except (OSError, ValueError) as exc:
            raise MissingModelError(f"{where} has no loadable processor ({exc}); copy the full model folder") from exc
        if not getattr(processor, "chat_template", None):
            raise SetupError(
                f"the processor of {where} has no chat template; use an instruction-tuned (chat) checkpoint"
            )
        try:
            model = AutoModelForImageTextToText.from_pretrained(where, dtype=dtype, local_files_only=True)
        except ValueError as exc:
            raise SetupError(
                f"{where} is not an image-text-to-text model ({exc}); VLMCaptioner needs one such as {EXAMPLE_MODEL}"
            ) from exc
        self.processor, self.model = processor, model.to(device).eval()
        return self

    # ---- Captioner protocol ---------------------------------------------------------------
    def scene_objects(self, demo: "Demo") -> list[str] | None:
        """``demo.metadata["scene_objects"]``, else the privileged actors' names, else None."""
        listed = demo.metadata.get("scene_objects")
        if isinstance(listed, (list, tuple)) and listed and all(isinstance(o, str) for o in listed):
            return list(listed)
        names = PrivilegedStateCaptioner().scene_objects(demo)
        return names or None

    def caption(self, demo: "Demo", segments: Sequence[tuple[int, int]], frames: np.ndarray | None = None) -> list[str]:
        """One raw answer per segment, in order (parsed and filtered by the caller)."""
        frames = demo.frames() if frames is None else frames
        if len(frames) == 0:
            raise ValueError(f"demo {demo.demo_id!r} has no frames to caption")
        objects = self.scene_objects(demo) if self.config.list_scene_objects else None
        answers = []
        for stage_id, (first, last) in enumerate(segments):
            last = min(int(last), len(frames) - 1)
            first = min(max(int(first), 0), last)
            indices = sample_frames(first, last, self.config.frames_per_segment)
            prompt = build_prompt(demo.instruction, stage_id, last, indices, len(segments), objects)
            answers.append(self.generate([frames[i] for i in indices], indices, prompt))
        return answers

    # ---- generation -----------------------------------------------------------------------
    def _image(self, frame: np.ndarray) -> Any:
        from PIL import Image

        image = Image.fromarray(np.ascontiguousarray(frame, dtype=np.uint8))
        size = self.config.image_size
        if size and max(image.size) != size:
            scale = size / max(image.size)
            image = image.resize(
                (max(1, round(image.width * scale)), max(1, round(image.height * scale))), Image.BILINEAR
            )
        return image

    def generate(self, frames: Sequence[np.ndarray], frame_indices: Sequence[int], prompt: str) -> str:
        """Greedy answer of the model to ``prompt`` after ``frames``; only the new text."""
        import torch

        self.load()
        messages = build_messages([self._image(f) for f in frames], frame_indices, prompt)
        inputs = self.processor.apply_chat_template(
            messages, add_generation_prompt=True, tokenize=True, return_dict=True, return_tensors="pt"
        )
        inputs = inputs.to(self.model.device)
        if "pixel_values" in inputs:
            inputs["pixel_values"] = inputs["pixel_values"].to(self.model.dtype)
        tokenizer = getattr(self.processor, "tokenizer", self.processor)
        gen = self.model.generation_config
        pad = gen.pad_token_id if gen.pad_token_id is not None else tokenizer.pad_token_id
        if pad is None:
            pad = tokenizer.eos_token_id
        cuda = [self.model.device] if self.model.device.type == "cuda" else []
        with torch.random.fork_rng(devices=cuda), torch.inference_mode():
            torch.manual_seed(self.config.seed)
            out = self.model.generate(
                **inputs,
                max_new_tokens=self.config.max_new_tokens,
                do_sample=False,
                num_beams=1,
                pad_token_id=pad,
            )
        new_tokens = out[0, inputs["input_ids"].shape[1] :]
        return str(tokenizer.decode(new_tokens, skip_special_tokens=True)).strip()


def make_vlm_captioner(model_path: str | None = None, **config: Any) -> VLMCaptioner:
    """``make_captioner("vlm", ...)``'s factory: a model folder is required (no hub download)."""
    if not model_path:
        raise ValueError(
            "captioner 'vlm' needs a local model folder: make_captioner('vlm', model_path=DIR), "
            "make_captioner('vlm:DIR') or `ivlr-gym traces build FILE --captioner vlm --vlm-path DIR`"
        )
    return VLMCaptioner(model_path, **config)
