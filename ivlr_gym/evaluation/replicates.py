"""Training-seed replicates as one number: every seed's rate, their mean and range, an interval over
seeds and episodes together, and the pooled episodes' Wilson interval — from ``EvalResult`` s
(:func:`replicate_summary`), per-task counts (:func:`summary_from_counts`) or one evaluation folder
per seed (:func:`folder_replicates`, ``ivlr-gym replicates``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

from ivlr_gym.evaluation.results import (
    EPISODES_FILE,
    EpisodeRecord,
    EvalResult,
    differences_text,
    identity_differences,
    read_identity,
    read_records,
    wilson_interval,
)

REPLICATE_METHOD = (
    "two-stage bootstrap stratified by task: seeds with replacement, then each drawn seed's task rate from "
    "Beta(k+1/2, n-k+1/2); percentile interval"
)


def task_counts(records: Sequence[EpisodeRecord]) -> dict[tuple[str, int], tuple[int, int]]:
    """(suite, task id) → (successes, episodes): the strata of the replicate bootstrap."""
    out: dict[tuple[str, int], tuple[int, int]] = {}
    for r in records:
        k, n = out.get((r.suite, r.task_id), (0, 0))
        out[(r.suite, r.task_id)] = (k + int(bool(r.success)), n + 1)
    return out


def replicate_summary(
    results: Sequence[EvalResult],
    seeds: Sequence[int] | None = None,
    confidence: float = 0.95,
    reps: int = 10_000,
    rng: int = 0,
) -> dict[str, Any]:
    """One variant's evaluations, one :class:`EvalResult` per training seed, as one number.

    Returns a dict: ``seeds``, per seed ``rates`` (mean over tasks of its task rates),
    ``successes`` and ``episodes``; their ``mean``, ``min`` and ``max``; ``interval``, the
    ``confidence`` interval of the mean over seeds *and* episodes together — a two-stage
    bootstrap: seeds drawn with replacement, then each drawn seed's rate on each task (the
    strata) drawn again from its ``k`` of ``n`` episodes — from the Jeffreys posterior
    Beta(k + ½, n − k + ½), which has the episode bootstrap's spread p(1 − p)/n but leaves a 0/n
    or n/n seed its uncertainty (resampling 0/n episodes only ever gives 0) — percentile
    interval, widened to hold the mean if it must; and ``pooled``, every episode of every seed
    with its Wilson interval (which ignores the seed-to-seed spread).

    Why not rliable's ``StratifiedBootstrap``: it resamples runs only, so three seeds with
    equal rates get a zero-width interval whatever the episode count, and three seeds have only
    ten distinct resamples; the second stage here keeps the episodes' noise in.

    Example:
        >>> from ivlr_gym.evaluation.results import EpisodeRecord, EvalResult
        >>> def run(k, n):
        ...     return EvalResult([EpisodeRecord("E", "S", 0, "t", i, i, i < k, 10) for i in range(n)])
        >>> s = replicate_summary([run(2, 10), run(4, 10), run(6, 10)], seeds=[0, 1, 2])
        >>> s["rates"], round(s["mean"], 3), (s["min"], s["max"]), s["pooled"]["successes"]
        ([0.2, 0.4, 0.6], 0.4, (0.2, 0.6), 12)
        >>> s["interval"][0] < s["mean"] < s["interval"][1]
        True
    """
    return summary_from_counts([task_counts(r.records) for r in results], seeds, confidence, reps, rng)


def summary_from_counts(
    counts: Sequence[dict[Any, Sequence[int]]],
    seeds: Sequence[int | None] | None = None,
    confidence: float = 0.95,
    reps: int = 10_000,
    rng: int = 0,
) -> dict[str, Any]:
    """:func:`replicate_summary` from ``[{task: (successes, episodes)}, …]``, one dict per seed."""
    import numpy as np

    if not counts:
        raise ValueError("a replicate summary needs at least one seed's evaluation")
    if seeds is not None and len(seeds) != len(counts):
        raise ValueError(f"{len(seeds)} seeds for {len(counts)} evaluations")
    tasks = sorted({t for c in counts for t in c}, key=str)
    k = np.array([[c.get(t, (0, 0))[0] for t in tasks] for c in counts], dtype=np.int64)
    n = np.array([[c.get(t, (0, 0))[1] for t in tasks] for c in counts], dtype=np.int64)
    if (n.sum(axis=1) == 0).any():
        raise ValueError(f"a seed has no episodes: episodes per seed {n.sum(axis=1).tolist()}")
    with np.errstate(invalid="ignore", divide="ignore"):
        p = np.where(n > 0, k / np.maximum(n, 1), np.nan)
        rates = np.nanmean(p, axis=1)
        gen = np.random.default_rng(rng)
        pick = gen.integers(0, len(counts), size=(reps, len(counts)))  # stage 1: seeds
        nn = n[pick]
        kk = k[pick]
        draws = gen.beta(kk + 0.5, nn - kk + 0.5)  # stage 2: each drawn seed's rate per task, from its episodes
        stat = np.nanmean(np.where(nn > 0, draws, np.nan), axis=2).mean(axis=1)
    lo, hi = np.quantile(stat, [(1 - confidence) / 2, (1 + confidence) / 2])
    lo, hi = min(lo, rates.mean()), max(hi, rates.mean())
    ks, ns = int(k.sum()), int(n.sum())
    wlo, whi = wilson_interval(ks, ns)
    return {
        "seeds": list(seeds) if seeds is not None else list(range(len(counts))),
        "rates": [float(r) for r in rates],
        "successes": k.sum(axis=1).tolist(),
        "episodes": n.sum(axis=1).tolist(),
        "mean": float(rates.mean()),
        "min": float(rates.min()),
        "max": float(rates.max()),
        "interval": [float(lo), float(hi)],
        "confidence": confidence,
        "method": REPLICATE_METHOD,
        "reps": reps,
        "pooled": {"successes": ks, "episodes": ns, "rate": ks / ns, "low": wlo, "high": whi},
    }


def replicate_text(summary: dict[str, Any]) -> str:
    """``"40.0 [16.7–63.3] · seeds 20.0 / 40.0 / 60.0 (20.0–60.0) · pooled 12/30 [24.6–57.7]"``:
    mean of the seeds [bootstrap interval over seeds and episodes], each seed's rate (range),
    the pooled episodes [Wilson] (percent)."""
    lo, hi = summary["interval"]
    pooled = summary["pooled"]
    seeds = " / ".join(f"{100 * r:.1f}" for r in summary["rates"])
    return (
        f"{100 * summary['mean']:.1f} [{100 * lo:.1f}–{100 * hi:.1f}] · seeds {seeds} "
        f"({100 * summary['min']:.1f}–{100 * summary['max']:.1f}) · pooled {pooled['successes']}/{pooled['episodes']} "
        f"[{100 * pooled['low']:.1f}–{100 * pooled['high']:.1f}]"
    )


def folder_replicates(
    folders: Sequence[str | Path],
    seeds: Sequence[int] | None = None,
    episodes: int | None = None,
    ignore: Sequence[str] = ("checkpoint",),
) -> dict[str, Any]:
    """:func:`replicate_summary` of evaluation folders, one per training seed (``ivlr-gym eval
    --out`` of each seed's checkpoint), with the folder of each seed under ``folders``.

    They must be one evaluation apart from ``ignore`` (the checkpoint, by default): the same env,
    episodes, policy settings and trace source, and every folder the same finished episodes — a
    seed with fewer episodes, or other ones, would weigh the mean unevenly, so it is refused
    (rerun its ``eval``: it resumes). ``episodes=N`` counts only each task's episodes 0 … N−1
    (the common part of a longer and a shorter evaluation: an episode's outcome does not depend
    on how many follow it).

    Raises:
        FileNotFoundError: a folder, its ``config.json`` or its ``episodes.jsonl`` is missing.
        ValueError: fewer than two folders, a seed list of another length, identities that differ
            beyond ``ignore``, or episode sets that differ.
    """
    paths = [Path(f) for f in folders]
    if len(paths) < 2:
        raise ValueError(f"replicates need two or more evaluation folders (one per training seed), got {len(paths)}")
    twice = [str(p) for i, p in enumerate(paths) if p.resolve() in {q.resolve() for q in paths[:i]}]
    if twice:
        raise ValueError(f"{twice[0]} is given twice; one evaluation folder per training seed")
    if seeds is not None and len(seeds) != len(paths):
        raise ValueError(f"{len(seeds)} seeds for {len(paths)} folders; give one seed per folder, in order")
    if episodes is not None and episodes < 1:
        raise ValueError(f"episodes must be >= 1 (each task's episodes 0 … N−1 count), got {episodes}")
    identities, results = [], []
    for path in paths:
        for name in ("config.json", EPISODES_FILE):
            if not (path / name).is_file():
                raise FileNotFoundError(
                    f"{path} has no {name}: not a finished `ivlr-gym eval --out` folder (a mistyped path?)"
                )
        identity = read_identity(path, "summarise replicate")
        identities.append({k: v for k, v in identity.items() if k not in ignore})
        records = [r for r in read_records(path) if episodes is None or r.episode < episodes]
        results.append(EvalResult(records, identity.get("policy", "policy")))
    for path, identity in zip(paths[1:], identities[1:]):
        diff = identity_differences(identities[0], identity)
        if diff:
            raise ValueError(f"{path} and {paths[0]} are not replicates of one evaluation ({differences_text(diff)})")
    keys = [sorted({r.key for r in res.records}) for res in results]
    for path, k in zip(paths[1:], keys[1:]):
        if k != keys[0]:
            raise ValueError(
                f"{path} has {len(k)} episodes and {paths[0]} {len(keys[0])}, or other ones: finish both "
                "evaluations (`ivlr-gym eval` with the same --out resumes) so every seed counts the same episodes, "
                "or count only the first N of each (--episodes N)"
            )
    summary = replicate_summary(results, seeds)
    summary["folders"] = [str(p) for p in paths]
    summary["first_episodes"] = episodes
    summary["policy"] = results[0].policy_name
    return summary
