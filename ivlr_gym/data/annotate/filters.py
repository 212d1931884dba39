"""Appendix A's filters over VLM stage annotations, with every rejection logged by reason.

The VLM returns one JSON record per stage in the appendix schema
(:data:`ivlr_gym.trace.RECORD_FIELDS`). Annotations are pseudo-supervision, so bad ones are
dropped rather than repaired. Rules, in the order applied:

1. ``invalid_json`` — the text does not parse (a ```json fenced block is accepted; prose
   around un-fenced JSON only with ``FilterConfig.lenient``).
2. ``invalid_schema`` — parses, but fails :func:`ivlr_gym.trace.validate_record`.
3. ``empty_caption`` — blank caption.
4. ``camera_only`` — the caption describes camera motion or background/lighting changes and
   nothing else: it matches a :data:`CAMERA_PATTERNS` phrase and, once those phrases are
   removed, contains none of :data:`ACTION_WORDS`.
5. ``object_not_in_scene`` — a listed object matches no scene object (hallucination).
   Matching is fuzzy (:func:`match_object`): ``"alphabet soup"`` ≈ ``"alphabet_soup_1"``.
6. ``object_not_in_instruction`` — a listed object is in the scene but the instruction does not
   mention it (:func:`mentioned_in`); generic names (:data:`GENERIC_OBJECTS`) are exempt.
7. ``no_task_object`` — no task-relevant object and no spatial relation: the appendix requires
   a gripper-centric caption to also name the task-relevant object or relation.
8. ``duplicate_adjacent`` — same caption (normalised, or ≥ ``duplicate_similarity``), same
   gripper action, relation and objects as the next kept stage, i.e. no state change: the
   two are merged into the later one (whose keyframe_index is kept); the earlier is logged.

Kept records are renumbered ``stage_id = 0..n-1`` (``renumber=True``) so they load with
:meth:`ivlr_gym.trace.Trace.from_records`.
"""

from __future__ import annotations

import json
import logging
import re
from collections import Counter
from dataclasses import dataclass, field
from difflib import SequenceMatcher
from typing import Any, Callable, Iterable, Sequence

from ivlr_gym.errors import TraceFormatError
from ivlr_gym.trace import validate_record

log = logging.getLogger(__name__)

INVALID_JSON = "invalid_json"
INVALID_SCHEMA = "invalid_schema"
EMPTY_CAPTION = "empty_caption"
CAMERA_ONLY = "camera_only"
NOT_IN_SCENE = "object_not_in_scene"
NOT_IN_INSTRUCTION = "object_not_in_instruction"
NO_TASK_OBJECT = "no_task_object"
DUPLICATE = "duplicate_adjacent"
REASONS = (
    INVALID_JSON, INVALID_SCHEMA, EMPTY_CAPTION, CAMERA_ONLY,
    NOT_IN_SCENE, NOT_IN_INSTRUCTION, NO_TASK_OBJECT, DUPLICATE,
)  # fmt: skip

CAMERA_PATTERNS: tuple[str, ...] = (
    r"\b(camera|view|viewpoint|perspective|shot|frame)\s+(\w+\s+)?"
    r"(moves?|moving|pans?|panning|tilts?|tilting|zooms?|zooming|shifts?|shifting|changes?|"
    r"changing|rotates?|rotating|shakes?|shaking|cuts?|switch(es)?|switching)\b",
    r"\b(camera|view)\s+(motion|movement|change|shake|angle)\b",
    r"\bzoom(s|ed|ing)?\s+(in|out)\b",
    r"\b(background|lighting|illumination|shadows?|brightness|exposure|glare|reflections?)\b",
    r"\b(image|frame|scene|picture|video)\s+(\w+\s+)?(is|becomes|gets|goes|turns)?\s*"
    r"(blurry|blurred|dark(er)?|bright(er)?|flicker(s|ing)?|static|unchanged|still)\b",
    r"\bnothing\s+(happens|changes|moves)\b",
    r"\bno\s+(visible\s+)?(change|motion|movement|action|progress)\b",
)
"""Phrases that describe the camera, background or lighting rather than the task."""

