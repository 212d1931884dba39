"""Evaluation on the suites' official protocols (see ``runner.evaluate``, ``config.EvalConfig``)."""

from ivlr_gym.evaluation.config import EvalConfig, StressTest, parse_shard
from ivlr_gym.evaluation.fidelity import TraceFidelity, score_trace
from ivlr_gym.evaluation.results import (
    EpisodeRecord,
    EvalResult,
    comparison_table,
    merge_results,
    read_records,
    wilson_interval,
)
from ivlr_gym.evaluation.runner import EvaluationError, evaluate
from ivlr_gym.evaluation.scoring import TraceScores, score_traces

__all__ = [
    "EpisodeRecord",
    "EvalConfig",
    "EvalResult",
    "EvaluationError",
    "comparison_table",
    "evaluate",
    "merge_results",
    "parse_shard",
    "read_records",
    "score_trace",
    "score_traces",
    "StressTest",
    "TraceFidelity",
    "TraceScores",
    "wilson_interval",
]
