"""Ray, for the parts of the library that can spread over a cluster (``evaluate(...,
backend="ray")``, ``collect_libero(..., backend="ray")``): importing it with an error that names
the extra, and joining or starting the cluster the same way everywhere."""

from __future__ import annotations

import contextlib
import os
from typing import Any, Iterator

BACKENDS = ("local", "ray")
"""Where episodes run: this machine's processes, or Ray actors."""


def import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ImportError(
            "backend='ray' needs Ray: pip install 'ivlr-gym[distributed]' (or leave --backend at local)"
        ) from None
    return ray


def ray_init_address(requested: str | None) -> str:
    """The ``address`` to give ``ray.init``: the one asked for, else ``RAY_ADDRESS``, else
    ``"local"``. Ray's own default (None) also joins the last cluster recorded under
    ``/tmp/ray``, which a killed run leaves behind: ``ray.init`` then retries a dead address."""
    return requested or os.environ.get("RAY_ADDRESS") or "local"


@contextlib.contextmanager
def ray_session(address: str | None) -> Iterator[Any]:
    """The Ray module, joined to a cluster for the block: the one this process already joined,
    else ``address`` (:func:`ray_init_address`); a Ray started here is stopped at the end."""
    ray = import_ray()
    started = not ray.is_initialized()
    if started:
        ray.init(address=ray_init_address(address), include_dashboard=False, log_to_driver=False)
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def check_backend(backend: str, ray_address: str | None) -> None:
    """One rule for every ``backend=`` argument: a known name, and an address only for Ray."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(map(repr, BACKENDS))}, got {backend!r}")
    if ray_address is not None and backend != "ray":
        raise ValueError(f"ray_address={ray_address!r} is for backend='ray'; add backend='ray' (--backend)")
