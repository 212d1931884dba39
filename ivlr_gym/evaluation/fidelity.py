"""Trace fidelity: how close a policy's own trace is to the scripted expert's (oracle) trace.

Why: a policy acting on its generated trace can only be as good as that trace; scoring the
generated trace against the pseudo-trace the expert's rollout of the *same* episode yields
(what the policy was trained to imitate) says whether captions, keyframes or the stage count
are what goes wrong.

Definitions (stages aligned by index, the oracle's stages are the reference):

* **caption token accuracy**: words are the lower-case alphanumeric runs of a caption
  (``"Push the cube."`` → ``push, the, cube``). For oracle stage i with words o_1..o_n and
  the generated stage i with words g_1..g_m, position j counts as right when j <= m and
  g_j == o_j. Accuracy = right positions / all oracle words, over every oracle stage; a
  generated trace that lacks stage i gets all of stage i's words wrong, extra generated stages
  are not counted here (the stage counts are recorded beside it). None when the oracle has no
  words.
* **keyframe error**, per oracle stage that has a keyframe in both traces (the generated one
  is resized to the oracle's size): pixel MSE and PSNR (dB, 255 peak; ``inf`` for identical
  images), mean absolute pixel error (0–255), and — where an image encoder is given (the
  policy model's codec, ``model.encode_images``) — the MSE of the two latents.

Example:
    >>> from ivlr_gym.trace import Stage, Trace
    >>> t = Trace([Stage("push the cube")])
    >>> score_trace(t, t).caption_accuracy
    1.0
    >>> score_trace(Trace([Stage("push a cube")]), t).caption_accuracy  # 2 of 3 words
    0.6666666666666666
"""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from ivlr_gym.trace import Trace, resize_image

ImageEncoder = Callable[[np.ndarray], np.ndarray]
"""uint8 (B, H, W, 3) → latents (B, ...) as a numpy array."""


def caption_words(caption: str) -> list[str]:
    """The words caption accuracy compares: lower-case alphanumeric runs."""
    return re.findall(r"[a-z0-9]+", caption.lower())


def caption_accuracy(generated: Trace, oracle: Trace) -> float | None:
    """Per-position word match over the oracle's words (see the module docstring)."""
    right = total = 0
    for i, stage in enumerate(oracle.stages):
        want = caption_words(stage.caption)
        got = caption_words(generated.stages[i].caption) if i < len(generated.stages) else []
        total += len(want)
        right += sum(1 for j, w in enumerate(want) if j < len(got) and got[j] == w)
    return right / total if total else None


def psnr(mse: float) -> float:
    """PSNR in dB of a pixel MSE on the 0–255 scale (``inf`` for 0)."""
    return math.inf if mse <= 0 else 10.0 * math.log10(255.0**2 / mse)


@dataclass
class StageError:
    """Keyframe error of one oracle stage (None where either trace has no keyframe there)."""

    stage: int
    pixel_mse: float | None = None
    psnr: float | None = None
    pixel_mae: float | None = None
    latent_mse: float | None = None


@dataclass
class TraceFidelity:
    """A generated trace scored against the oracle trace of the same episode."""

    self_stages: int
    oracle_stages: int
    caption_accuracy: float | None
    keyframes_compared: int
    keyframe_psnr: float | None
    """PSNR of the mean pixel MSE over the compared stages."""
    keyframe_pixel_mae: float | None
    keyframe_latent_mse: float | None
    """Mean over the compared stages; None without an image encoder."""
    stages: list[StageError] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def score_trace(generated: Trace, oracle: Trace, encode: ImageEncoder | None = None) -> TraceFidelity:
    """Score ``generated`` against ``oracle`` (see the module docstring for the definitions)."""
    errors: list[StageError] = []
    pairs: list[tuple[np.ndarray, np.ndarray]] = []
    for i, stage in enumerate(oracle.stages):
        err = StageError(stage=i)
        mine = generated.stages[i].keyframe if i < len(generated.stages) else None
        if stage.keyframe is not None and mine is not None:
            ref = np.asarray(stage.keyframe)
            got = resize_image(np.asarray(mine), ref.shape[:2])
            diff = got.astype(np.float64) - ref.astype(np.float64)
            err.pixel_mse = float(np.mean(diff**2))
            err.psnr = psnr(err.pixel_mse)
            err.pixel_mae = float(np.mean(np.abs(diff)))
            pairs.append((got, ref))
        errors.append(err)
    compared = [e for e in errors if e.pixel_mse is not None]
    if encode is not None and pairs:
        latents = np.asarray(encode(np.stack([p[0] for p in pairs] + [p[1] for p in pairs])), np.float64)
        n = len(pairs)
        for err, a, b in zip(compared, latents[:n], latents[n:]):
            err.latent_mse = float(np.mean((a - b) ** 2))
    return TraceFidelity(
        self_stages=len(generated),
        oracle_stages=len(oracle),
        caption_accuracy=caption_accuracy(generated, oracle),
        keyframes_compared=len(compared),
        keyframe_psnr=psnr(float(np.mean([e.pixel_mse for e in compared]))) if compared else None,
        keyframe_pixel_mae=_mean(e.pixel_mae for e in compared),
        keyframe_latent_mse=_mean(e.latent_mse for e in compared),
        stages=errors,
    )


