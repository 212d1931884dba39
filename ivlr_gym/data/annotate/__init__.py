"""Pseudo-traces from demos (paper §3.4, Appendix A): stage boundaries, captions, filters.

* :mod:`~ivlr_gym.data.annotate.embedders` — frame embedders for UVD;
* :mod:`~ivlr_gym.data.annotate.uvd` — the Universal Visual Decomposer: stage boundaries and keyframes;
* :mod:`~ivlr_gym.data.annotate.captioners` — stage records from the simulator's privileged state;
* :mod:`~ivlr_gym.data.annotate.vlm_captioner` — stage records from a local vision-language model;
* :mod:`~ivlr_gym.data.annotate.filters` — Appendix A's rejection rules for stage records;
* :mod:`~ivlr_gym.data.annotate.pseudotrace` — demo → UVD → captions → filters → ``traces.jsonl``.
"""
