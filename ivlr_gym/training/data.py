"""Training data: demos + pseudo-traces → packed rows of cached latents.

* :func:`load_episodes` reads a LIBERO-layout HDF5 file (ours or the original LIBERO files)
  and its ``traces.jsonl``, checks that they match, and keeps what a row needs: instruction,
  actions, proprioception, captions and keyframe frame indices.
* :class:`LatentCache` runs every frame of the cameras the model reads through the frozen
  codec once and stores the latent tokens on disk (float16, memory-mapped), under a key made of
  the codec's weights, the image size, the camera, the image convention and the file — change
  any of them and a new cache is built. Frames are converted to the env's image convention
  first (:func:`convert_frames`), so training frames look like the ones the policy will see.
* :class:`RowDataset` turns episode ``i`` into one row (:mod:`ivlr_gym.model.sequence`): its
  context and ``data.queries_per_row`` action queries at stratified timesteps. Reasoning rows
  carry the clean pseudo-trace as a target (with noisy keyframe copies for L_flow); action rows
  carry the augmented trace (:mod:`ivlr_gym.training.augment`). All randomness of a row comes
  from ``(seed, epoch, i)``, so a resumed run sees exactly the rows it would have seen.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np
import torch

from ivlr_gym.data.io.demo import DemoFormatError, data_identity, demo_obs_keys, read_demos
from ivlr_gym.images import IMAGE_CONVENTIONS, ROBOSUITE_CONVENTIONS, image_convention_of  # noqa: F401
from ivlr_gym.images import convert as convert_images
from ivlr_gym.model.action_head import pad_chunk
from ivlr_gym.model.flow import shift_time
from ivlr_gym.model.sequence import PackedBatch, RowBuilder, StageInput, collate
from ivlr_gym.training import augment
from ivlr_gym.training.config import AugmentConfig, DataConfig
from ivlr_gym.training.self_keyframes import SelfKeyframeBank

if TYPE_CHECKING:
    from ivlr_gym.model.ivlr import IVLRModel

CAMERA_SOURCES = {
    "image": ("agentview_rgb", "agentview_image", "image"),
    "wrist_image": ("eye_in_hand_rgb", "robot0_eye_in_hand_image", "wrist_image"),
}
"""Harness observation key → the demo-file keys that hold that camera, in order of preference."""
STATE_SOURCES = ("ee_states", "gripper_states")
"""The harness ``state`` (8,) = end-effector xyz + axis-angle (``ee_states``) + fingers."""


class DataError(DemoFormatError):
    """Demos and traces that cannot be trained on; the message names the ids or keys."""


# ---- conventions (ivlr_gym.images; re-exported here) --------------------------------------
def convert_frames(frames: np.ndarray, source: str, target: str) -> np.ndarray:
    """Re-orient uint8 (L, H, W, 3) frames from one :data:`IMAGE_CONVENTIONS` entry to another."""
    return convert_images(frames, source, target)


def split_validation(episodes: Sequence["Episode"], per_task: int) -> tuple[list["Episode"], list["Episode"]]:
    """(training, held out): the last ``per_task`` episodes (in id order) of every instruction.

    Raises:
        DataError: a task would keep no training demo.
    """
    if per_task <= 0:
        return list(episodes), []
    by_task: dict[str, list[Episode]] = {}
    for ep in episodes:
        by_task.setdefault(ep.instruction, []).append(ep)
    held: set[str] = set()
    for instruction, eps in by_task.items():
        if len(eps) <= per_task:
            raise DataError(
                f"data.val_demos_per_task={per_task} leaves no training demo of {instruction!r} "
                f"({len(eps)} demo(s)); lower it or collect more demos"
            )
        held |= {e.demo_id for e in sorted(eps, key=lambda e: e.demo_id)[-per_task:]}
    return [e for e in episodes if e.demo_id not in held], [e for e in episodes if e.demo_id in held]


# ---- episodes ------------------------------------------------------------------------------
@dataclass
class Episode:
    """What training needs of one demo (no images: those live in the latent cache)."""

    demo_id: str
    instruction: str
    actions: np.ndarray
    """(T, A) float32."""
    states: np.ndarray
    """(L, S) float32 with L ∈ {T, T + 1}; row t is the state before action t."""
    convention: str
    env_id: str = ""
    image_size: int | None = None
    """Frame size the collector rendered at, when it recorded one."""
    low_poly_meshes: bool = False
    """Whether the frames were drawn with LIBERO's decimated visual meshes (the demo's metadata)."""
    captions: list[str] = field(default_factory=list)
    keyframes: list[int | None] = field(default_factory=list)
    """Frame index of each stage's keyframe in the third-person camera (None: none)."""
    aux: np.ndarray | None = None
    """(L, D) float32 auxiliary targets per frame (``DataConfig.aux_targets``), None without."""

    @property
    def num_frames(self) -> int:
        return len(self.states)


