"""Training checkpoints in LeRobot's layout::

    <out_dir>/checkpoints/<step:06d>/pretrained_model/   IVLRModel.save_pretrained (what users load)
    <out_dir>/checkpoints/<step:06d>/training_state/     accelerate.save_state (model, optimiser,
                                                          RNG states) + train_state.json
    <out_dir>/checkpoints/last -> <step:06d>              the newest complete checkpoint
    <out_dir>/best/                                       pretrained_model of the best evaluation
                                                          (only with ``eval.select: best``)

A checkpoint is written under ``<step>.partial`` and renamed when complete, and ``last`` is
replaced atomically, so an interrupted save never leaves a pointer to half a checkpoint.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any, Callable

CHECKPOINTS = "checkpoints"
LAST = "last"
BEST = "best"
MODEL_DIR = "pretrained_model"
STATE_DIR = "training_state"
STATE_FILE = "train_state.json"


def checkpoints_dir(out_dir: str | Path) -> Path:
    return Path(out_dir) / CHECKPOINTS


def last_checkpoint(out_dir: str | Path) -> Path | None:
    """The folder ``last`` points to, or None when the run has none yet."""
    link = checkpoints_dir(out_dir) / LAST
    if not link.exists():
        return None
    return link.resolve()


def run_selection(folder: str | Path) -> str | None:
    """A run folder's ``eval.select`` (``last`` or ``best``) from its ``train_config.json``;
    None for a run from before the field existed, or a folder that is no run."""
    path = Path(folder) / "train_config.json"
    try:
        select = json.loads(path.read_text()).get("eval", {}).get("select")
    except (OSError, ValueError, AttributeError):
        return None
    return select if isinstance(select, str) else None


def resolve_model_dir(folder: str | Path) -> Path:
    """The ``save_pretrained`` folder meant by ``folder``: itself, a training checkpoint's
    ``pretrained_model/``, or for a run folder the model its ``eval.select`` names —
    ``checkpoints/last`` for ``last``, ``best/`` for ``best`` (else the last checkpoint, while
    no evaluation has run). A run from before ``eval.select`` existed gives ``best/`` if present.

    Raises:
        CheckpointError: ``folder`` is a replicate folder (``seed<N>/`` runs inside), which
            holds several models; the message names them.
    """
    folder = Path(folder)
    last = folder / CHECKPOINTS / LAST / MODEL_DIR
    select = run_selection(folder)
    runs = (folder / BEST, last) if select in (None, "best") else (last,)
    for candidate in (folder, folder / MODEL_DIR, *runs):
        if (candidate / "config.json").is_file() and (candidate / "model.safetensors").is_file():
            return candidate
    seeds = sorted(p.name for p in folder.glob("seed*") if p.is_dir() and p.name[4:].isdigit())
    if seeds:
        from ivlr_gym.model.persistence import CheckpointError

        raise CheckpointError(
            f"{folder} holds training-seed replicates ({', '.join(seeds)}), one model each: load one of them "
            f"(e.g. {folder / seeds[0]}), or compare them all with examples/compare_baselines.py --checkpoint {folder}"
        )
    return folder  # loading it raises the error that names what is missing


def save_checkpoint(
    accelerator,
    model,
    out_dir: str | Path,
    step: int,
    state: dict[str, Any],
    keep: int = 2,
    extra: Callable[[Path], None] | None = None,
) -> Path:
    """Write checkpoint ``step`` (every process must call it) and point ``last`` at it;
    ``extra(folder)`` writes more training state into ``training_state/`` before the rename."""
    root = checkpoints_dir(out_dir)
    final = root / f"{step:06d}"
    tmp = root / f"{step:06d}.partial"
    if accelerator.is_main_process:
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
    accelerator.wait_for_everyone()
    accelerator.save_state(str(tmp / STATE_DIR))
    weights = accelerator.get_state_dict(model)  # gathers FSDP shards (a collective: every process)
    if accelerator.is_main_process:
        accelerator.unwrap_model(model).save_pretrained(tmp / MODEL_DIR, state_dict=weights)
        (tmp / STATE_DIR / STATE_FILE).write_text(json.dumps(state, indent=2))
        if extra is not None:
            extra(tmp / STATE_DIR)
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        _point(root / LAST, final.name)
        _prune(root, keep)
    accelerator.wait_for_everyone()
    return final


def read_state(checkpoint: Path) -> dict[str, Any]:
    path = checkpoint / STATE_DIR / STATE_FILE
    if not path.is_file():
        from ivlr_gym.model.persistence import CheckpointError

        raise CheckpointError(f"{checkpoint} is not a training checkpoint (no {STATE_DIR}/{STATE_FILE})")
    return json.loads(path.read_text())


def save_best(model, out_dir: str | Path, info: dict[str, Any]) -> Path:
    """Replace ``<out_dir>/best`` with the model and what made it the best (``best.json``)."""
    best = Path(out_dir) / BEST
    tmp = best.with_name(BEST + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    model.save_pretrained(tmp)
    (tmp / "best.json").write_text(json.dumps(info, indent=2))
    if best.exists():
        shutil.rmtree(best)
    os.replace(tmp, best)
    return best


def _point(link: Path, target: str) -> None:
    tmp = link.with_name(link.name + ".new")
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    tmp.symlink_to(target)
    os.replace(tmp, link)


def _prune(root: Path, keep: int) -> None:
    if keep <= 0:
        return
    steps = sorted(p for p in root.iterdir() if p.is_dir() and not p.is_symlink() and p.name.isdigit())
    for old in steps[:-keep]:
        shutil.rmtree(old)
