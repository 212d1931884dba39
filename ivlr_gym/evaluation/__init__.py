"""Evaluation on the suites' official protocols (see ``runner.evaluate``)."""

from ivlr_gym.evaluation.results import (
    EpisodeRecord,
    EvalResult,
    comparison_table,
    merge_results,
    read_records,
    wilson_interval,
)
from ivlr_gym.evaluation.runner import EvaluationError, evaluate, parse_shard

__all__ = [
    "EpisodeRecord",
    "EvalResult",
    "EvaluationError",
    "comparison_table",
    "evaluate",
    "merge_results",
    "parse_shard",
    "read_records",
    "wilson_interval",
]
