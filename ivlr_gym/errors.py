"""Errors that name the problem and the command or argument that fixes it."""

from __future__ import annotations


class IVLRError(Exception):
    """Base class of every error this library raises on purpose."""


class UnknownEnvError(IVLRError, KeyError):
    """An env id that ivlr-gym does not register."""

    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0])


class SetupError(IVLRError, RuntimeError):
    """A system dependency (renderer, simulator package) is missing."""


class MissingAssetsError(IVLRError, FileNotFoundError):
    """Simulator assets are not on disk; the message names the command that fetches them."""


class TraceGeneratorError(IVLRError, RuntimeError):
    """A trace generator raised or returned something that is not a valid trace."""


class TraceFormatError(IVLRError, ValueError):
    """A trace record (JSON, obs arrays) does not follow the schema."""


class MissingModelError(MissingAssetsError):
    """Model weights (e.g. a VLM annotator) are not in the local folder; the message says how to
    fetch them on a machine with internet."""


def check_kwargs(target: object, kwargs: dict, what: str) -> None:
    """Raise ValueError unless every key of ``kwargs`` is a keyword parameter of ``target`` (a
    class: its ``__init__``), naming the key, a close match and the known ones. A target that
    takes ``**kwargs`` (or whose signature cannot be read) accepts anything."""
    import difflib
    import inspect

    try:
        params = inspect.signature(target.__init__ if isinstance(target, type) else target).parameters
    except (TypeError, ValueError):
        return
    if any(p.kind is p.VAR_KEYWORD for p in params.values()):
        return
    known = [k for k, p in params.items() if k != "self" and p.kind is not p.VAR_POSITIONAL]
    for key in kwargs:
        if key not in known:
            close = difflib.get_close_matches(str(key), known, n=1)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise ValueError(f"{what}: no setting {key!r}.{hint} Known: {', '.join(known) or 'none'}")
