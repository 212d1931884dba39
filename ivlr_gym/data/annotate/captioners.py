"""Stage captioners: one appendix JSON record per UVD segment of a demonstration.

A captioner turns a demo and its segments into records
``{stage_id, caption, objects, gripper_action, spatial_relation, keyframe_index}``
(:data:`ivlr_gym.trace.RECORD_FIELDS`), or raw texts that :func:`ivlr_gym.data.annotate.filters.apply_filters`
parses. :class:`PrivilegedStateCaptioner` is the default for simulated demos: it reads the
per-step privileged state that :mod:`ivlr_gym.data.collect.collect` records, so its captions are
correct by construction (up to the thresholds below) and serve as the oracle a VLM annotator
is compared against. The VLM annotator itself is :class:`ivlr_gym.data.annotate.vlm_captioner.VLMCaptioner`
(``make_captioner("vlm", model_path=DIR)``, ``--captioner vlm --vlm-path DIR``).

How a segment is described (frames ``first..last`` inclusive):

* **held object** per frame: the task's grasp flag from ``evaluate()`` where it names the
  object (``is_cubeA_grasped`` → cubeA; ``is_grasped``/``is_obj_grasped`` → the task's main
  object), otherwise the object within ``grasp_distance`` of the TCP while the fingers are
  closed on something (:attr:`PrivilegedCaptionerConfig.closed_width`) and it moves with the TCP;
* **events**: the held object at the segment's start vs. during/after it — grasp (none → X),
  release (X → none), carry (X throughout), or none (reach / push);
* **moved object**: the object displaced most (> ``move_threshold``) over the segment;
* **relation** it ends in, from relative position: "on top of" (xy within
  ``on_xy`` and z above by 0.5–1.5 object heights), "above" (xy close, higher), "next to"
  (xy within ``next_xy``, same height), "inside" for containers (bin) and "at" for goal
  markers; "lifted" when it only went up.

Names are readable ones from :data:`OBJECT_NAMES` (ManiSkill's docstrings give the colours:
StackCube's cubeA is red and cubeB green), so records pass the filters' scene and instruction
checks; actors missing from the table are named from their id (``peg_0`` → "peg").
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, Sequence

import numpy as np

from ivlr_gym.entry_points import load_entry_point
from ivlr_gym.trace import validate_record

if TYPE_CHECKING:
    from ivlr_gym.data.io.demo import Demo

STATIC_ACTORS = ("table-workspace", "ground", "table")
"""Actors that are scenery, never task objects."""

OBJECT_NAMES: dict[str, dict[str, str]] = {
    "StackCube-v1": {"cubeA": "red cube", "cubeB": "green cube"},
    "StackPyramid-v1": {"cubeA": "red cube", "cubeB": "green cube", "cubeC": "blue cube"},
    "PickCube-v1": {"cube": "red cube", "goal_site": "green goal position"},
    "PushCube-v1": {"cube": "cube", "goal_region": "target region"},
    "PullCube-v1": {"cube": "cube", "goal_region": "target region"},
    "PlugCharger-v1": {"charger": "charger", "receptacle": "receptacle"},
    "PegInsertionSide-v1": {"peg_0": "peg", "box_with_hole_0": "box"},
    "LiftPegUpright-v1": {"peg": "peg"},
    "PullCubeTool-v1": {"cube": "cube", "l_shape_tool": "L-shaped tool"},
    "PlaceSphere-v1": {"sphere": "sphere", "bin": "bin"},
}
"""ManiSkill task id → actor name → readable name (used in captions and the scene list)."""

LIBERO_NAMES: dict[str, str] = {
    "akita_black_bowl": "black bowl",
    "porcelain_mug": "white mug",
    "white_yellow_mug": "yellow and white mug",
    "red_coffee_mug": "red mug",
    "glazed_rim_porcelain_ramekin": "ramekin",
    "black_book": "book",
    "yellow_book": "yellow book",
    "desk_caddy": "caddy",
    "flat_stove": "stove",
    "white_cabinet": "cabinet",
    "cookies": "cookie box",
    "new_salad_dressing": "salad dressing",
}
"""LIBERO object name without its ``_<k>`` suffix → the words LIBERO's instructions use
(others read as the name with spaces: ``alphabet_soup_1`` → "alphabet soup")."""

FIXTURE_VERBS = {"close": "close", "open": "open", "turnon": "turn on", "turnoff": "turn off"}
"""BDDL goal predicates on fixtures (LIBERO) → the verb of the stage that makes them true."""

MAIN_OBJECT = {
    "PickCube-v1": "cube",
    "PlaceSphere-v1": "sphere",
    "LiftPegUpright-v1": "peg",
    "PushCube-v1": "cube",
    "PullCube-v1": "cube",
}
"""Task → the actor that an unnamed grasp flag (``is_grasped``, ``is_obj_grasped``) refers to."""

MARKERS = ("goal_site", "goal_region")
"""Actors that are goal markers (not physical): relation "at", never grasped or moved."""
CONTAINERS = ("bin", "box_with_hole", "receptacle", "basket", "desk_caddy", "microwave", "white_cabinet")
"""Actors (names without a ``_<k>`` suffix) an object ends up "inside" / "into"."""


def is_container(actor: str) -> bool:
    return re.sub(r"_\d+$", "", actor) in CONTAINERS


GOAL_RELATIONS = {"on": "on top of", "in": "inside"}
"""BDDL goal predicate → the relation words of a caption."""


class Captioner(Protocol):
    """Anything that describes a demo's stages in the appendix schema."""

    name: str

    def scene_objects(self, demo: "Demo") -> list[str] | None:
        """Object names of the scene, for the filters' hallucination check (None: unknown)."""
        ...

    def caption(
        self, demo: "Demo", segments: Sequence[tuple[int, int]], frames: np.ndarray
    ) -> list[dict[str, Any] | str]:
        """One record (or raw text holding records) per segment, in order."""
        ...