ACTION_WORDS: tuple[str, ...] = (
    "grasp", "grab", "pick", "lift", "raise", "place", "put", "set", "drop", "release",
    "push", "pull", "slide", "open", "close", "turn", "twist", "press", "insert", "stack",
    "pour", "move", "carry", "transport", "reach", "approach", "hold", "rotate", "flip",
    "align", "plug", "hang", "wipe", "fold", "knock", "scoop",
)  # fmt: skip
"""Words that show an object interaction (matched on word starts: "grasps", "placed")."""

GENERIC_OBJECTS: tuple[str, ...] = (
    "gripper", "robot", "robot arm", "arm", "hand", "end effector", "fingers", "table",
    "tabletop", "surface", "floor", "counter", "workspace",
)  # fmt: skip
"""Names that need neither a scene match nor an instruction mention."""

_STOP = {"the", "a", "an", "of", "to", "and", "with", "on", "in", "at", "its", "it", "this", "that"}


@dataclass
class FilterConfig:
    """Settings of :func:`apply_filters`."""

    object_similarity: float = 0.8
    """difflib ratio from which two normalised names (or instruction words) are the same (typos)."""
    duplicate_similarity: float = 0.9
    """difflib ratio above which two adjacent captions count as the same caption."""
    require_task_object: bool = True
    """Rule 7: a stage must name a task-relevant object or a spatial relation."""
    check_instruction: bool = True
    """Rule 6: every non-generic object must be mentioned by the instruction."""
    lenient: bool = False
    """Also accept JSON wrapped in prose without code fences (outermost {...} / [...])."""
    renumber: bool = True
    camera_patterns: tuple[str, ...] = CAMERA_PATTERNS
    action_words: tuple[str, ...] = ACTION_WORDS
    generic_objects: tuple[str, ...] = GENERIC_OBJECTS

    def __post_init__(self) -> None:
        for name in ("object_similarity", "duplicate_similarity"):
            value = getattr(self, name)
            if not 0.0 < value <= 1.0:
                raise ValueError(f"FilterConfig.{name} must be in (0, 1], got {value}")


@dataclass
class FilterReport:
    """What :func:`apply_filters` kept and why it rejected the rest."""

    total: int = 0
    kept: int = 0
    counts: Counter = field(default_factory=Counter)
    """Rejections per reason."""
    rejected: list[tuple[int | None, str]] = field(default_factory=list)
    """(stage_id, reason) per rejection; stage_id is None when the text did not parse."""
    details: list[str] = field(default_factory=list)
    """One human-readable line per rejection, aligned with ``rejected``."""

    def reject(self, stage_id: int | None, reason: str, detail: str = "") -> None:
        self.counts[reason] += 1
        self.rejected.append((stage_id, reason))
        line = f"stage {stage_id}: {reason}" + (f" ({detail})" if detail else "")
        self.details.append(line)
        log.info("rejected %s", line)

    def summary(self) -> str:
        reasons = ", ".join(f"{r}={self.counts[r]}" for r in REASONS if self.counts[r])
        return f"kept {self.kept}/{self.total} stages" + (f"; rejected: {reasons}" if reasons else "")


# ---- parsing ------------------------------------------------------------------------------
_FENCE = re.compile(r"```[ \t]*(?:json|JSON)?[ \t]*\n?(.*?)```", re.DOTALL)


def parse_records(text: str, lenient: bool = False) -> list[dict[str, Any]]:
    """Parse VLM output into records: a JSON object or list, bare or in ``` fences.

    Raises:
        TraceFormatError: nothing in ``text`` parses as JSON objects.
    """
    candidates = [text.strip()] + [m.group(1).strip() for m in _FENCE.finditer(text)]
    if lenient:
        for open_, close in (("[", "]"), ("{", "}")):
            i, j = text.find(open_), text.rfind(close)
            if 0 <= i < j:
                candidates.append(text[i : j + 1])
    for candidate in candidates:
        try:
            value = json.loads(candidate)
        except json.JSONDecodeError:
            continue
        items = value if isinstance(value, list) else [value]
        if items and all(isinstance(v, dict) for v in items):
            return items
    snippet = text.strip().replace("\n", " ")[:80]
    raise TraceFormatError(f"VLM output is not a JSON record or list of records: {snippet!r}")