def load_episodes(cfg: DataConfig, need_traces: bool = True) -> list[Episode]:
    """Episodes of ``cfg.demos`` with their pseudo-traces (see the module docstring).

    Raises:
        DataError: missing state keys, traces that do not match the demos (naming the ids),
            keyframe indices outside a demo.
    """
    from ivlr_gym.data.annotate.pseudotrace import check_built_from, default_traces_path, read_trace_lines

    path = Path(cfg.demos)
    if not path.exists():
        raise FileNotFoundError(
            f"demos {path} do not exist; collect demos with `ivlr-gym collect` or give a LeRobotDataset folder"
        )
    demos = read_demos(path, keys=_state_keys(path, cfg), ids=cfg.demo_ids, lerobot_mapping=cfg.lerobot_mapping)
    if not demos:
        raise DataError(f"{path} holds no demos")
    traces: dict[str, dict] = {}
    if need_traces:
        tpath = Path(cfg.traces) if cfg.traces else default_traces_path(path)
        if not tpath.is_file():
            raise FileNotFoundError(f"{tpath} does not exist; build it with `ivlr-gym traces build {path}`")
        lines = read_trace_lines(tpath)
        if not cfg.traces:  # found beside the demos: they must be these demos' traces
            check_built_from(lines, tpath, path)
        traces = {line["demo_id"]: line for line in lines}
        ids = {d.demo_id for d in demos}
        missing = sorted(ids - set(traces))
        if missing:
            extra = sorted(set(traces) - ids)
            raise DataError(
                f"{tpath} does not match {path}: no trace for demo(s) {missing[:10]}"
                + (f" ({len(missing)} in all)" if len(missing) > 10 else "")
                + (f"; it has traces of demo(s) not in the file: {extra[:10]}" if extra else "")
                + f"; rebuild it with `ivlr-gym traces build {path}`"
            )
    episodes = []
    for demo in demos:
        states = np.concatenate([demo.obs[k] for k in STATE_SOURCES], axis=-1).astype(np.float32)
        size = demo.metadata.get("image_size")
        ep = Episode(
            demo.demo_id,
            demo.instruction,
            demo.actions,
            states,
            image_convention_of(demo),
            demo.env_id,
            int(size) if size is not None else None,
            low_poly_meshes=bool(demo.metadata.get("low_poly_meshes", False)),
            aux=aux_targets(demo, cfg) if cfg.aux_targets else None,
        )
        line = traces.get(demo.demo_id, {})
        if line.get("instruction", demo.instruction) != demo.instruction:
            raise DataError(
                f"the trace of demo {demo.demo_id!r} was made for {line['instruction']!r}, but the demo is "
                f"{demo.instruction!r}: the traces were built from another file; rebuild them with "
                f"`ivlr-gym traces build {path}`"
            )
        for rec in line.get("stages", []):
            k = rec.get("keyframe_index")
            if k is not None and not 0 <= int(k) < ep.num_frames:
                raise DataError(
                    f"trace of demo {demo.demo_id!r} stage {rec.get('stage_id')} has keyframe_index {k} outside "
                    f"its {ep.num_frames} frames; the traces were built from another file"
                )
            ep.captions.append(str(rec["caption"]))
            ep.keyframes.append(None if k is None else int(k))
        episodes.append(ep)
    return episodes