def backend_task(env_id: str) -> str:
    """``IVLR-ManiSkill-StackCube-v0`` → ``StackCube-v1``; other ids unchanged."""
    m = re.match(r"^IVLR-ManiSkill-(\w+)-v\d+$", env_id or "")
    return f"{m.group(1)}-v1" if m else env_id


def readable(actor: str, task: str = "") -> str:
    """Readable name of ``actor`` in ``task`` (table, else the id without numbers/underscores)."""
    table = OBJECT_NAMES.get(backend_task(task), {})
    if actor in table:
        return table[actor]
    if (task or "").startswith("IVLR-Libero"):
        base = re.sub(r"_\d+$", "", actor)
        region = re.match(
            r"^(?:(?:main|living_room|kitchen|study|coffee)_table_|floor_)?(.+?)_region$",
            re.sub(r"_\d+(?=_)", "", base),
        )
        if region:  # a BDDL site region: "living_room_table_plate_right_region" → "right of the plate"
            side = re.match(r"^(.+)_(left|right|front|back)$", region.group(1))
            words = region.group(1).replace("_", " ")
            return f"{side.group(2)} of the {side.group(1).replace('_', ' ')}" if side else f"{words} area"
        return LIBERO_NAMES.get(base, base.replace("_", " "))
    words = [w for w in re.split(r"[_\-]+", re.sub(r"([a-z])([A-Z])", r"\1 \2", actor)) if w and not w.isdigit()]
    return " ".join(words).lower() or actor


@dataclass
class PrivilegedCaptionerConfig:
    """Thresholds (metres) of :class:`PrivilegedStateCaptioner`."""

    move_threshold: float = 0.01
    """An object moved in a segment if it was displaced more than this."""
    grasp_distance: float = 0.05
    """Fallback grasp test (no grasp flag): object centre within this of the TCP ..."""
    closed_width: float = 0.075
    """... and the two finger joints sum to less than this (Panda open ≈ 0.08) ..."""
    lifted_by: float = 0.008
    """... and the object is this much above the lowest height it had in the demo."""
    on_xy: float = 0.025
    """'on top of': horizontal centre distance below this ..."""
    on_dz: tuple[float, float] = (0.015, 0.08)
    """... and height above the other object within this range."""
    next_xy: float = 0.09
    """'next to': horizontal distance below this at about the same height."""
    same_z: float = 0.015
    lift: float = 0.03
    """'lifted': risen more than this without another relation."""


@dataclass
class _Track:
    name: str
    pos: np.ndarray  # (L, 3)


