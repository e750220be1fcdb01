"""The released assistant answer (curious-vla-formats §1.5): one strict JSON object, keys in order.

``{"critical_objects": {12 classes: "yes" | "no"}, "explanation": str, "meta_behaviour": {"speed", "command"},
"future_trajectory": "[PT, (z, z, z) x 8]"}`` serialized with default ``json.dumps`` separators on one line.
``future_trajectory`` holds per-step z-scores (:mod:`fte_pipeline.scene.trajectory_text`); the export stage
re-renders it with the run's statistics.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from fte_pipeline.cot.vocab import ANSWER_KEYS, CRITICAL_OBJECT_CLASSES, META_COMMANDS, META_KEYS, NO, SPEEDS, YES
from fte_pipeline.scene.trajectory_text import TRAJECTORY_KEY, TrajectoryStats, find_numeric_triples, parse_trajectory, trajectory_to_text


class AnswerError(ValueError):
    """An answer that violates the released schema; the message names the field."""


def build_answer(flags: dict[str, bool], explanation: str, speed: str, command: str, poses: np.ndarray, stats: TrajectoryStats) -> dict[str, Any]:
    """The answer object (insertion-ordered dict) for (8, 3) ``poses`` in metres/radians; validated."""
    answer = {
        "critical_objects": {name: YES if flags[name] else NO for name in CRITICAL_OBJECT_CLASSES},
        "explanation": explanation,
        "meta_behaviour": {"speed": speed, "command": command},
        "future_trajectory": trajectory_to_text(poses, stats),
    }
    validate_answer(answer)
    return answer


def dumps(answer: dict[str, Any]) -> str:
    """One line, default separators, key order kept (the released example's style)."""
    return json.dumps(answer, ensure_ascii=False)


def validate_answer(answer: Any, require_trajectory: bool = True) -> dict[str, Any]:
    """Checks ``answer`` against the schema and returns it; raises :class:`AnswerError` naming the field.

    With ``require_trajectory=False`` the object must omit ``future_trajectory`` (a teacher's answer,
    whose trajectory is the sample's own and is added afterwards).
    """
    if not isinstance(answer, dict):
        raise AnswerError(f"answer: expected a JSON object, got {type(answer).__name__}")
    keys = ANSWER_KEYS if require_trajectory else ANSWER_KEYS[:3]
    if tuple(answer) != keys:
        raise AnswerError(f"answer: keys must be exactly {list(keys)} in this order, got {list(answer)}")
    objects = answer["critical_objects"]
    if not isinstance(objects, dict) or tuple(objects) != CRITICAL_OBJECT_CLASSES:
        got = list(objects) if isinstance(objects, dict) else type(objects).__name__
        raise AnswerError(f"critical_objects: must hold exactly the 12 classes in order, got {got}")
    bad = {k: v for k, v in objects.items() if v not in (YES, NO)}
    if bad:
        raise AnswerError(f"critical_objects: values must be 'yes' or 'no', got {bad}")
    explanation = answer["explanation"]
    if not isinstance(explanation, str) or not explanation.strip():
        raise AnswerError("explanation: must be a non-empty string")
    triples = find_numeric_triples(explanation)
    if triples:
        raise AnswerError(f"explanation: contains numeric triples the eval parser would read as waypoints: {triples[:2]}")
    if TRAJECTORY_KEY in explanation or "future_trajectory" in explanation:
        raise AnswerError("explanation: must not mention the future_trajectory key")
    meta = answer["meta_behaviour"]
    if not isinstance(meta, dict) or tuple(meta) != META_KEYS:
        raise AnswerError(f"meta_behaviour: keys must be exactly {list(META_KEYS)}, got {list(meta) if isinstance(meta, dict) else meta!r}")
    if meta["speed"] not in SPEEDS:
        raise AnswerError(f"meta_behaviour.speed: {meta['speed']!r} is not one of {list(SPEEDS)}")
    if meta["command"] not in META_COMMANDS:
        raise AnswerError(f"meta_behaviour.command: {meta['command']!r} is not one of {list(META_COMMANDS)}")
    if require_trajectory:
        traj = answer["future_trajectory"]
        if not isinstance(traj, str):
            raise AnswerError("future_trajectory: must be a string '[PT, (x, y, h), ...]'")
        if parse_trajectory(dumps(answer)) is None:
            raise AnswerError("future_trajectory: the released reward parser finds no 8 (x, y, h) tuples")
    return answer


def load_json(text: str) -> Any:
    """The JSON value of a model's answer text (strict JSON; one surrounding ``` fence is tolerated)."""
    body = text.strip()
    if body.startswith("```"):
        body = body.split("\n", 1)[1] if "\n" in body else ""
        body = body.rsplit("```", 1)[0].strip()
    try:
        return json.loads(body)
    except json.JSONDecodeError as exc:
        raise AnswerError(f"answer: not valid JSON ({exc.msg} at char {exc.pos})") from exc


def parse_answer_text(text: str, require_trajectory: bool = True) -> dict[str, Any]:
    """Parses and validates a model's answer text; raises :class:`AnswerError` naming the field."""
    return validate_answer(load_json(text), require_trajectory=require_trajectory)
