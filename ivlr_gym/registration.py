"""Env ids of ivlr-gym and the factory gymnasium calls for them.

Ids are registered with entry-point strings so ``import ivlr_gym`` imports no simulator.
``gym.make(id, trace_generator=g, max_stages=..., keyframe_size=...)`` returns the adapter
already wrapped in the trace hook :data:`ivlr_gym.entry_points.TRACE_WRAPPER`
(:class:`wrappers.TraceWrapper`), which is named by its entry-point string too.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass
from typing import Any

import gymnasium as gym

from ivlr_gym.entry_points import TRACE_WRAPPER, load_entry_point
from ivlr_gym.errors import UnknownEnvError


@dataclass(frozen=True)
class EnvEntry:
    env_id: str
    kind: str
    """Adapter family: ``libero``, ``maniskill`` or ``simpler``."""
    key: str
    """Suite key (LIBERO), ManiSkill task id, or SimplerEnv task name."""


_LIBERO = {"Spatial": "spatial", "Object": "object", "Goal": "goal", "Long": "long", "90": "90"}
MANISKILL_TASKS = (
    "StackCube",
    "StackPyramid",
    "PickCube",
    "PushCube",
    "PullCube",
    "PlugCharger",
    "PegInsertionSide",
    "LiftPegUpright",
    "PullCubeTool",
    "PlaceSphere",
)
SIMPLER_TASKS = ("Spoon", "Carrot", "Stack", "Eggplant")

ENTRIES: dict[str, EnvEntry] = {}
for _name, _key in _LIBERO.items():
    _id = f"IVLR-Libero{_name}-v0"
    ENTRIES[_id] = EnvEntry(_id, "libero", _key)
for _task in MANISKILL_TASKS:
    _id = f"IVLR-ManiSkill-{_task}-v0"
    ENTRIES[_id] = EnvEntry(_id, "maniskill", f"{_task}-v1")
for _task in SIMPLER_TASKS:
    _id = f"IVLR-SimplerWidowX-{_task}-v0"
    ENTRIES[_id] = EnvEntry(_id, "simpler", _task)
ENV_IDS: tuple[str, ...] = tuple(ENTRIES)


def register_envs() -> None:
    """Register every id with gymnasium (idempotent)."""
    for env_id, entry in ENTRIES.items():
        if env_id in gym.registry:
            continue
        gym.register(
            id=env_id,
            entry_point="ivlr_gym.registration:make_env",
            kwargs={"kind": entry.kind, "key": entry.key},
            disable_env_checker=False,
        )


def check_env_id(env_id: str) -> EnvEntry:
    """Return the entry of ``env_id`` or raise an error listing the known ids."""
    if env_id in ENTRIES:
        return ENTRIES[env_id]
    close = difflib.get_close_matches(env_id, ENV_IDS, n=3)
    hint = f" Did you mean {' or '.join(close)}?" if close else ""
    raise UnknownEnvError(f"unknown env id {env_id!r}.{hint} Known ids: {', '.join(ENV_IDS)}")


def list_envs() -> list[str]:
    return list(ENV_IDS)


def make(env_id: str, **kwargs: Any) -> gym.Env:
    """``gym.make`` with an error that lists the known ids when ``env_id`` is unknown."""
    check_env_id(env_id)
    return gym.make(env_id, **kwargs)


def _adapter_class(kind: str) -> type:
    if kind == "libero":
        from ivlr_gym.envs.libero import LiberoEnv

        return LiberoEnv
    if kind == "maniskill":
        from ivlr_gym.envs.maniskill import ManiSkillEnv

        return ManiSkillEnv
    if kind == "simpler":
        from ivlr_gym.envs.simpler import SimplerWidowXEnv

        return SimplerWidowXEnv
    raise ValueError(f"unknown adapter kind {kind!r}")


def check_make_kwargs(env_id: str, kwargs: dict[str, Any], what: str = "env_kwargs") -> None:
    """Check ``gym.make(env_id, **kwargs)``'s adapter kwargs by name and type without building
    the env (no simulator starts): for configs that make the env much later (training's
    validation env). Kwargs an adapter passes on to its simulator are checked when it is built."""
    from ivlr_gym.errors import check_kwargs, check_types

    cls = _adapter_class(check_env_id(env_id).kind)
    own = {k: v for k, v in kwargs.items() if k not in ("trace_generator", "max_stages", "keyframe_size")}
    check_kwargs(cls, own, f"{what} of {env_id}")
    check_types(cls, own, f"{what} of {env_id}")


def make_adapter(kind: str, key: str, **kwargs: Any) -> gym.Env:
    """Build the unwrapped suite adapter (imports its simulator); a make kwarg of the wrong type
    for the adapter's parameter (``wrist="flase"``) is an error naming it."""
    from ivlr_gym.errors import check_types

    cls = _adapter_class(kind)
    kwargs = {"suite" if kind == "libero" else "task": key, **kwargs}
    check_types(cls, kwargs, f"gym.make kwarg of {cls.__name__}")
    return cls(**kwargs)


def make_env(
    kind: str,
    key: str,
    trace_generator: Any = None,
    max_stages: int | None = None,
    keyframe_size: tuple[int, int] | int | None = None,
    **kwargs: Any,
) -> gym.Env:
    """Gymnasium entry point: the adapter, wrapped in the trace hook when a generator is given."""
    env = make_adapter(kind, key, **kwargs)
    if trace_generator is None:
        if max_stages is not None or keyframe_size is not None:
            raise ValueError("max_stages/keyframe_size only apply with a trace_generator")
        return env
    wrapper = load_entry_point(TRACE_WRAPPER)
    return wrapper(env, trace_generator, **trace_options(trace_generator, max_stages, keyframe_size))


def trace_options(
    generator: Any, max_stages: int | None, keyframe_size: tuple[int, int] | int | None
) -> dict[str, Any]:
    """The trace wrapper's ``max_stages``/``keyframe_size``: what the generator declares (an
    IVLR policy: its model's stage count and image size), else what was passed, else the
    wrapper's defaults (8 stages, 64 px). Passing a value the generator contradicts is an error:
    keyframes stored at another size than the generator works at would be resampled silently."""
    given = {"max_stages": max_stages, "keyframe_size": keyframe_size}
    opts: dict[str, Any] = {}
    for name, value in given.items():
        declared = getattr(generator, name, None)
        if declared is not None and value is not None and _as_size(declared) != _as_size(value):
            raise ValueError(
                f"{name}={value!r} contradicts the trace generator's own {name}={declared!r}; "
                f"leave {name} out to use the generator's"
            )
        if declared is not None or value is not None:
            opts[name] = declared if declared is not None else value
    return opts


def _as_size(v: Any) -> Any:
    return (v, v) if isinstance(v, int) else tuple(v)