# ---- name matching ------------------------------------------------------------------------
def normalize_name(name: str) -> str:
    """``"Alphabet_Soup_1"`` → ``"alphabet soup"``: lower case, separators to spaces,
    instance numbers, articles and plural ``s`` removed."""
    text = re.sub(r"[_\-./]+", " ", str(name).lower())
    text = re.sub(r"[^a-z0-9 ]+", " ", text)
    return " ".join(_stem(w) for w in text.split() if w not in _STOP and not w.isdigit())


def _stem(word: str) -> str:
    if len(word) > 4 and word.endswith("es") and word[-3] in "sxz":
        return word[:-2]
    if len(word) > 3 and word.endswith("s") and not word.endswith("ss"):
        return word[:-1]
    return word


def _similar(a: str, b: str) -> float:
    return SequenceMatcher(None, a, b).ratio()


def match_object(name: str, scene_objects: Iterable[str], similarity: float = 0.8) -> str | None:
    """The scene object that ``name`` refers to, or None.

    Same object when the normalised names are equal, one's words contain the other's
    (``"black bowl"`` ⊂ ``"akita black bowl"``), or the difflib ratio is ≥ ``similarity``.
    """
    n = normalize_name(name)
    if not n:
        return None
    words = set(n.split())
    best, best_score = None, 0.0
    for obj in scene_objects:
        s = normalize_name(obj)
        if not s:
            continue
        if s == n:
            return obj
        s_words = set(s.split())
        score = 0.99 if words <= s_words or s_words <= words else _similar(n, s)
        if score > best_score:
            best, best_score = obj, score
    return best if best_score >= similarity else None


def mentioned_in(name: str, instruction: str, similarity: float = 0.8) -> bool:
    """Whether the instruction mentions the object: its head noun (last word) and at least
    half of its words occur in the instruction (fuzzy per word, for typos/inflection)."""
    words = normalize_name(name).split()
    if not words:
        return False
    vocab = set(normalize_name(instruction).split())

    def hit(w: str) -> bool:
        return w in vocab or any(_similar(w, v) >= similarity for v in vocab)

    return hit(words[-1]) and sum(hit(w) for w in words) >= len(words) / 2


def _is_generic(name: str, generic: Sequence[str]) -> bool:
    n = normalize_name(name)
    return n in {normalize_name(g) for g in generic}


# ---- rules --------------------------------------------------------------------------------
def camera_only(caption: str, config: FilterConfig | None = None) -> bool:
    """Rule 4: the caption is about the camera/background and shows no object interaction."""
    cfg = config or FilterConfig()
    text = caption.lower()
    stripped, hits = text, 0
    for pattern in cfg.camera_patterns:
        stripped, n = re.subn(pattern, " ", stripped)
        hits += n
    if not hits:
        return False
    return not any(re.search(rf"\b{re.escape(w)}", stripped) for w in cfg.action_words)


def _norm_caption(caption: str) -> str:
    return " ".join(re.sub(r"[^a-z0-9 ]+", " ", caption.lower()).split())


def _same_stage(a: dict[str, Any], b: dict[str, Any], cfg: FilterConfig) -> bool:
    ca, cb = _norm_caption(a["caption"]), _norm_caption(b["caption"])
    if ca != cb and _similar(ca, cb) < cfg.duplicate_similarity:
        return False
    same = lambda k: _norm_caption(str(a[k])) == _norm_caption(str(b[k]))  # noqa: E731
    objects = lambda r: sorted(normalize_name(o) for o in r["objects"])  # noqa: E731
    return same("gripper_action") and same("spatial_relation") and objects(a) == objects(b)