class PrivilegedStateCaptioner:
    """Captions from privileged state (object poses, grasp flags); see the module docstring."""

    name = "privileged-state"

    def __init__(self, config: PrivilegedCaptionerConfig | None = None, names: dict[str, str] | None = None):
        self.config = config or PrivilegedCaptionerConfig()
        self.names = dict(names or {})
        """Extra actor → readable name overrides (take precedence over :data:`OBJECT_NAMES`)."""

    # ---- scene ----------------------------------------------------------------------------
    def _name(self, actor: str, demo: "Demo") -> str:
        return self.names.get(actor) or readable(actor, demo.env_id)

    @staticmethod
    def actors(demo: "Demo") -> list[str]:
        """Task actors with recorded positions (scenery excluded), in file order."""
        out = []
        for key in demo.privileged:
            m = re.match(r"^objects/(.+)/pos$", key)
            if m and m.group(1) not in STATIC_ACTORS:
                out.append(m.group(1))
        return out

    def scene_objects(self, demo: "Demo") -> list[str]:
        return [self._name(a, demo) for a in self.actors(demo)]

    # ---- per-frame state ------------------------------------------------------------------
    def _tracks(self, demo: "Demo") -> dict[str, _Track]:
        if "tcp_pos" not in demo.privileged or not self.actors(demo):
            raise ValueError(
                f"demo {demo.demo_id!r} has no privileged object poses (privileged keys: "
                f"{sorted(demo.privileged)[:8]}); PrivilegedStateCaptioner needs demos recorded by "
                "ivlr_gym.data.collect.collect (objects/<name>/pos, tcp_pos); use a VLM captioner otherwise"
            )
        return {a: _Track(a, np.asarray(demo.privileged[f"objects/{a}/pos"], np.float64)) for a in self.actors(demo)}

    def held(self, demo: "Demo") -> list[str | None]:
        """The actor held at every privileged step (None: nothing)."""
        tracks = self._tracks(demo)
        tcp = np.asarray(demo.privileged["tcp_pos"], np.float64)
        length = len(tcp)
        task = backend_task(demo.env_id)
        flags: dict[str, np.ndarray] = {}
        for key, value in demo.privileged.items():
            m = re.match(r"^evaluate/is_(?:(\w+?)_)?grasped$", key)
            if not m:
                continue
            who = m.group(1) or ""
            actor = who if who in tracks else MAIN_OBJECT.get(task) if who in ("", "obj") else None
            if actor in tracks and len(value) == length:
                flags[actor] = np.asarray(value).astype(bool).reshape(length, -1)[:, 0]
        fingers = None
        if "gripper_states" in demo.obs and len(demo.obs["gripper_states"]) == length:
            fingers = np.asarray(demo.obs["gripper_states"], np.float64).sum(axis=1)
        elif "qpos" in demo.privileged:
            fingers = np.asarray(demo.privileged["qpos"], np.float64)[:, -2:].sum(axis=1)
        out: list[str | None] = []
        for t in range(length):
            holder = None
            for actor, flag in flags.items():
                if flag[t]:
                    holder = actor
                    break
            if holder is None and not flags and fingers is not None and fingers[t] < self.config.closed_width:
                best = min(
                    (a for a in tracks if a not in MARKERS),
                    key=lambda a: np.linalg.norm(tracks[a].pos[t] - tcp[t]),
                    default=None,
                )
                if best is not None and np.linalg.norm(tracks[best].pos[t] - tcp[t]) < self.config.grasp_distance:
                    holder = best
            out.append(holder)
        return out if flags else self._lifted_runs(out, tracks)

    def _lifted_runs(self, held: list[str | None], tracks: dict[str, _Track]) -> list[str | None]:
        """Keep a fallback "held" run only if the object leaves its support during it: a closed
        gripper pushing an object, or closed on nothing next to one, holds nothing."""
        rest_z = {a: float(tr.pos[:, 2].min()) for a, tr in tracks.items()}
        out = list(held)
        t = 0
        while t < len(out):
            actor, end = out[t], t
            while end < len(out) and out[end] == actor:
                end += 1
            if actor is not None and not any(
                tracks[actor].pos[i][2] > rest_z[actor] + self.config.lifted_by for i in range(t, end)
            ):
                out[t:end] = [None] * (end - t)
            t = end
        return out

    def grasp_events(self, demo: "Demo") -> list[tuple[int, str, str]]:
        """(frame, "grasp"|"release", actor) where the held object changes."""
        held = self.held(demo)
        events = []
        for t in range(1, len(held)):
            if held[t] != held[t - 1]:
                if held[t - 1] is not None:
                    events.append((t, "release", held[t - 1]))
                if held[t] is not None:
                    events.append((t, "grasp", held[t]))
        return events

    # ---- relations ------------------------------------------------------------------------
    @staticmethod
    def _goal_relation(demo: "Demo", actor: str, t: int, tracks: dict[str, _Track]) -> tuple[str, str | None] | None:
        """The relation a simulator goal predicate that holds at ``t`` states for ``actor``
        (LIBERO demos record ``goal/<k>`` with the BDDL predicates in the metadata): exact where
        the geometric rules below only guess. A region target names its owner object
        (``basket_1_contain_region`` → ``basket_1``), or the region itself."""
        for k, pred in enumerate(demo.metadata.get("goal_predicates") or []):
            flag = demo.privileged.get(f"goal/{k}")
            if len(pred) != 3 or pred[1] != actor or flag is None or t >= len(flag) or not bool(flag[t]):
                continue
            head, target = str(pred[0]).lower(), str(pred[2])
            if head not in GOAL_RELATIONS:
                continue
            owner = max((a for a in tracks if target == a or target.startswith(a + "_")), key=len, default=None)
            return (GOAL_RELATIONS[head], owner) if owner else ("at", target)
        return None

    def _goal_event(self, demo: "Demo", start: int, end: int) -> tuple[str, str] | None:
        """A fixture goal (``close``/``open``/``turnon``/``turnoff`` of a drawer, door or knob)
        that becomes true during the segment: (verb, readable thing), e.g. ("close", "bottom
        drawer of the cabinet"); None if none does."""
        for k, pred in enumerate(demo.metadata.get("goal_predicates") or []):
            flag = demo.privileged.get(f"goal/{k}")
            head = str(pred[0]).lower() if pred else ""
            if len(pred) != 2 or head not in FIXTURE_VERBS or flag is None or end >= len(flag):
                continue
            if bool(flag[end]) and not bool(flag[start]):
                target = str(pred[1])
                level = re.match(r"^(.+?)_(top|middle|bottom)_region$", target)
                thing = f"{level.group(2)} drawer of the {self._name(level.group(1), demo)}" if level else None
                return FIXTURE_VERBS[head], thing or self._name(target, demo)
        return None

    def relation(
        self, demo: "Demo", actor: str, t: int, tracks: dict[str, _Track] | None = None
    ) -> tuple[str, str | None]:
        """(relation words, other actor) that ``actor`` is in at step ``t``; ("", None) if none."""
        cfg = self.config
        tracks = tracks or self._tracks(demo)
        goal = self._goal_relation(demo, actor, t, tracks)
        if goal is not None:
            return goal
        p = tracks[actor].pos[t]
        best: tuple[float, str, str | None] = (np.inf, "", None)
        for other, track in tracks.items():
            if other == actor:
                continue
            q = track.pos[t]
            dxy = float(np.linalg.norm(p[:2] - q[:2]))
            dz = float(p[2] - q[2])
            if other in MARKERS:
                rel = "at" if np.linalg.norm(p - q) < 0.03 or (dxy < 0.03 and other == "goal_region") else ""
            elif is_container(other):
                rel = "inside" if dxy < 0.08 and -0.02 < dz < 0.15 else ""
            elif dxy < cfg.on_xy and cfg.on_dz[0] < dz < cfg.on_dz[1]:
                rel = "on top of"
            elif dxy < cfg.on_xy * 2 and dz >= cfg.on_dz[0]:
                rel = "above"
            elif dxy < cfg.next_xy and abs(dz) < cfg.same_z:
                rel = "next to"
            else:
                rel = ""
            if rel and dxy < best[0]:
                best = (dxy, rel, other)
        return best[1], best[2]

    # ---- captions -------------------------------------------------------------------------
    def caption(
        self, demo: "Demo", segments: Sequence[tuple[int, int]], frames: np.ndarray | None = None
    ) -> list[dict[str, Any]]:
        tracks = self._tracks(demo)
        held = self.held(demo)
        tcp = np.asarray(demo.privileged["tcp_pos"], np.float64)
        length = len(held)
        records = []
        for stage_id, (first, last) in enumerate(segments):
            first, last = max(0, int(first)), min(int(last), length - 1)
            start = max(first - 1, 0)  # the state the segment starts from
            records.append(self._describe(demo, stage_id, start, last, held, tracks, tcp))
        for r in records:
            validate_record(r, where=f"{self.name} record")
        return records

    def _describe(
        self,
        demo: "Demo",
        stage_id: int,
        start: int,
        end: int,
        held: list[str | None],
        tracks: dict[str, _Track],
        tcp: np.ndarray,
    ) -> dict[str, Any]:
        cfg = self.config
        name = lambda a: self._name(a, demo)  # noqa: E731
        window = held[start : end + 1]
        grasped = [a for i, a in enumerate(window[1:], 1) if a is not None and window[i - 1] != a]
        released = [
            window[i - 1] for i, a in enumerate(window[1:], 1) if window[i - 1] is not None and a != window[i - 1]
        ]
        moves = {a: float(np.linalg.norm(tr.pos[end] - tr.pos[start])) for a, tr in tracks.items() if a not in MARKERS}
        moved = max(moves, key=moves.get) if moves else None
        if moved is not None and moves[moved] < cfg.move_threshold:
            moved = None
        subject = (released or grasped or [window[-1]] or [None])[-1] or moved
        relation, other = ("", None)
        if subject is not None:
            relation, other = self.relation(demo, subject, end, tracks)
        rel_text = f"{name(subject)} {relation} {name(other)}" if relation and other else ""
        lifted = subject is not None and tracks[subject].pos[end][2] - tracks[subject].pos[start][2] > cfg.lift
        objects = [name(a) for a in (subject, other) if a is not None and a in tracks]  # regions are no objects

        event = self._goal_event(demo, start, end)
        if event is not None and not (released or grasped):
            verb, thing = event
            return {
                "stage_id": stage_id,
                "caption": f"{verb} the {thing}",
                "objects": [thing],
                "gripper_action": "none",
                "spatial_relation": "",
                "keyframe_index": int(end),
            }
        if released:
            x = name(released[-1])
            verb = f"pick up the {x} and place it" if grasped and grasped[0] == released[-1] else f"place the {x}"
            caption = f"{verb} {relation} the {name(other)}" if rel_text else f"release the {x}"
            action = "close, open" if grasped else "open"
        elif grasped:
            x = name(grasped[-1])
            caption = f"grasp the {x}" + (" and lift it" if lifted else "")
            if relation in ("above", "on top of", "inside", "at"):
                caption += f" {relation} the {name(other)}"
            else:  # the object still rests where it started: its neighbours are not the stage
                rel_text, objects = "", [x]
            action = "close"
        elif window[-1] is not None:
            x = name(window[-1])
            if rel_text:
                caption = f"move the {x} {relation} the {name(other)}"
            else:
                caption = f"lift the {x}" if lifted else f"move the {x}"
            action = "hold"
        elif moved is not None:
            caption = f"push the {name(moved)}" + (f" {relation} the {name(other)}" if rel_text else "")
            action = "none"
        else:
            near = min(
                (a for a in tracks if a not in MARKERS),
                key=lambda a: np.linalg.norm(tracks[a].pos[end] - tcp[end]),
                default=None,
            )
            closer = near is not None and (
                np.linalg.norm(tracks[near].pos[end] - tcp[end]) < np.linalg.norm(tracks[near].pos[start] - tcp[start])
            )
            if closer:
                caption = f"move the gripper to the {name(near)}"
            elif near is not None:
                caption = f"move the gripper away from the {name(near)}"
            else:
                caption = "move the gripper"
            objects = [name(near)] if near is not None else []
            rel_text = ""
            action = "none"
        if event is not None:  # a pick-and-place stage that also shut (or opened) something
            caption += f" and {event[0]} the {event[1]}"
            objects.append(event[1])
        return {
            "stage_id": stage_id,
            "caption": caption,
            "objects": list(dict.fromkeys(objects)),
            "gripper_action": action,
            "spatial_relation": rel_text,
            "keyframe_index": int(end),
        }


