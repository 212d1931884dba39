"""Demonstrations in memory (:class:`Demo`) and on disk, whatever the format.

Why one in-memory type: UVD, the VLM annotator and training only need frames, actions and
the instruction; where a demo came from (a LIBERO download, a ManiSkill motion-planning
solution, a LeRobotDataset, a scripted expert here) should not matter past this module.

The readers here take any demo source and look its format up in
:mod:`ivlr_gym.data.io.formats`: LIBERO/robomimic HDF5 (:mod:`ivlr_gym.data.io.hdf5`, also
written here by :func:`write_demos`), ManiSkill3 trajectory files (read only) and
LeRobotDataset folders (:mod:`ivlr_gym.data.io.lerobot`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterator, Sequence

from ivlr_gym.data.io.demo_record import IMAGE_PREFERENCE, RESERVED_METADATA, Demo, DemoFormatError
from ivlr_gym.data.io.formats import format_of
from ivlr_gym.data.io.hdf5 import write_demos

__all__ = [
    "IMAGE_PREFERENCE",
    "RESERVED_METADATA",
    "Demo",
    "DemoFormatError",
    "data_identity",
    "demo_ids",
    "demo_obs_keys",
    "iter_demos",
    "merge_demos",
    "read_demos",
    "write_demos",
]


def read_demos(
    path: str | Path,
    keys: Sequence[str] | None = None,
    ids: Sequence[str] | None = None,
    instruction: str | None = None,
    lerobot_mapping: Any = None,
) -> list[Demo]:
    """Read every demo of a LIBERO/robomimic or ManiSkill3 file or a LeRobotDataset folder
    (the format is detected: :func:`~ivlr_gym.data.io.formats.format_of`).

    Args:
        path: ``.hdf5``/``.h5`` file, or a LeRobotDataset root (:mod:`ivlr_gym.data.io.lerobot`).
        keys: observation keys to load (``None``: all). A key also selects everything under
            it (``"sensor_data/base_camera"``); skipping cameras makes reading much faster.
        ids: demo ids to load, in file order (``None``: all).
        instruction: overrides the instruction read from the file (ManiSkill files have none;
            they default to ivlr-gym's instruction for the env id).
        lerobot_mapping: for a LeRobotDataset, a ``LeRobotMapping``, the name of a known one or
            a dict (None: detected from the feature names).

    Raises:
        FileNotFoundError: ``path`` (or a ManiSkill file's ``.json``) does not exist.
        DemoFormatError: the file is in no known format, or a group/key/shape is wrong; the
            message names the file and the key.
    """
    path = Path(path)
    demos = format_of(path).read(path, keys, ids, lerobot_mapping)
    if ids is not None:
        missing = sorted(set(ids) - {d.demo_id for d in demos})
        if missing:
            raise DemoFormatError(f"{path}: no demo(s) {missing}; ids in the file: {demo_ids(path)}")
    if instruction is not None:
        for demo in demos:
            demo.instruction = instruction
    return demos


def iter_demos(path: str | Path, chunk: int = 16) -> Iterator[Demo]:
    """Every demo of ``path`` in file order, read ``chunk`` at a time: a few demos in memory at
    once, for conversions of files larger than memory."""
    ids = demo_ids(path)
    for start in range(0, len(ids), chunk):
        yield from read_demos(path, ids=ids[start : start + chunk])


def demo_ids(path: str | Path) -> list[str]:
    """The demo ids in ``path`` (file order, or a LeRobotDataset's) without loading any array."""
    path = Path(path)
    return format_of(path).ids(path)


def demo_obs_keys(path: str | Path, lerobot_mapping: Any = None) -> list[str]:
    """The observation keys of the first demo in ``path`` (file or LeRobotDataset), no array read."""
    path = Path(path)
    return format_of(path).obs_keys(path, lerobot_mapping)


def data_identity(path: str | Path) -> dict[str, Any]:
    """What makes a demo source's contents what they are, for caches keyed on it."""
    path = Path(path)
    return format_of(path).identity(path)


def merge_demos(inputs: Sequence[str | Path], out: str | Path, chunk: int = 16) -> list[str]:
    """Write the demos of several files into one LIBERO-layout file ``out``; return the ids written.

    Why: collections run in parallel (e.g. ``ivlr-gym collect`` with two ``--seed`` values on two
    cores) give one file each, and training reads one file. Where an id occurs in more than one
    input (``demo_0`` of every seed), every id becomes ``<file stem>.<id>`` (``seed3.demo_0``),
    so an id still says which collection it came from; each demo's metadata keeps its own
    ``episode_seed`` and gains ``merged_from``. ``out`` may exist from an interrupted merge: the
    ids already in it are skipped (:func:`write_demos`), so re-running resumes.

    Raises:
        DemoFormatError: fewer than two inputs, ``out`` among them, two inputs with one stem
            where ids must be prefixed, or inputs of different envs.
    """
    paths = [Path(p) for p in inputs]
    out = Path(out)
    if len(paths) < 2:
        raise DemoFormatError(f"merge needs at least two demo files, got {len(paths)}: {[str(p) for p in paths]}")
    if out.exists() and any(p.resolve() == out.resolve() for p in paths):
        raise DemoFormatError(f"{out} is one of the inputs; write the merge to a new file")
    ids = {p: demo_ids(p) for p in paths}
    every = [name for names in ids.values() for name in names]
    clash = len(set(every)) < len(every)  # ids are unique within a file
    stems = [p.stem for p in paths]
    if clash and len(set(stems)) < len(stems):
        raise DemoFormatError(
            f"the inputs share demo ids and file stems {stems}, so prefixed ids would collide; "
            "rename the files (e.g. seed1.hdf5, seed3.hdf5)"
        )
    envs = {p: read_demos(p, ids=names[:1])[0].env_id for p, names in ids.items() if names}
    if len(set(envs.values())) > 1:  # checked before anything is written
        raise DemoFormatError(
            "the inputs hold demos of different envs: "
            + ", ".join(f"{p}: {env!r}" for p, env in envs.items())
            + "; merge demos of one env"
        )

    def relabelled(p: Path) -> Iterator[Demo]:
        for demo in iter_demos(p, chunk):
            demo.metadata["merged_from"] = str(p)
            if clash:
                demo.demo_id = f"{p.stem}.{demo.demo_id}"
            yield demo

    return [name for p in paths for name in write_demos(out, relabelled(p))]
