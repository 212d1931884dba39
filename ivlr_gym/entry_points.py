"""The classes of the upper layers (``wrappers``, ``policies``) that core code uses, by name.

``ivlr_gym`` never imports ``wrappers`` or ``policies`` (DESIGN.md: the layers are
one-directional). Where core needs one of their classes it names it here as an entry-point
string ``"module:attr"``, the form gymnasium's registry uses, and resolves it at call time with
:func:`load_entry_point` — so a user can hand over another class (or another string) instead.
"""

from __future__ import annotations

import importlib
from typing import Any

TRACE_WRAPPER = "wrappers.trace:TraceWrapper"
"""The trace reset hook ``gym.make(id, trace_generator=g)`` and ``evaluate`` attach."""
STRESS_PARSER = "wrappers.stress:StressSpec.parse"
"""Turns a stress test's text form (``"trace_mask:rate=0.3"``) into a spec for ``evaluate``."""
IVLR_POLICY = "policies.ivlr:IVLRPolicy"
"""Wraps a model being trained into a policy for the in-training evaluation."""
DEFAULT_EXPERTS: dict[str, str] = {
    "maniskill": "policies.maniskill_expert:ManiSkillExpert",
    "libero": "policies.libero_expert:LiberoExpert",
    "simpler": "policies.simpler_expert:SimplerExpert",
}
"""The scripted expert each demo collector rolls out (override with ``expert=``)."""


def load_entry_point(ref: Any) -> Any:
    """``"module:attr"`` (``attr`` may be dotted: ``"m:Class.method"``) → that object; any
    other value is returned as it is, so callers accept a class as readily as its name.

    Example:
        >>> load_entry_point("json:dumps")([1])
        '[1]'
    """
    if not isinstance(ref, str):
        return ref
    module, sep, attr = ref.partition(":")
    if not sep or not module or not attr:
        raise ValueError(f"entry point {ref!r} must look like 'module:attr' (e.g. {TRACE_WRAPPER!r})")
    obj: Any = importlib.import_module(module)
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise ImportError(f"entry point {ref!r}: {obj!r} has no attribute {part!r}") from None
    return obj


def make_expert(suite: str, expert: Any = None) -> Any:
    """The scripted expert a demo collector rolls out on ``suite`` (a key of
    :data:`DEFAULT_EXPERTS`): ``expert`` as given — an instance, or a class or its entry-point
    string, instantiated without arguments — else the suite's default."""
    if expert is None:
        expert = DEFAULT_EXPERTS[suite]
    obj = load_entry_point(expert)
    return obj() if isinstance(obj, type) else obj
