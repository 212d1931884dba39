"""Gymnasium wrappers over ivlr-gym envs: the trace reset hook and the stress tests."""

from wrappers.stress import EEPerturbation, ForeignTrace, StaleTrace, StressSpec, TraceMask
from wrappers.trace import TraceWrapper, find_trace_wrapper, trace_spaces

__all__ = [
    "EEPerturbation",
    "ForeignTrace",
    "StaleTrace",
    "StressSpec",
    "TraceMask",
    "TraceWrapper",
    "find_trace_wrapper",
    "trace_spaces",
]
