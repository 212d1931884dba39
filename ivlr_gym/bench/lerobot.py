"""``ivlr-gym bench lerobot``: LeRobotDataset reading speed, measured side by side.

1. Decoding one mp4 camera stream of real 128 px ManiSkill frames (expert demos rendered
   for the benchmark, encoded with LeRobot's defaults): frames/s through
   :class:`~ivlr_gym.data.io.video.VideoReader`, episode by episode as training reads them.
2. Reading whole demos (both cameras, state, actions) from the LeRobot folder vs from the
   HDF5 file they came from (gzip images): the ratio of seconds.
3. Training from the converted folder vs from the HDF5 file: the one-off set-up (episodes,
   latent caches built from scratch) and optimiser steps fed by each loader (paired).
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

BENCH_ENV = "IVLR-ManiSkill-PushCube-v0"


def _frames_128(tmp: Path, n_demos: int) -> Path:
    from ivlr_gym.data.collect.collect import collect_maniskill

    path = tmp / "demos_128.hdf5"
    collect_maniskill(BENCH_ENV, n_demos, path, seed=7, image_size=128, progress=False)
    return path


def bench_decode(n_demos: int = 6, pairs: int = 6) -> list[tuple[str, dict[str, float]]]:
    from ivlr_gym.bench.timing import paired
    from ivlr_gym.data.io.demo import read_demos
    from ivlr_gym.data.io.lerobot import read_info, read_lerobot, write_lerobot
    from ivlr_gym.data.io.video import VideoReader

    tmp = Path(tempfile.mkdtemp(prefix="ivlr-bench-lerobot-"))
    try:
        h5 = _frames_128(tmp, n_demos)
        demos = read_demos(h5)
        root = write_lerobot(tmp / "lerobot", demos)
        meta = read_info(root)
        camera = "observation.images.image"
        frames = sum(ep.length for ep in meta.episodes)

        def decode() -> float:
            start = time.perf_counter()
            reader = VideoReader(meta.episodes[0].videos[camera][0])
            for ep in meta.episodes:
                reader.read(ep.videos[camera][1], ep.length, meta.fps)
            reader.close()
            return time.perf_counter() - start

        times = sorted(decode() for _ in range(pairs))
        size = demos[0].obs["agentview_rgb"].shape[1]
        rows = [(f"decode one mp4 camera stream ({size} px, AV1, {frames} frames), frames/s",
                 {"frames": float(frames), "seconds": times[len(times) // 2],
                  "ratio": frames / times[len(times) // 2]})]  # fmt: skip
        t_h5 = lambda: _timed(lambda: read_demos(h5))  # noqa: E731
        t_lr = lambda: _timed(lambda: read_lerobot(root))  # noqa: E731
        a, b, ratio = paired(t_h5, t_lr, pairs=pairs)
        rows.append(
            (
                "read all demos (2 cameras + tables), LeRobot folder vs HDF5 (s)",
                {"hdf5_s": a, "lerobot_s": b, "ratio": ratio},
            )
        )
        return rows
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def bench_training(demos: str, pairs: int = 6, steps: int = 4) -> list[tuple[str, dict[str, float]]]:
    """Set-up and step time of training on ``demos`` (HDF5 + traces.jsonl) vs its LeRobot copy."""
    from ivlr_gym.bench.timing import paired
    from ivlr_gym.bench.train import _config
    from ivlr_gym.data.annotate.pseudotrace import default_traces_path
    from ivlr_gym.data.io.demo import read_demos
    from ivlr_gym.data.io.lerobot import write_lerobot
    from ivlr_gym.training.data import load_episodes
    from ivlr_gym.training.loop import build_dataset, build_model, make_loader

    if not Path(demos).is_file() or not default_traces_path(demos).is_file():
        raise SystemExit(
            f"{demos} (with traces.jsonl beside it) is needed: ivlr-gym collect … && ivlr-gym traces build {demos}"
        )
    tmp = Path(tempfile.mkdtemp(prefix="ivlr-bench-lerobot-train-"))
    try:
        root = write_lerobot(tmp / "lerobot", read_demos(demos))
        shutil.copy(default_traces_path(demos), default_traces_path(root))
        setups, loaders = {}, {}
        model = None
        for name, path in (("hdf5", demos), ("lerobot", str(root))):
            cfg = _config(path, str(tmp / f"run-{name}"), data={"cache_dir": str(tmp / f"cache-{name}")})
            start = time.perf_counter()
            episodes = load_episodes(cfg.data)
            if model is None:  # one model (its codec fitted once) for both, so only the data path differs
                model, _ = build_model(cfg, episodes, progress=False)
                start = time.perf_counter()
                episodes = load_episodes(cfg.data)
            dataset = build_dataset(cfg, model, episodes, progress=False)
            setups[name] = time.perf_counter() - start
            loaders[name] = (make_loader(dataset, cfg)[0], cfg)
        from ivlr_gym.training.optim import make_optimizer

        model.train()
        opt = make_optimizer(model, loaders["hdf5"][1].optim)
        weights = loaders["hdf5"][1].loss

        def run(name: str) -> float:
            loader = loaders[name][0]
            start = time.perf_counter()
            for _, batch in zip(range(steps), loader):
                loss = weights.total(model(batch))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
            return time.perf_counter() - start

        a, b, ratio = paired(lambda: run("hdf5"), lambda: run("lerobot"), pairs=pairs)
        return [
            ("training set-up (episodes + latent caches from scratch), LeRobot vs HDF5 (s)",
             {"hdf5_s": setups["hdf5"], "lerobot_s": setups["lerobot"], "ratio": setups["lerobot"] / setups["hdf5"]}),
            (f"training steps fed by the loader ({steps} steps), LeRobot vs HDF5 (s)",
             {"hdf5_s": a, "lerobot_s": b, "ratio": ratio}),
        ]  # fmt: skip
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def bench_lerobot(demos: str, pairs: int = 6) -> list[tuple[str, dict[str, float]]]:
    return bench_decode(pairs=pairs) + bench_training(demos, pairs=pairs)
