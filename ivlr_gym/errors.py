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
