"""Configuration of the IVLR model: one dataclass, presets, validation with clear messages."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

VARIANTS = ("full", "text_only", "vision_only", "no_trace")
"""The paper's Table 3 rows: interleaved trace, captions only, keyframes only, no trace."""

TINY_BACKBONE: dict[str, Any] = dict(
    hidden_size=128,
    intermediate_size=256,
    num_hidden_layers=2,
    num_attention_heads=4,
    num_key_value_heads=2,
    max_position_embeddings=4096,
    rms_norm_eps=1e-6,
    rope_theta=10000.0,
)
"""Trains on two CPU cores (≈ 1 M backbone parameters)."""

SHOWO2_1P5B_BACKBONE: dict[str, Any] = dict(
    hidden_size=1536,
    intermediate_size=8960,
    num_hidden_layers=28,
    num_attention_heads=12,
    num_key_value_heads=2,
    max_position_embeddings=32768,
    rms_norm_eps=1e-6,
    rope_theta=1000000.0,
    tie_word_embeddings=False,
)
"""Qwen2.5-1.5B as Show-o2 1.5B holds it: its own ``lm_head`` (untied) and the vocabulary of
the tokenizer (Qwen2.5's 151,665 + Show-o2's 4 added tokens + IVLR's)."""

SHOWO2_VOCAB = 151669
"""Rows of Show-o2 1.5B's token embedding and LM head: Qwen2.5's tokenizer plus ``[PAD]``,
``<image>``, ``<|vid_start|>``, ``<|vid_end|>``."""


TINY_CODEC: dict[str, Any] = {
    "type": "ConvAutoencoder", "latent_channels": 4, "base_channels": 16, "num_down": 2, "norm_groups": 8,
}  # fmt: skip
"""64 px → a 4 × 16 × 16 latent (4 × 4 tokens of 64 channels at patch 4). Measured here on
StackCube frames (400 fit steps, batch 32): the 2-pixel cubes of the third-person camera
survive in reconstructions from this latent and vanish from the 8 × 8 latent of a 3-level
codec; a fit step costs 1.1 s against 3.4 s for the 32-channel 3-level codec used before."""


@dataclass(frozen=True)
class SemanticConfig:
    """The semantic image path: SigLIP-so400m's encoder minus its last layer in Show-o2 1.5B."""

    width: int = 1152
    layers: int = 26
    heads: int = 16
    intermediate: int = 4304
    positions: int = 729
    """Learned positions (a square grid; other grids interpolate them bicubically, as Show-o2 does)."""


@dataclass(frozen=True)
class SequenceHeadConfig:
    """Show-o2's flow head (its ``DiffusionHeadConfig``): a Llama-3-style transformer with q/k norm."""

    hidden: int = 2048
    layers: int = 10
    heads: int = 32
    kv_heads: int = 8
    head_dim: int = 64
    intermediate: int = 8192
    rope_theta: float = 500000.0
    frequency_dim: int = 256
    """Sinusoid width of the timestep embedding."""

    def qwen3_config(self):
        """The attention/MLP shapes as a ``Qwen3Config`` (Qwen3 attention = Show-o2's: no bias,
        RMSNorm over each head's q and k, GQA); RoPE with Llama-3.1 scaling as in Show-o2."""
        from transformers import Qwen3Config

        cfg = Qwen3Config(
            hidden_size=self.hidden,
            intermediate_size=self.intermediate,
            num_hidden_layers=self.layers,
            num_attention_heads=self.heads,
            num_key_value_heads=self.kv_heads,
            head_dim=self.head_dim,
            rms_norm_eps=1e-5,
            attention_bias=False,
            max_position_embeddings=131072,
            rope_parameters={
                "rope_type": "llama3", "rope_theta": self.rope_theta, "factor": 32.0, "high_freq_factor": 4.0,
                "low_freq_factor": 1.0, "original_max_position_embeddings": 8192,
            },
            vocab_size=1,
        )  # fmt: skip
        cfg._attn_implementation = "sdpa"
        return cfg


