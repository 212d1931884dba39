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


def check_types(target: object, kwargs: dict, what: str) -> None:
    """Raise ValueError when a value in ``kwargs`` does not match the type hint of the parameter
    of ``target`` (a class: its ``__init__``) with that name — ``wrist="flase"`` for a ``bool``,
    ``image_size="128"`` for an ``int`` — naming the parameter, the value and the type. Names
    without a readable hint (or caught by ``**kwargs``) are left to ``target``."""
    import typing

    fn = target.__init__ if isinstance(target, type) else target
    try:
        hints = typing.get_type_hints(fn)
    except Exception:  # a hint naming something only imported for type checkers
        return
    for key, value in kwargs.items():
        hint = hints.get(key)
        if hint is not None and not _matches(hint, value):
            shown = (
                hint.__name__
                if isinstance(hint, type)
                else str(hint).replace("typing.", "").replace("NoneType", "None")
            )
            raise ValueError(f"{what}: {key}={value!r} ({type(value).__name__}) is not {shown}")


def _matches(hint: object, value: object) -> bool:
    import numbers
    import types
    import typing

    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is typing.Any or hint is object:
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_matches(a, value) for a in args)
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, numbers.Real) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if origin in (tuple, list):
        if not isinstance(value, (tuple, list)):
            return False
        if origin is tuple and args and args[-1] is not Ellipsis:
            return len(value) == len(args) and all(_matches(a, v) for a, v in zip(args, value))
        return all(_matches(args[0], v) for v in value) if args else True
    if origin is dict or hint is dict:
        return isinstance(value, dict)
    return True  # a class or protocol: the target checks it
