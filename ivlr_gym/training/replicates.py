"""Training-seed replicates: one variant trained once per seed, on the same data and codec.

``ivlr-gym train --config C --seeds 0,1,2`` trains ``<out_dir>/seed0/``, ``seed1/``, … — one
ordinary run per seed (sequentially, or ``--parallel K`` processes), each resumable on its own
with ``--resume``. What differs between the seeds is only what a training seed should change:
the model's initialisation, the data order and the augmentation draws. The frozen codec is part
of the data: every seed gets ``data.codec_seed`` = the first seed (unless the config sets it),
so the codec is fitted once, cached, and every seed reads the same latent cache. Seeds added to
a folder later reuse the codec seed its ``replicates.json`` records.

Example:
    >>> from ivlr_gym.training.config import TrainConfig
    >>> cfgs = replicate_configs(TrainConfig(out_dir="runs/x/full"), parse_seeds("0,1,2"))
    >>> [(c.out_dir, c.seed, c.data.codec_seed) for c in cfgs]
    [('runs/x/full/seed0', 0, 0), ('runs/x/full/seed1', 1, 0), ('runs/x/full/seed2', 2, 0)]
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Sequence

if TYPE_CHECKING:  # annotations only: parse_seeds and the folder helpers stay free of torch
    from ivlr_gym.training.config import TrainConfig
    from ivlr_gym.training.loop import TrainResult

SEED_DIR = re.compile(r"^seed(\d+)$")
"""A replicate's folder name inside the variant's folder: ``seed<N>``."""

REPLICATES_FILE = "replicates.json"
"""Written into the variant's folder: the seeds, the shared codec seed and each seed's folder."""


def parse_seeds(text: str | Sequence[int]) -> list[int]:
    """``"0,1,2"`` (or ``"0-2"``, or a list) → ``[0, 1, 2]``; duplicates are an error."""
    if isinstance(text, str):
        seeds: list[int] = []
        parts = [p.strip() for p in text.split(",")]
        if "" in parts and any(parts):
            raise ValueError(f"--seeds {text!r} has an empty item; e.g. --seeds 0,1,2")
        for part in filter(None, parts):
            lo, sep, hi = part.partition("-")
            try:
                seeds += list(range(int(lo), int(hi) + 1)) if sep and lo else [int(part)]
            except ValueError:
                raise ValueError(f"--seeds {text!r}: expected comma-separated integers, e.g. 0,1,2 or 0-2") from None
    else:
        seeds = [int(s) for s in text]
    if not seeds:
        raise ValueError(f"--seeds {text!r} names no seed; e.g. --seeds 0,1,2")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds {text!r} repeats a seed")
    return seeds


def seed_dir(out_dir: str | Path, seed: int) -> Path:
    return Path(out_dir) / f"seed{seed}"


def replicate_configs(
    cfg: TrainConfig, seeds: Sequence[int], threads: int | None = None, codec_seed: int | None = None
) -> list[TrainConfig]:
    """One config per seed: ``out_dir/seed<N>``, ``seed=N``, one shared ``data.codec_seed``
    (the config's own, else ``codec_seed``, else the first seed); ``threads`` replaces
    ``cfg.threads`` if given."""
    if cfg.data.codec_seed is not None:
        codec_seed = cfg.data.codec_seed
    elif codec_seed is None:
        codec_seed = seeds[0]
    data = dataclasses.replace(cfg.data, codec_seed=codec_seed)
    out = []
    for seed in seeds:
        extra = {"threads": threads} if threads is not None else {}
        out.append(dataclasses.replace(cfg, out_dir=str(seed_dir(cfg.out_dir, seed)), seed=seed, data=data, **extra))
    return out


def train_replicates(
    cfg: TrainConfig,
    seeds: Sequence[int],
    resume: bool = False,
    progress: bool = True,
    parallel: int = 1,
    log: Callable[[str], None] = print,
) -> list["TrainResult"]:
    """Train ``cfg`` once per seed into ``cfg.out_dir/seed<N>/`` (see the module docstring).

    ``parallel`` > 1 runs that many seeds at once in spawned processes; a config without
    ``threads`` then gives each ``cpu_count // parallel`` torch threads. Before they start the
    codec and latents are built once here, so the processes only read the cache.
    """
    from ivlr_gym.training.loop import train

    if parallel < 1:
        raise ValueError(f"--parallel must be >= 1, got {parallel}")
    parallel = min(parallel, len(seeds))
    threads = None
    if parallel > 1 and cfg.threads is None:
        threads = max(1, (os.cpu_count() or 1) // parallel)
    cfgs = replicate_configs(cfg, seeds, threads, _manifest_codec_seed(cfg))
    _write_manifest(cfg, cfgs)
    if parallel == 1:
        results = []
        for c in cfgs:
            log(f"[replicates] seed {c.seed} → {c.out_dir}")
            results.append(train(c, resume=resume, progress=progress))
        return results
    prepare_shared_data(cfgs[0], progress)
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    log(f"[replicates] seeds {list(seeds)} in {parallel} processes ({cfgs[0].threads or 'default'} threads each)")
    with ProcessPoolExecutor(max_workers=parallel, mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(train, c, resume, False) for c in cfgs]
        return [f.result() for f in futures]


def prepare_shared_data(cfg: TrainConfig, progress: bool = True) -> None:
    """Fit the codec and build the latent caches the replicates share (a no-op when cached)."""
    from ivlr_gym.training.data import load_episodes
    from ivlr_gym.training.loop import build_dataset, build_model

    episodes = load_episodes(cfg.data, need_traces=cfg.model.variant != "no_trace")
    model, _ = build_model(cfg, episodes, progress)
    build_dataset(cfg, model, episodes, progress)


def _manifest_codec_seed(cfg: TrainConfig) -> int | None:
    """The codec seed the folder's earlier replicates used (seeds added later must share it)."""
    path = Path(cfg.out_dir) / REPLICATES_FILE
    earlier = json.loads(path.read_text()).get("codec_seed") if path.is_file() else None
    given = cfg.data.codec_seed
    if earlier is not None and given is not None and given != earlier:
        raise ValueError(
            f"{cfg.out_dir}'s replicates were trained with data.codec_seed={earlier}; data.codec_seed={given} would "
            f"give the new seeds another codec and other latents: drop the override or use another out_dir"
        )
    return earlier


def _write_manifest(cfg: TrainConfig, cfgs: Sequence[TrainConfig]) -> None:
    root = Path(cfg.out_dir)
    root.mkdir(parents=True, exist_ok=True)
    path = root / REPLICATES_FILE
    old = json.loads(path.read_text()) if path.is_file() else {}
    seeds = sorted(set(old.get("seeds", [])) | {c.seed for c in cfgs})
    record = {"seeds": seeds, "codec_seed": cfgs[0].data.codec_seed, "runs": {str(s): f"seed{s}" for s in seeds}}
    path.write_text(json.dumps(record, indent=2))


def replicate_runs(folder: str | Path) -> list[tuple[int, Path]]:
    """The ``(seed, run folder)`` pairs of a replicate folder (its ``seed<N>/`` subfolders, by
    seed); empty for any other folder."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    runs = [(int(m.group(1)), p) for p in folder.iterdir() if p.is_dir() and (m := SEED_DIR.match(p.name))]
    return sorted(runs)