def aux_targets(demo, cfg: DataConfig) -> np.ndarray:
    """(L, D) ``cfg.aux_targets`` of one demo, each minus ``cfg.aux_origin``, side by side.

    Raises:
        DataError: a key the demo's privileged state lacks, or one of another width than the origin.
    """
    wanted = [*cfg.aux_targets, *([cfg.aux_origin] if cfg.aux_origin else [])]
    missing = [k for k in wanted if k not in demo.privileged]
    if missing:
        raise DataError(
            f"demo {demo.demo_id!r} has no privileged {missing} for data.aux_targets/aux_origin; it records "
            f"{sorted(demo.privileged)[:20]} — collect with `ivlr-gym collect` or name keys it has"
        )
    origin = np.asarray(demo.privileged[cfg.aux_origin], dtype=np.float32) if cfg.aux_origin else 0.0
    parts = []
    for key in cfg.aux_targets:
        value = np.asarray(demo.privileged[key], dtype=np.float32).reshape(len(demo.privileged[key]), -1)
        if cfg.aux_origin and value.shape != np.shape(origin):
            raise DataError(
                f"demo {demo.demo_id!r}: privileged {key!r} has shape {value.shape}, aux_origin "
                f"{cfg.aux_origin!r} {np.shape(origin)}; subtract an origin only from positions of its width"
            )
        parts.append(value - origin)
    return np.concatenate(parts, axis=-1)


def aux_stats(episodes: Sequence[Episode]) -> tuple[np.ndarray, np.ndarray]:
    """μ/σ the auxiliary targets are normalised with; σ ≥ 1 mm, so an entry that is constant in
    the data (a resting cube's height above the hand at one pose) stays near 0."""
    mean, std = normalisation_stats([e.aux for e in episodes])
    return mean, np.maximum(std, 1e-3)


def _state_keys(path: Path, cfg: DataConfig) -> list[str]:
    keys = demo_obs_keys(path, cfg.lerobot_mapping)
    missing = [k for k in STATE_SOURCES if k not in keys]
    if missing:
        raise DataError(
            f"{path}: demos have no {missing} (obs keys: {keys}); training reads the harness state from "
            "ee_states + gripper_states — use files written by `ivlr-gym collect`, the original LIBERO HDF5 "
            "files, or a LeRobotDataset whose mapping has a state_layout"
        )
    return list(STATE_SOURCES)


def camera_source(path: str | Path, obs_key: str, lerobot_mapping: str | dict | None = None) -> str:
    """The demo-file key holding harness camera ``obs_key`` (see :data:`CAMERA_SOURCES`)."""
    keys = demo_obs_keys(path, lerobot_mapping)
    for candidate in CAMERA_SOURCES.get(obs_key, (obs_key,)):
        if candidate in keys:
            return candidate
    raise DataError(f"{path}: no camera for {obs_key!r} (tried {CAMERA_SOURCES.get(obs_key)}; obs keys: {keys})")