@dataclass
class EpisodeSpecificity:
    """Whether generated keyframes depict *their* episode: the keyframe error of each episode's
    generated trace against its own episode's oracle (``own``), against the other episodes'
    oracles (``others``), and the oracles against each other (``spread``: how much the episodes'
    keyframes differ at all). ``own`` well below ``others`` means the keyframes carry the
    episode (where the target is); ``own`` ≈ ``others`` means one image would serve every
    episode as well — what a planner that learnt only the average keyframe draws."""

    episodes: int
    own_latent_mse: float | None
    others_latent_mse: float | None
    spread_latent_mse: float | None
    own_psnr: float | None
    others_psnr: float | None
    spread_psnr: float | None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def sentence(self) -> str:
        def cell(kind: str) -> str:
            mse, db = getattr(self, f"{kind}_latent_mse"), getattr(self, f"{kind}_psnr")
            return f"latent MSE {_fmt(mse, '.4f')}, {_fmt(db, '.2f')} dB"

        return (
            f"Episode specificity over {self.episodes} episodes — generated keyframes against their own "
            f"episode's oracle: {cell('own')}; against the other episodes' oracles: {cell('others')}; "
            f"the oracles against each other: {cell('spread')}."
        )


def episode_specificity(
    generated: Sequence[Trace], oracles: Sequence[Trace], encode: ImageEncoder | None = None
) -> EpisodeSpecificity:
    """:class:`EpisodeSpecificity` of N episodes' generated traces and their N oracle traces
    (same order), from :func:`score_trace` on every pair. Needs two or more episodes."""
    n = len(oracles)
    if len(generated) != n or n < 2:
        raise ValueError(f"episode_specificity needs as many generated as oracle traces, two or more: "
                         f"got {len(generated)} and {n}")  # fmt: skip

    def errors(pairs: list[tuple[Trace, Trace]]) -> tuple[float | None, float | None]:
        pixel, latent = [], []
        for mine, ref in pairs:
            f = score_trace(mine, ref, encode)
            pixel += [e.pixel_mse for e in f.stages if e.pixel_mse is not None]
            latent += [e.latent_mse for e in f.stages if e.latent_mse is not None]
        return (psnr(float(np.mean(pixel))) if pixel else None), _mean(latent)

    others = [(i, j) for i in range(n) for j in range(n) if i != j]
    own_db, own_mse = errors([(generated[i], oracles[i]) for i in range(n)])
    oth_db, oth_mse = errors([(generated[i], oracles[j]) for i, j in others])
    spr_db, spr_mse = errors([(oracles[i], oracles[j]) for i, j in others])
    return EpisodeSpecificity(n, own_mse, oth_mse, spr_mse, own_db, oth_db, spr_db)


def policy_encoder(policy: Any) -> ImageEncoder | None:
    """The policy model's codec as an :data:`ImageEncoder` (``policy.model.encode_images``),
    or None when the policy has none (latent MSE is then omitted)."""
    encode = getattr(getattr(policy, "model", None), "encode_images", None)
    if encode is None:
        return None

    def run(images: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            return encode(images).float().cpu().numpy()

    return run


def _mean(values: Iterable[float | None]) -> float | None:
    vals = [float(v) for v in values if v is not None]
    return sum(vals) / len(vals) if vals else None


SUMMARY_FIELDS = (
    ("self_stages", "Self stages", ".2f"),
    ("oracle_stages", "Oracle stages", ".2f"),
    ("caption_accuracy", "Caption acc. (%)", "pct"),
    ("keyframe_psnr", "Keyframe PSNR (dB)", ".2f"),
    ("keyframe_pixel_mae", "Keyframe MAE (/255)", ".2f"),
    ("keyframe_latent_mse", "Latent MSE", ".4f"),
)
"""Fields of a fidelity record the summary averages: key, column title, format."""


def summarize(fidelities: Sequence[dict[str, Any]]) -> dict[str, float | None]:
    """Means over episodes of each :data:`SUMMARY_FIELDS` entry (episodes lacking a value are
    left out of that mean), plus the episode count."""
    out: dict[str, float | None] = {"episodes": len(fidelities)}
    for key, _, _ in SUMMARY_FIELDS:
        out[key] = _mean(f.get(key) for f in fidelities)
    return out


def fidelity_table(rows: Sequence[tuple[str, Sequence[dict[str, Any]], float | None]]) -> str:
    """Markdown, one row per (label, fidelity dicts, expert success rate): the means of
    :func:`summarize` and how often the scripted expert solved the episodes it traced."""
    head = "| Policy | Episodes | " + " | ".join(t for _, t, _ in SUMMARY_FIELDS) + " | Expert success (%) |"
    lines = [head, "|---" * (len(SUMMARY_FIELDS) + 3) + "|"]
    for label, fids, expert in rows:
        s = summarize(fids)
        cells = [_fmt(s[k], f) for k, _, f in SUMMARY_FIELDS]
        lines.append(f"| {label} | {len(fids)} | " + " | ".join(cells) + f" | {_fmt(expert, 'pct')} |")
    return "\n".join(lines)


def _fmt(x: float | None, fmt: str) -> str:
    if x is None:
        return "–"
    if fmt == "pct":
        return f"{100 * x:.1f}"
    return "inf" if math.isinf(x) else format(x, fmt)