CAPTIONERS: dict[str, Any] = {
    "privileged": PrivilegedStateCaptioner,
    "vlm": "ivlr_gym.data.annotate.vlm_captioner:make_vlm_captioner",
}
"""Captioner names for the CLI (``--captioner``) → factory taking the captioner's options, or
its ``"module:attr"`` entry point, imported only when asked for (the VLM annotator's module
builds on this one, so this one names it instead of importing it)."""


def make_captioner(name_or_obj: str | Captioner | None, **options: Any) -> Captioner:
    """A captioner from a name in :data:`CAPTIONERS`, an instance, or None (the default).

    ``options`` go to the factory (``make_captioner("vlm", model_path=DIR)``); a name may carry
    the model folder after a colon: ``"vlm:/models/Qwen2.5-VL-7B-Instruct"``.
    """
    if name_or_obj is None:
        name_or_obj = "privileged"
    if not isinstance(name_or_obj, str):
        if options:
            raise TypeError(f"captioner options {sorted(options)} only apply to a captioner name")
        return name_or_obj
    name, _, arg = name_or_obj.partition(":")
    if name not in CAPTIONERS:
        raise ValueError(f"unknown captioner {name_or_obj!r}; known: {sorted(CAPTIONERS)}")
    if arg:
        if options.get("model_path"):
            raise ValueError(f"captioner {name_or_obj!r} names a model folder and model_path is given too")
        options["model_path"] = arg
    return load_entry_point(CAPTIONERS[name])(**options)
