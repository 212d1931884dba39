"""The demo formats, in one registry: each says how it recognises a path and gives its readers
(and writer), so :mod:`ivlr_gym.data.io.demo` looks a path's format up once instead of
branching on folder-or-file, and on HDF5 layout, in every function.

A format added to :data:`FORMATS` (``FORMATS[fmt.name] = fmt``) is read by ``read_demos``,
``demo_ids``, ``demo_obs_keys`` and ``data_identity`` everywhere a demo source is taken.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from ivlr_gym.data.io import hdf5, lerobot
from ivlr_gym.data.io.demo_record import Demo, DemoFormatError


@dataclass(frozen=True)
class DemoFormat:
    """One on-disk demo layout: how a path is recognised, read and written."""

    name: str
    description: str
    """What a path of this format is, for the error that no format matches one."""
    matches: Callable[[Path], bool]
    """True when the path is of this format; never raises (formats are tried in order)."""
    read: Callable[[Path, Sequence[str] | None, Sequence[str] | None, Any], list[Demo]]
    """``(path, keys, ids, lerobot_mapping)`` → the demos (see ``read_demos``)."""
    ids: Callable[[Path], list[str]]
    """The demo ids, in order, without loading any array."""
    obs_keys: Callable[[Path, Any], list[str]]
    """``(path, lerobot_mapping)`` → the first demo's observation keys, no array read."""
    identity: Callable[[Path], dict[str, Any]]
    """What makes the source's contents what they are, for caches keyed on it."""
    write: Callable[..., Any] | None = None
    """``(path, demos, **options)``; None for a format read only."""


def _hdf5(
    layout: str,
    description: str,
    read: Callable[[Path, Sequence[str] | None, Sequence[str] | None], list[Demo]],
    ids: Callable[[Path], list[str]],
    obs_keys: Callable[[Path], list[str]],
    write: Callable[..., Any] | None = None,
) -> DemoFormat:
    """An HDF5 layout: recognised by its top-level groups; a LeRobot mapping does not apply."""
    return DemoFormat(
        layout,
        description,
        matches=lambda path: hdf5.layout(path) == layout,
        read=lambda path, keys, wanted, _mapping: read(path, keys, wanted),
        ids=ids,
        obs_keys=lambda path, _mapping: obs_keys(path),
        identity=hdf5.file_identity,
        write=write,
    )


FORMATS: dict[str, DemoFormat] = {
    f.name: f
    for f in (
        DemoFormat(
            "lerobot",
            "a LeRobotDataset folder (meta/info.json, data/, videos/; v2.0, v2.1, v3.0)",
            # any folder: its reader says what a folder without meta/info.json lacks
            matches=Path.is_dir,
            read=lambda path, keys, ids, mapping: lerobot.read_lerobot(path, keys=keys, ids=ids, mapping=mapping),
            ids=lerobot.lerobot_demo_ids,
            obs_keys=lerobot.lerobot_obs_keys,
            identity=lerobot.source_identity,
            write=lerobot.write_lerobot,
        ),
        _hdf5(
            "libero",
            "a LIBERO/robomimic HDF5 file (a 'data' group of demo_<k>)",
            hdf5.read_libero,
            hdf5.libero_ids,
            hdf5.libero_obs_keys,
            write=hdf5.write_demos,
        ),
        _hdf5(
            "maniskill",
            "a ManiSkill3 trajectory HDF5 file (traj_<k> groups, with its sibling .json)",
            hdf5.read_maniskill,
            hdf5.maniskill_ids,
            hdf5.maniskill_obs_keys,
        ),
    )
}
"""The known formats by name, tried in this order (a LIBERO file's ``data`` group wins over
``traj_<k>`` groups beside it)."""


def format_of(path: str | Path) -> DemoFormat:
    """The first format of :data:`FORMATS` that recognises ``path``.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        DemoFormatError: no format recognises it; the message names the path, what it is and
            the known formats.
    """
    path = Path(path)
    for fmt in FORMATS.values():
        if fmt.matches(path):
            return fmt
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist; write it with ivlr_gym.data.write_demos")
    known = "; ".join(f"{f.name}: {f.description}" for f in FORMATS.values())
    raise DemoFormatError(f"{path}: {hdf5.describe(path)}. Known demo formats: {known}")
