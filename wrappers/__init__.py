"""Gymnasium wrappers over ivlr-gym envs: the trace reset hook (stress tests, replanning later)."""

from wrappers.trace import TraceWrapper, find_trace_wrapper, trace_spaces

__all__ = ["TraceWrapper", "find_trace_wrapper", "trace_spaces"]