def apply_filters(
    raw_records_or_texts: str | Sequence[dict[str, Any] | str],
    scene_objects: Sequence[str] | None,
    instruction: str,
    config: FilterConfig | None = None,
    state_changed: Callable[[dict[str, Any], dict[str, Any]], bool] | None = None,
) -> tuple[list[dict[str, Any]], FilterReport]:
    """Filter VLM stage annotations of one demonstration (Appendix A).

    Args:
        raw_records_or_texts: records (dicts) and/or raw VLM texts, each text holding one
            record or a list of records, in stage order; or one text with all of them.
        scene_objects: object names in the scene (e.g. LIBERO ``alphabet_soup_1``); None
            skips rule 5 (say so: without names hallucinated objects pass).
        instruction: the task instruction (rules 6 and 7).
        config: thresholds and pattern lists.
        state_changed: optional ``(earlier, later) -> bool``; True keeps two otherwise
            identical adjacent stages (e.g. a privileged-state diff between keyframes).

    Returns:
        The kept records (copies, renumbered) and a :class:`FilterReport`.

    Example:
        >>> kept, report = apply_filters(
        ...     ['{"stage_id": 0, "caption": "grasp the soup", "objects": ["alphabet soup"],'
        ...      ' "gripper_action": "close", "spatial_relation": "", "keyframe_index": 40}',
        ...      "not json"],
        ...     scene_objects=["alphabet_soup_1", "basket_1"],
        ...     instruction="put the alphabet soup in the basket")
        >>> report.summary()
        'kept 1/2 stages; rejected: invalid_json=1'
    """
    cfg = config or FilterConfig()
    if not isinstance(instruction, str) or not instruction.strip():
        raise ValueError(
            f"apply_filters needs the task instruction (got {instruction!r}); it decides which "
            "objects are task-relevant"
        )
    raw = raw_records_or_texts
    items = [raw] if isinstance(raw, str) else list(raw)
    report = FilterReport()
    candidates: list[dict[str, Any]] = []
    for position, item in enumerate(items):
        if isinstance(item, str):
            try:
                parsed = parse_records(item, lenient=cfg.lenient)
            except TraceFormatError as exc:
                report.total += 1
                report.reject(None, INVALID_JSON, f"item {position}: {exc}")
                continue
        else:
            parsed = [item]
        for record in parsed:
            report.total += 1
            stage_id = record.get("stage_id") if isinstance(record, dict) else None
            stage_id = stage_id if isinstance(stage_id, int) and not isinstance(stage_id, bool) else None
            try:
                validate_record(record, where=f"item {position}")
            except TraceFormatError as exc:
                report.reject(stage_id, INVALID_SCHEMA, str(exc))
                continue
            reason = _check_record(record, scene_objects, instruction, cfg)
            if reason is not None:
                report.reject(stage_id, *reason)
                continue
            candidates.append(dict(record, objects=list(record["objects"])))

    kept: list[dict[str, Any]] = []
    for record in candidates:
        if (
            kept
            and _same_stage(kept[-1], record, cfg)
            and not (state_changed is not None and state_changed(kept[-1], record))
        ):
            earlier = kept.pop()
            if record["keyframe_index"] is None:
                record["keyframe_index"] = earlier["keyframe_index"]
            report.reject(earlier["stage_id"], DUPLICATE, f"same as stage {record['stage_id']}; merged into it")
        kept.append(record)
    if cfg.renumber:
        for i, record in enumerate(kept):
            record["stage_id"] = i
    report.kept = len(kept)
    return kept, report


def _check_record(
    record: dict[str, Any],
    scene_objects: Sequence[str] | None,
    instruction: str,
    cfg: FilterConfig,
) -> tuple[str, str] | None:
    caption = record["caption"]
    if not caption.strip():
        return EMPTY_CAPTION, ""
    if camera_only(caption, cfg):
        return CAMERA_ONLY, repr(caption)
    relevant = 0
    for obj in record["objects"]:
        if _is_generic(obj, cfg.generic_objects):
            continue
        if scene_objects is not None and match_object(obj, scene_objects, cfg.object_similarity) is None:
            return NOT_IN_SCENE, f"{obj!r} matches none of {list(scene_objects)}"
        if mentioned_in(obj, instruction, cfg.object_similarity):
            relevant += 1
        elif cfg.check_instruction:
            return NOT_IN_INSTRUCTION, f"{obj!r} is not mentioned in {instruction!r}"
    if cfg.require_task_object and not relevant and not record["spatial_relation"].strip():
        return NO_TASK_OBJECT, f"objects {record['objects']} name no object of {instruction!r}"
    return None
