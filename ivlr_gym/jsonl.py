"""Append-only JSON-lines files that survive a crash mid-write.

A process killed while writing a line leaves a torn tail: bytes after the last newline. An
append that does not look first glues its record to that fragment, and both are lost.
:func:`append_jsonl` repairs the tail before every append: a fragment that parses as JSON gets
its newline back, any other fragment is cut (it is the record being written when the process
died; whoever wrote it writes it again). With ``key`` (e.g. ``"step"``) a record also replaces
every line whose key is not below its own: a run resumed from an earlier checkpoint redoes those
steps, so each step appears once.

Example:
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "m.jsonl"
    >>> append_jsonl(p, {"step": 1}); append_jsonl(p, {"step": 2})
    >>> _ = p.open("a").write('{"step": 3')  # torn by a kill
    >>> append_jsonl(p, {"step": 2, "again": True}, key="step")  # resumed from step 1
    >>> p.read_text()
    '{"step": 1}\\n{"step": 2, "again": true}\\n'
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

_CHUNK = 1 << 16


def repair_tail(path: str | os.PathLike) -> bytes:
    """Make ``path`` end with a newline (a missing file is left missing); return the bytes cut
    (``b""`` when nothing was torn)."""
    path = Path(path)
    if not path.exists():
        return b""
    with open(path, "rb+") as fh:
        end = fh.seek(0, os.SEEK_END)
        if end == 0:
            return b""
        fh.seek(end - 1)
        if fh.read(1) == b"\n":
            return b""
        start = _last_newline(fh, end) + 1
        fh.seek(start)
        tail = fh.read()
        if _parses(tail):
            fh.seek(end)
            fh.write(b"\n")
            return b""
        fh.truncate(start)
        fh.flush()
        os.fsync(fh.fileno())
        return tail


def last_record(path: str | os.PathLike) -> dict[str, Any] | None:
    """The last complete line of ``path`` parsed, or None (no file, empty, or not JSON)."""
    path = Path(path)
    if not path.exists():
        return None
    with open(path, "rb") as fh:
        end = fh.seek(0, os.SEEK_END)
        while end > 0:
            fh.seek(end - 1)
            if fh.read(1) != b"\n":
                break
            end -= 1
        if end == 0:
            return None
        start = _last_newline(fh, end) + 1
        fh.seek(start)
        line = fh.read(end - start)
    try:
        value = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    return value if isinstance(value, dict) else None


def append_jsonl(path: str | os.PathLike, record: dict[str, Any], key: str | None = None, fsync: bool = True) -> None:
    """Append ``record`` as one JSON line to ``path`` after repairing a torn tail; with ``key``,
    lines whose ``key`` is >= the record's are dropped first (see the module docstring)."""
    path = Path(path)
    repair_tail(path)
    if key is not None and key in record:
        last = last_record(path)
        if last is not None and _ge(last.get(key), record[key]):
            _drop_from(path, key, record[key])
    with open(path, "a") as fh:
        fh.write(json.dumps(record) + "\n")
        fh.flush()
        if fsync:
            os.fsync(fh.fileno())


def _drop_from(path: Path, key: str, value: Any) -> None:
    kept = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # an old torn fragment: nothing to keep
        if not (isinstance(rec, dict) and _ge(rec.get(key), value)):
            kept.append(line)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(line + "\n" for line in kept))
    os.replace(tmp, path)


def _ge(a: Any, b: Any) -> bool:
    try:
        return a is not None and a >= b
    except TypeError:
        return False


def _last_newline(fh: Any, end: int) -> int:
    """Offset of the last ``\\n`` before ``end`` (-1 when there is none)."""
    pos = end
    while pos > 0:
        step = min(_CHUNK, pos)
        pos -= step
        fh.seek(pos)
        i = fh.read(step).rfind(b"\n")
        if i >= 0:
            return pos + i
    return -1


def _parses(data: bytes) -> bool:
    try:
        json.loads(data)
        return True
    except (json.JSONDecodeError, UnicodeDecodeError):
        return False