@dataclass
class IVLRConfig:
    variant: str = "full"
    backbone: dict[str, Any] = field(default_factory=lambda: dict(TINY_BACKBONE))
    """Qwen2Config keyword arguments (``vocab_size`` is taken from the tokenizer when absent)."""
    codec: dict[str, Any] = field(default_factory=lambda: dict(TINY_CODEC))
    """``ivlr_gym.model.codec.build_codec`` config of the image codec."""
    image_size: int = 64
    """Square resolution the codec sees (observations and keyframes are resized to it)."""
    patch_size: int = 4
    """Latent patch side: tokens per image = (image_size / downsample / patch_size)²."""
    image_encoder_width: int = 32
    """Channels of the semantic image path: two 3 × 3 convolutions and a patch-sized strided
    one over each image's latent grid, added to the linear patch projection — Show-o2's
    dual-path image embedding, scaled down (0: linear patches only). Added because with linear
    patches alone a StackCube policy fitted its teacher-forced actions yet, in closed loop on
    its own training episodes, reached 7-8 cm beside the cube."""
    max_caption_tokens: int = 24
    max_stages: int = 8
    chunk_size: int = 8
    """K: actions decoded per [ACT] query; the policy re-decodes every K steps."""
    action_dim: int = 7
    binary_action_dims: tuple[int, ...] = ()
    """Action entries that are a two-way command (the harness's gripper is entry 6: −1 opens,
    +1 closes): trained with a logistic loss on the target's sign instead of L1 and decoded to
    exactly ±1. Under L1 a release whose timing the state barely shows is regressed to a value
    between the two (StackCube: 0.8 → 0.2 within a chunk, a half-closed hand that never lets go)."""
    aux_dim: int = 0
    """Width of the auxiliary head on each [ACT] hidden state (0: none). It regresses privileged
    training targets (``DataConfig.aux_targets``: object positions relative to the hand), a loss
    that makes the query localise what the action must reach; inference never reads it. Added
    because StackCube policies on 400 demos reached 8 cm beside cube A from held-out starts."""
    state_dim: int = 8
    state_rotation: str = "rot6d"
    """How the model reads the state's axis-angle (entries 3:6 of the harness state): ``rot6d``
    (two columns of the rotation matrix — continuous; axis-angle jumps between ±axis as a
    top-down gripper's rotation angle crosses π, which it does constantly) or ``raw``."""
    observation_keys: tuple[str, ...] = ("image",)
    """Cameras of the live observation o_t, one image block each (``image``, ``wrist_image``);
    o_0 and the keyframes are always the third-person ``image``."""
    image_embedder: str = "latent_conv"
    """``latent_conv``: linear patches + the light semantic path above (tiny preset);
    ``dual_path``: Show-o2's generation patches fused with a SigLIP encoder (``semantic``)."""
    semantic: dict[str, Any] = field(default_factory=dict)
    """``SemanticConfig`` fields of the dual path (defaults: Show-o2 1.5B's)."""
    flow_head_type: str = "token"
    """``token``: a small adaLN transformer over each keyframe's tokens (``flow_hidden`` …);
    ``sequence``: Show-o2's head over the whole sequence (``sequence_head``), with its timestep
    embedding feeding the time tokens too."""
    sequence_head: dict[str, Any] = field(default_factory=dict)
    """``SequenceHeadConfig`` fields of the sequence head (defaults: Show-o2 1.5B's)."""
    keyframe_residual: bool = False
    """Whether the flow head draws each keyframe as an offset from o_0's latent (L_flow's target
    is keyframe − o_0; a sample is o_0 + the ODE's output) instead of the whole image. A
    keyframe differs from o_0 only where the arm and the objects moved, so the scene itself comes
    from the observation; drawn whole, a from-scratch PushCube planner's keyframes fit any
    episode as well as their own (``ivlr-gym traces score``'s episode specificity, issue 18)."""
    trace_read: str = "prefix"
    """How action queries read the trace. ``prefix``: the backbone's attention over the whole
    shared prefix (instruction, o_0, trace), the paper's layout; ``gated``: in the backbone they
    see only the instruction (their position ids start after it, as in a no-trace row), and a
    :class:`~ivlr_gym.model.trace_reader.GatedTraceReader` on each ``[ACT]`` hidden state
    cross-attends to the trace's last-layer states through residual branches whose output
    layers start at 0, so a model warm-started from its no-trace twin begins by acting exactly
    as it does (Flamingo's gated cross-attention). Added because with the prefix a StackCube
    policy gave the ~105 trace positions 0.7 of its ``[ACT]`` attention and fell below its
    no-trace twin (issue 18)."""
    flow_hidden: int = 128
    flow_depth: int = 2
    flow_heads: int = 4
    flow_steps: int = 8
    sampler: str = "euler"
    time_shift: float | None = None
    """Shift of the sampler's time grid (Show-o2: 3.0; None: none)."""
    train_time_shift: float | None = None
    """Shift of the training τ (logit-normal); None: ``time_shift``. Show-o2 shifts by
    exp(μ) with μ linear in the image's token count (:func:`showo2_train_shift`)."""

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"IVLRConfig.variant={self.variant!r}; choose one of {VARIANTS}")
        self.observation_keys = tuple(self.observation_keys)
        self.binary_action_dims = tuple(int(i) for i in self.binary_action_dims)
        bad = [i for i in self.binary_action_dims if not 0 <= i < self.action_dim]
        if bad or len(set(self.binary_action_dims)) != len(self.binary_action_dims):
            raise ValueError(
                f"IVLRConfig.binary_action_dims={self.binary_action_dims!r} must be distinct entries of "
                f"the {self.action_dim}-dim action (the gripper is 6)"
            )
        if not self.observation_keys or "image" not in self.observation_keys:
            raise ValueError(
                f"IVLRConfig.observation_keys={self.observation_keys!r} must include 'image' "
                "(e.g. ('image', 'wrist_image'))"
            )
        if self.state_rotation not in ("rot6d", "raw"):
            raise ValueError(f"IVLRConfig.state_rotation={self.state_rotation!r}; choose 'rot6d' or 'raw'")
        if self.state_rotation == "rot6d" and self.state_dim < 6:
            raise ValueError(f"state_rotation='rot6d' reads entries 3:6 of the state, but state_dim={self.state_dim}")
        if self.sampler not in ("euler", "heun"):
            raise ValueError(f"IVLRConfig.sampler={self.sampler!r}; choose 'euler' or 'heun'")
        if self.image_embedder not in ("latent_conv", "dual_path"):
            raise ValueError(f"IVLRConfig.image_embedder={self.image_embedder!r}; choose 'latent_conv' or 'dual_path'")
        if self.flow_head_type not in ("token", "sequence"):
            raise ValueError(f"IVLRConfig.flow_head_type={self.flow_head_type!r}; choose 'token' or 'sequence'")
        for name, cls in (("semantic", SemanticConfig), ("sequence_head", SequenceHeadConfig)):
            known = set(cls.__dataclass_fields__)
            unknown = sorted(set(getattr(self, name)) - known)
            if unknown:
                raise ValueError(f"IVLRConfig.{name} has unknown field(s) {unknown}; known: {sorted(known)}")
        if self.trace_read not in ("prefix", "gated"):
            raise ValueError(f"IVLRConfig.trace_read={self.trace_read!r}; choose 'prefix' or 'gated'")
        if self.image_encoder_width < 0:
            raise ValueError(f"IVLRConfig.image_encoder_width must be >= 0, got {self.image_encoder_width}")
        if self.aux_dim < 0:
            raise ValueError(f"IVLRConfig.aux_dim must be >= 0, got {self.aux_dim}")
        for name in ("image_size", "patch_size", "max_caption_tokens", "max_stages", "chunk_size", "flow_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"IVLRConfig.{name} must be >= 1, got {getattr(self, name)}")

    @property
    def training_time_shift(self) -> float | None:
        return self.time_shift if self.train_time_shift is None else self.train_time_shift

    @property
    def uses_captions(self) -> bool:
        return self.variant in ("full", "text_only")

    @property
    def uses_keyframes(self) -> bool:
        return self.variant in ("full", "vision_only")

    @property
    def uses_trace(self) -> bool:
        return self.variant != "no_trace"

    @property
    def gated_trace(self) -> bool:
        """Whether action queries read the trace through the gated reader (``trace_read``)."""
        return self.uses_trace and self.trace_read == "gated"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "IVLRConfig":
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown IVLRConfig field(s) {unknown}; known: {sorted(known)}")
        return cls(**data)


def showo2_train_shift(image_tokens: int) -> float:
    """Show-o2's training time shift: exp(μ), μ from 0.5 at 256 to 1.15 at 4096 sequence tokens
    (its transport's ``do_shift``), the sequence being the image's tokens plus its timestep token."""
    mu = 0.5 + (image_tokens + 1 - 256) * (1.15 - 0.5) / (4096 - 256)
    return math.exp(mu)


PRESETS: dict[str, dict[str, Any]] = {
    "tiny": {},
    "showo2-1.5b": dict(  # Show-o2 1.5B's architecture at its native 432 px (27 × 27 tokens per image)
        backbone=dict(SHOWO2_1P5B_BACKBONE),
        codec={"type": "WanVAECodec", "vae": {}},  # diffusers defaults = the Wan2.1 VAE
        image_size=432,
        patch_size=2,
        image_embedder="dual_path",
        flow_head_type="sequence",
        max_caption_tokens=48,
        flow_steps=50,
        time_shift=3.0,
        train_time_shift=showo2_train_shift(27 * 27),  # ≈ 1.79
    ),
}


def preset(name: str, **overrides: Any) -> IVLRConfig:
    """``tiny`` (CPU) or ``showo2-1.5b`` (the paper's shapes), with field overrides."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known: {sorted(PRESETS)}")
    return IVLRConfig(**{**PRESETS[name], **overrides})