def normalisation_stats(arrays: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension mean and std over the rows of all arrays."""
    stacked = np.concatenate([np.asarray(a, dtype=np.float64) for a in arrays])
    return stacked.mean(0).astype(np.float32), stacked.std(0).astype(np.float32)


# ---- the latent cache ----------------------------------------------------------------------
def module_digest(module: torch.nn.Module) -> str:
    """Hash of a module's parameters and buffers (what makes its outputs what they are)."""
    h = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().float().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def default_cache_dir(cfg: DataConfig) -> Path:
    return Path(cfg.cache_dir) if cfg.cache_dir else Path(str(cfg.demos) + ".ivlr-cache")


class LatentCache:
    """Latent tokens of every frame of one camera of a demo file, memory-mapped from disk."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.index = {k: tuple(v) for k, v in json.loads((folder / "index.json").read_text()).items()}
        self.tokens = np.load(folder / "latents.npy", mmap_mode="r")

    def frame(self, demo_id: str, t: int) -> np.ndarray:
        offset, length = self.index[demo_id]
        return self.tokens[offset + min(t, length - 1)]

    @classmethod
    def build(
        cls,
        model: "IVLRModel",
        cfg: DataConfig,
        episodes: Sequence[Episode],
        obs_key: str,
        progress: bool = True,
        batch: int = 256,
    ) -> "LatentCache":
        """Open the cache of this codec/size/camera/convention/file, computing it if absent.

        Written to a temporary folder and renamed when complete, so an interrupted build is
        never mistaken for a cache.
        """
        from tqdm.auto import tqdm

        path = Path(cfg.demos)
        source = camera_source(path, obs_key, cfg.lerobot_mapping)
        key = {
            "codec": model.codec.config_dict(),
            "codec_weights": module_digest(model.codec),
            "image_size": model.config.image_size,
            "patch_size": model.config.patch_size,
            "camera": source,
            "image_convention": cfg.image_convention,
            "file": data_identity(path),
            "demos": hashlib.sha256(" ".join(e.demo_id for e in episodes).encode()).hexdigest()[:16],
        }
        digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]
        folder = default_cache_dir(cfg) / f"latents-{obs_key}-{digest}"
        if (folder / "index.json").is_file():
            return cls(folder)
        tmp = folder.with_name(folder.name + ".partial")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        total = sum(e.num_frames for e in episodes)
        out = np.lib.format.open_memmap(
            tmp / "latents.npy", mode="w+", dtype=np.float16, shape=(total, model.n_img, model.token_dim)
        )
        index: dict[str, list[int]] = {}
        offset = 0
        conventions = {e.demo_id: e.convention for e in episodes}
        bar = tqdm(total=total, disable=not progress, desc=f"latents {obs_key}", unit="frame")
        for chunk in _chunks([e.demo_id for e in episodes], 8):
            for demo in read_demos(path, keys=[source], ids=chunk, lerobot_mapping=cfg.lerobot_mapping):
                frames = convert_frames(demo.obs[source], conventions[demo.demo_id], cfg.image_convention)
                for i in range(0, len(frames), batch):
                    out[offset + i : offset + i + len(frames[i : i + batch])] = (
                        model.encode_images(frames[i : i + batch]).float().cpu().numpy().astype(np.float16)
                    )
                index[demo.demo_id] = [offset, len(frames)]
                offset += len(frames)
                bar.update(len(frames))
        bar.close()
        out.flush()
        del out
        (tmp / "index.json").write_text(json.dumps(index))
        (tmp / "key.json").write_text(json.dumps(key, indent=2, default=str))
        if folder.exists():
            shutil.rmtree(folder)
        os.replace(tmp, folder)
        return cls(folder)


def _chunks(items: Sequence, n: int):
    for i in range(0, len(items), n):
        yield list(items[i : i + n])


# ---- the codec ------------------------------------------------------------------------------
def fit_codec(
    model: "IVLRModel", cfg: DataConfig, episodes: Sequence[Episode], seed: int, progress: bool = True
) -> dict:
    """Fit the small convolutional codec on frames of the demos (cached beside the latents).

    Frames are spread evenly over demos and the model's cameras, converted to the training
    convention. Returns what was done (for the run's log).
    """
    from safetensors.torch import load_file, save_file

    from ivlr_gym.model.codec import ConvAutoencoder, build_codec

    codec = model.codec
    if not isinstance(codec, ConvAutoencoder):
        return {"fitted": False, "reason": f"{type(codec).__name__} is a pretrained codec"}
    with torch.random.fork_rng(devices=[]):  # its init from the seed alone: every variant gets the same codec
        torch.manual_seed(seed)
        codec.load_state_dict(build_codec(codec.config_dict()).state_dict())
    path = Path(cfg.demos)
    key = {
        "codec": codec.config_dict(),
        "init": module_digest(codec),
        "image_size": model.config.image_size,
        "cameras": list(model.config.observation_keys),
        "convention": cfg.image_convention,
        "file": data_identity(path),
        "fit": [cfg.codec_fit_steps, cfg.codec_fit_frames, cfg.codec_fit_batch, cfg.codec_fit_lr, seed],
    }
    digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]
    cached = default_cache_dir(cfg) / f"codec-{digest}.safetensors"
    if cached.is_file():
        codec.load_state_dict(load_file(str(cached)))
        return {"fitted": True, "cached": str(cached)}
    rng = np.random.default_rng(seed)
    sources = [camera_source(path, k, cfg.lerobot_mapping) for k in model.config.observation_keys]
    per_demo = max(1, cfg.codec_fit_frames // (len(episodes) * len(sources)))
    conventions = {e.demo_id: e.convention for e in episodes}
    frames = []
    for chunk in _chunks([e.demo_id for e in episodes], 16):
        for demo in read_demos(path, keys=sources, ids=chunk, lerobot_mapping=cfg.lerobot_mapping):
            for src in sources:
                cam = demo.obs[src]
                pick = np.sort(rng.choice(len(cam), size=min(per_demo, len(cam)), replace=False))
                frames.append(convert_frames(cam[pick], conventions[demo.demo_id], cfg.image_convention))
    frames = np.concatenate(frames)
    size = model.config.image_size
    if frames.shape[1:3] != (size, size):
        from ivlr_gym.trace import resize_image

        frames = np.stack([resize_image(f, (size, size)) for f in frames])
    codec.requires_grad_(True)  # frozen inside the model, trained here
    try:
        losses = codec.fit(
            frames, steps=cfg.codec_fit_steps, batch_size=cfg.codec_fit_batch, lr=cfg.codec_fit_lr, seed=seed
        )
    finally:
        codec.requires_grad_(False)
    cached.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in codec.state_dict().items()}, str(cached))
    return {"fitted": True, "frames": len(frames), "final_loss": float(np.mean(losses[-50:])), "cached": str(cached)}


# ---- rows ----------------------------------------------------------------------------------
@dataclass
class RowPlan:
    """One row before it is built: which episode, whether its trace is a reasoning target,
    the stages as the row carries them (masked, perturbed, with flow noise) and query steps."""

    episode: int
    """Index of the episode in the dataset."""
    reasoning: bool
    stages: list[StageInput]
    steps: list[int]
    shifts: list[list[int]] | None = None
    """Per query and camera, the seed of its random latent shift (None: no shift)."""
    self_keyframes: bool = False
    """Whether the row's keyframes are the model's own samples (the self-keyframe bank)."""
    obs0_shift: int | None = None
    """The seed of o_0's random latent shift (``augment.prefix_shift``; None: not shifted)."""


class RowDataset(torch.utils.data.Dataset):
    """Rows of the episodes (see the module docstring); ``collate`` batches them.

    An epoch holds ``ceil(T / queries_per_row)`` rows of every episode of T steps, so it
    covers each action sample once in expectation, as an epoch over samples would."""

    def __init__(
        self,
        model: "IVLRModel",
        episodes: Sequence[Episode],
        latents: dict[str, LatentCache],
        cfg: DataConfig,
        aug: AugmentConfig,
        seed: int = 0,
        self_fraction: float = 0.0,
    ) -> None:
        self.episodes = list(episodes)
        self.latents = latents
        self.cfg = cfg
        self.aug = aug
        self.seed = int(seed)
        self.epoch = 0
        self.self_fraction = float(self_fraction) if model.layout.uses_keyframes else 0.0
        """Share of action rows on the bank's samples (0 for a variant that reads no keyframes)."""
        self.bank = SelfKeyframeBank()
        """The model's own keyframe samples (empty until the loop first refreshes it)."""
        mc = model.config
        self.layout = model.layout
        self.special = model.special
        self.token_dim = model.token_dim
        self.obs_keys = tuple(mc.observation_keys)
        self.chunk = mc.chunk_size
        self.time_shift = mc.training_time_shift
        self.grid, self.patch = model.grid, mc.patch_size
        self.instruction_ids = {e.instruction: model.tokens(e.instruction) for e in self.episodes}
        self.caption_ids = [[model.tokens(c) if mc.uses_captions else [] for c in e.captions] for e in self.episodes]
        missing = [k for k in ("image", *self.obs_keys) if k not in latents]
        if missing:
            raise ValueError(f"RowDataset needs latent caches of {missing}")
        self.aux_mean = self.aux_std = None
        if mc.aux_dim:
            if any(e.aux is None for e in self.episodes):
                raise ValueError("the model has an auxiliary head (aux_dim); give the episodes data.aux_targets")
            width = self.episodes[0].aux.shape[-1]
            if width != mc.aux_dim:
                raise ValueError(f"data.aux_targets are {width} wide, the model's aux_dim is {mc.aux_dim}")
            self.aux_mean, self.aux_std = aux_stats(self.episodes)
        rows = [math.ceil(len(e.actions) / cfg.queries_per_row) for e in self.episodes]
        self.episode_of = np.repeat(np.arange(len(self.episodes)), rows)

    def __len__(self) -> int:
        return len(self.episode_of)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def plan(self, index: int) -> RowPlan:
        """What row ``index`` holds this epoch: its trace as the row will carry it and the
        timesteps of its queries — drawn from ``(seed, epoch, index)`` alone."""
        rng = np.random.default_rng([self.seed, self.epoch, int(index)])
        episode = int(self.episode_of[index])
        ep = self.episodes[episode]
        lay, aug = self.layout, self.aug
        image = self.latents["image"]
        reasoning = lay.uses_trace and bool(ep.captions) and rng.random() < self.cfg.reasoning_fraction
        captions = self.caption_ids[episode]
        present = [k is not None for k in ep.keyframes]
        if not reasoning and aug.context_mask and rng.random() < aug.mask_prob:
            captions = augment.mask_tokens(captions, aug.text_mask_rate, rng, self.special.mask)
            present = augment.mask_keyframes(present, aug.keyframe_mask_rate, rng)
        sampled = None  # drawn only once the bank holds samples: the rows before are unchanged
        if not reasoning and self.self_fraction > 0 and self.bank and rng.random() < self.self_fraction:
            sampled = self.bank.draw(episode, rng)
        stages = []
        for j, (caption, k, keep) in enumerate(zip(captions, ep.keyframes, present)):
            tokens, noise = None, None
            own = sampled[j] if sampled is not None else None
            if lay.uses_keyframes and keep and own is not None:
                tokens = own  # the model's own sample: already off the clean frames
            elif lay.uses_keyframes and keep:
                tokens = image.frame(ep.demo_id, k)
                if reasoning:
                    x0 = rng.standard_normal(tokens.shape).astype(np.float32)
                    tau = float(shift_time(torch.tensor(1.0 / (1.0 + np.exp(-rng.standard_normal()))), self.time_shift))
                    noise = (x0, tau)
                elif aug.trace_noise and rng.random() < aug.trace_noise_prob:
                    tokens = augment.perturb_latents(tokens, aug.trace_noise_std, rng)
            stages.append(StageInput(caption, tokens, noise))
        steps = stratified_steps(len(ep.actions), self.cfg.queries_per_row, rng)
        shifts = None
        if aug.obs_shift:  # one seed per query camera, so a query's frames are shifted the same way in any row
            shifts = rng.integers(0, 2**31, size=(len(steps), len(self.obs_keys))).tolist()
        obs0_shift = None
        # drawn after everything else, so the rest of the row is the same with the switch off
        if aug.obs_shift and aug.prefix_shift and lay.uses_trace and not reasoning:
            obs0_shift = int(rng.integers(0, 2**31))
            stages = [
                s if s.keyframe is None else StageInput(s.caption_ids, self._shift(s.keyframe, rng), s.noise)
                for s in stages
            ]
        return RowPlan(episode, reasoning, stages, steps, shifts, sampled is not None, obs0_shift)

    def _shift(self, tokens: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return augment.shift_latent_tokens(tokens, self.grid, self.patch, self.aug.obs_shift, rng)

    def clean_keyframes(self) -> list[list[np.ndarray | None]]:
        """Each episode's clean keyframe tokens per stage (float32; None where it has none)."""
        image = self.latents["image"]
        return [
            [None if k is None else np.asarray(image.frame(ep.demo_id, k), dtype=np.float32) for k in ep.keyframes]
            for ep in self.episodes
        ]

    def row(self, plan: RowPlan, queries: Sequence[int] | None = None) -> RowBuilder:
        """The row of ``plan`` with the plan's queries (none in a reasoning row when
        ``data.reasoning_actions`` is off), or those of the given indices."""
        ep = self.episodes[plan.episode]
        image = self.latents["image"]
        row = RowBuilder(self.special, self.layout)
        obs0 = image.frame(ep.demo_id, 0) if self.layout.uses_trace else None
        if obs0 is not None and plan.obs0_shift is not None:
            obs0 = self._shift(obs0, np.random.default_rng(plan.obs0_shift))
        row.prefix(self.instruction_ids[ep.instruction], obs0, plan.stages, predict=plan.reasoning)
        if queries is None:
            queries = [] if plan.reasoning and not self.cfg.reasoning_actions else range(len(plan.steps))
        for j in queries:
            t = plan.steps[j]
            frames = [self.latents[k].frame(ep.demo_id, t) for k in self.obs_keys]
            if plan.shifts is not None:
                frames = [self._shift(f, np.random.default_rng(seed)) for f, seed in zip(frames, plan.shifts[j])]
            aux = None if self.aux_mean is None else (ep.aux[t] - self.aux_mean) / self.aux_std
            row.query(frames, ep.states[t], aux)
            target, pad = pad_chunk(ep.actions[t : t + self.chunk], self.chunk)
            row.action_target(target, np.zeros_like(pad) if self.cfg.hold_last_action else pad)
        return row

    def __getitem__(self, index: int) -> tuple[RowBuilder, str]:
        plan = self.plan(index)
        return self.row(plan), self.sample_id(plan)

    def sample_id(self, plan: RowPlan) -> str:
        return f"{self.episodes[plan.episode].demo_id}@{','.join(map(str, plan.steps))}"

    def collate(self, items: Sequence[tuple[RowBuilder, str]]) -> PackedBatch:
        return collate([r for r, _ in items], self.token_dim, [s for _, s in items])


def first_frames(model: "IVLRModel", cfg: DataConfig, episodes: Sequence[Episode]) -> np.ndarray:
    """o_0 of every episode's third-person camera in the training convention and the model's
    size: what the self-keyframe bank generates traces from, as the policy does at reset."""
    from ivlr_gym.trace import resize_image

    source = camera_source(cfg.demos, "image", cfg.lerobot_mapping)
    size = (model.config.image_size, model.config.image_size)
    ids = [e.demo_id for e in episodes]
    by_id = {}
    for chunk in _chunks(ids, 16):
        for demo in read_demos(cfg.demos, keys=[source], ids=chunk, lerobot_mapping=cfg.lerobot_mapping):
            by_id[demo.demo_id] = demo.obs[source][:1]
    frames = [convert_frames(by_id[e.demo_id], e.convention, cfg.image_convention)[0] for e in episodes]
    return np.stack([resize_image(f, size) for f in frames])


def stratified_steps(n: int, m: int, rng: np.random.Generator) -> list[int]:
    """m timesteps of [0, n): one uniform draw in each of m equal strata (repeats when n < m)."""
    edges = np.linspace(0, n, m + 1)
    lo = np.floor(edges[:-1]).astype(int)
    hi = np.maximum(lo + 1, np.floor(edges[1:]).astype(int))
    return [int(rng.integers(a, b)) for a, b in zip(lo, np.minimum(hi, n))]


class EpochSampler(torch.utils.data.Sampler[int]):
    """A permutation of the items that depends only on ``(seed, epoch)``."""

    def __init__(self, n: int, seed: int) -> None:
        self.n = n
        self.seed = int(seed)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __iter__(self):
        return iter(np.random.default_rng([self.seed, 1_000_003, self.epoch]).permutation(self.n).tolist())

    def __len__(self) -> int:
        return self.n
