"""Demonstrations and pseudo-traces (paper §3.4, Appendix A).

The pipeline, one module per step:

* :mod:`ivlr_gym.data.demo` — the in-memory :class:`Demo` and its HDF5 readers/writers
  (LIBERO/robomimic layout; ManiSkill3 trajectory files read-only);
* :mod:`ivlr_gym.data.lerobot` — LeRobotDataset folders (v2.x and v3.0 read, v3.0 written),
  with :mod:`ivlr_gym.data.video` for their mp4 cameras;
* :mod:`ivlr_gym.data.embedders` — frame embedders for UVD (a weight-free default and a
  torchvision encoder loaded from a local file);
* :mod:`ivlr_gym.data.uvd` — the Universal Visual Decomposer: stage boundaries and keyframes;
* :mod:`ivlr_gym.data.filters` — Appendix A's rejection rules for VLM stage records;
* :mod:`ivlr_gym.data.collect` — ManiSkill demos from the scripted expert, with a replay check;
* :mod:`ivlr_gym.data.collect_libero` — LIBERO demos from the privileged scripted expert
  (acting without cameras, frames rendered afterwards from stored states in worker processes);
* :mod:`ivlr_gym.data.captioners` — stage records from the simulator's privileged state;
* :mod:`ivlr_gym.data.vlm_captioner` — stage records from a local vision-language model;
* :mod:`ivlr_gym.data.pseudotrace` — demo → UVD → captions → filters → ``traces.jsonl``.

Importing this package is cheap: h5py, scipy and torch are imported inside the functions that
need them, so ``import ivlr_gym.data`` costs numpy only. Names are re-exported lazily.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Demo": "demo",
    "DemoFormatError": "demo",
    "write_demos": "demo",
    "read_demos": "demo",
    "demo_ids": "demo",
    "LeRobotMapping": "lerobot",
    "read_lerobot": "lerobot",
    "write_lerobot": "lerobot",
    "Embedder": "embedders",
    "PooledColorEmbedder": "embedders",
    "TorchvisionEmbedder": "embedders",
    "benchmark_embedder": "embedders",
    "UVDConfig": "uvd",
    "decompose": "uvd",
    "segment_frames": "uvd",
    "keyframes": "uvd",
    "smooth_curve": "uvd",
    "FilterConfig": "filters",
    "FilterReport": "filters",
    "apply_filters": "filters",
    "parse_records": "filters",
    "CollectReport": "collect",
    "collect_maniskill": "collect",
    "replay_demo": "collect",
    "replay_check": "collect",
    "collect_libero": "collect_libero",
    "record_episode": "collect_libero",
    "render_states": "collect_libero",
    "replay_libero": "collect_libero",
    "Captioner": "captioners",
    "PrivilegedStateCaptioner": "captioners",
    "make_captioner": "captioners",
    "VLMCaptioner": "vlm_captioner",
    "VLMCaptionerConfig": "vlm_captioner",
    "TraceBuildReport": "pseudotrace",
    "build_traces": "pseudotrace",
    "load_traces": "pseudotrace",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'ivlr_gym.data' has no attribute {name!r}")
    return getattr(importlib.import_module(f"ivlr_gym.data.{module}"), name)


def __dir__() -> list[str]:
    return __all__
