"""Demonstrations and pseudo-traces (paper §3.4, Appendix A).

Three concepts, one subpackage each:

* :mod:`ivlr_gym.data.io` — storage: the in-memory :class:`Demo` and its formats behind one
  registry (LIBERO/robomimic and ManiSkill3 HDF5, LeRobotDataset folders with mp4 cameras);
* :mod:`ivlr_gym.data.collect` — demos from the scripted experts (ManiSkill, LIBERO), with
  replay checks;
* :mod:`ivlr_gym.data.annotate` — pseudo-traces: UVD stage boundaries on frame embeddings,
  stage records from privileged state or a local VLM, Appendix A's filters, ``traces.jsonl``.

Importing this package is cheap: h5py, scipy and torch are imported inside the functions that
need them, so ``import ivlr_gym.data`` costs numpy only. Names are re-exported lazily.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Demo": "io.demo",
    "DemoFormatError": "io.demo",
    "write_demos": "io.demo",
    "read_demos": "io.demo",
    "demo_ids": "io.demo",
    "LeRobotMapping": "io.lerobot",
    "read_lerobot": "io.lerobot",
    "write_lerobot": "io.lerobot",
    "Embedder": "annotate.embedders",
    "PooledColorEmbedder": "annotate.embedders",
    "TorchvisionEmbedder": "annotate.embedders",
    "benchmark_embedder": "annotate.embedders",
    "UVDConfig": "annotate.uvd",
    "decompose": "annotate.uvd",
    "segment_frames": "annotate.uvd",
    "keyframes": "annotate.uvd",
    "smooth_curve": "annotate.uvd",
    "FilterConfig": "annotate.filters",
    "FilterReport": "annotate.filters",
    "apply_filters": "annotate.filters",
    "parse_records": "annotate.filters",
    "CollectReport": "collect.collect",
    "collect_maniskill": "collect.collect",
    "replay_demo": "collect.collect",
    "replay_check": "collect.collect",
    "collect_libero": "collect.collect_libero",
    "record_episode": "collect.collect_libero",
    "render_states": "collect.collect_libero",
    "replay_libero": "collect.collect_libero",
    "Captioner": "annotate.captioners",
    "PrivilegedStateCaptioner": "annotate.captioners",
    "make_captioner": "annotate.captioners",
    "VLMCaptioner": "annotate.vlm_captioner",
    "VLMCaptionerConfig": "annotate.vlm_captioner",
    "TraceBuildReport": "annotate.pseudotrace",
    "build_traces": "annotate.pseudotrace",
    "load_traces": "annotate.pseudotrace",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'ivlr_gym.data' has no attribute {name!r}")
    return getattr(importlib.import_module(f"ivlr_gym.data.{module}"), name)


def __dir__() -> list[str]:
    return __all__
