"""One writer at a time for the folders and files that runs append to (an evaluation folder, a
training ``out_dir``, a demo file being collected, a traces file being built).

Two runs writing one place at once corrupt it without an error (every episode recorded twice, one
run's settings over the other's records), so each writer holds an OS lock (``filelock``: ``flock``
here) for as long as it writes. A second writer is refused at once, with the holder's pid and
command; the lock of a process that died is released by the OS with it, so the next run simply
takes it (no stale lock to clear by hand). The holder is named in a sidecar ``.owner`` file
written after the lock is taken: ``filelock`` truncates the lock file itself on every attempt.
"""

from __future__ import annotations

import contextlib
import functools
import inspect
import json
import os
import socket
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterator, TypeVar, cast

from ivlr_gym.errors import IVLRError

F = TypeVar("F", bound=Callable[..., Any])

FOLDER_LOCK = ".ivlr-writer.lock"
"""The lock of a folder, inside it."""


class WriterBusyError(IVLRError, RuntimeError):
    """Another live process is writing the folder or file; the message names it."""


def lock_path(target: str | os.PathLike, folder: bool) -> Path:
    """Where the lock of ``target`` lives: inside a folder, beside a file (``<file>.lock``)."""
    target = Path(target)
    return target / FOLDER_LOCK if folder else target.with_name(target.name + ".lock")


@contextlib.contextmanager
def writer_lock(target: str | os.PathLike, what: str, folder: bool = True) -> Iterator[Path]:
    """Hold ``target``'s writer lock for the block, or raise :class:`WriterBusyError` at once.

    ``what`` names the writer in the refusal (``"evaluation"``, ``"training run"``). A folder
    (or a file's parent folder) is created if missing."""
    from filelock import FileLock, Timeout

    target = Path(target)
    (target if folder else target.parent).mkdir(parents=True, exist_ok=True)
    path = lock_path(target, folder)
    owner = path.with_name(path.name + ".owner")
    lock = FileLock(str(path), timeout=0)
    try:
        lock.acquire()
    except Timeout:
        raise WriterBusyError(
            f"{target} is being written by another {what} ({_holder(owner)}); wait for it to finish, stop it, "
            "or write somewhere else"
        ) from None
    try:
        tmp = owner.with_name(f"{owner.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(_me()) + "\n")
        os.replace(tmp, owner)
        yield path
    finally:
        with contextlib.suppress(OSError):
            owner.unlink()
        lock.release()


def _me() -> dict[str, object]:
    return {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "since": time.strftime("%Y-%m-%d %H:%M:%S"),
        "command": " ".join(sys.argv)[:200],
    }


def _holder(owner: Path) -> str:
    """The holder as its sidecar says (or that it is still starting)."""
    try:
        info = json.loads(owner.read_text())
        return f"pid {info['pid']} on {info['host']} since {info['since']}: {info['command']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "a process that has just taken the lock"


def holds_writer_lock(arg: str, what: str, folder: bool) -> Callable[[F], F]:
    """Decorate a function that writes the place its argument ``arg`` names: the call holds that
    place's :func:`writer_lock` from start to end (a collection's demo file, a training folder)."""

    def decorate(fn: F) -> F:
        signature = inspect.signature(fn)

        @functools.wraps(fn)
        def locked(*args: Any, **kwargs: Any) -> Any:
            bound = signature.bind(*args, **kwargs)
            bound.apply_defaults()
            with writer_lock(bound.arguments[arg], what, folder=folder):
                return fn(*args, **kwargs)

        return cast(F, locked)

    return decorate
