"""The released vocabularies and the strict answer schema."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from fte_pipeline.cot import vocab
from fte_pipeline.cot.answer import AnswerError, build_answer, dumps, parse_answer_text, validate_answer
from fte_pipeline.scene.trajectory_text import navtrain_stats

STATS = navtrain_stats()
POSES = np.column_stack([np.arange(1, 9) * 4.0, np.linspace(0, 0.4, 8), np.linspace(0, 0.02, 8)])
#: The released eval parser's rule, written out here: any 3-number tuple in () or [].
EVAL_TRIPLE = re.compile(r"[\(\[]\s*[+-]?\d+\.?\d*\s*,\s*[+-]?\d+\.?\d*\s*,\s*[+-]?\d+\.?\d*\s*[\)\]]")


def test_vocabularies_are_the_released_ones():
    assert vocab.CRITICAL_OBJECT_CLASSES == (
        "nearby_vehicle", "conflicting_pedestrian", "cyclist", "construction", "traffic_element", "weather_condition",
        "road_hazard", "emergency_vehicle", "animal", "special_vehicle", "conflicting_vehicle", "door_opening_vehicle",
    )
    assert vocab.SPEEDS == ("keep", "accelerate", "decelerate", "other")
    assert vocab.META_COMMANDS == ("straight", "yield", "left_turn", "right_turn", "lane_follow", "lane_change_left", "lane_change_right", "reverse", "other")
    assert vocab.INTENT_TEXT == {"left": "turn left", "straight": "go straight", "right": "turn right", "unknown": "unknown"}


def _answer(**overrides):
    flags = {c: c == "nearby_vehicle" for c in vocab.CRITICAL_OBJECT_CLASSES}
    ans = build_answer(flags, "A car on the left stays clear, so the ego follows its lane.", "keep", "lane_follow", POSES, STATS)
    ans.update(overrides)
    return ans


def test_answer_is_one_line_in_key_order_and_parses():
    ans = _answer()
    text = dumps(ans)
    assert "\n" not in text and text.startswith('{"critical_objects": {"nearby_vehicle": "yes", "conflicting_pedestrian": "no"')
    assert list(json.loads(text)) == list(vocab.ANSWER_KEYS)
    assert ans["future_trajectory"].startswith("[PT, (") and len(EVAL_TRIPLE.findall(text)) == 8
    assert parse_answer_text(text) == ans
    assert parse_answer_text("```json\n" + text + "\n```") == ans


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda a: a.pop("explanation"), "answer"),
        (lambda a: a["critical_objects"].pop("animal"), "critical_objects"),
        (lambda a: a["critical_objects"].__setitem__("animal", "maybe"), "critical_objects"),
        (lambda a: a.__setitem__("explanation", "Keep the car at (1.0, 2.0, 0.1) in view."), "explanation"),
        (lambda a: a.__setitem__("explanation", "Points [3, -1, 0] ahead."), "explanation"),
        (lambda a: a["meta_behaviour"].__setitem__("speed", "stop"), "meta_behaviour.speed"),
        (lambda a: a["meta_behaviour"].__setitem__("command", "turn_left"), "meta_behaviour.command"),
        (lambda a: a.__setitem__("future_trajectory", "[PT, (1.0, 2.0, 3.0)]"), "future_trajectory"),
    ],
)
def test_schema_violations_name_the_field(mutate, field):
    ans = _answer()
    mutate(ans)
    with pytest.raises(AnswerError, match=re.escape(field)):
        validate_answer(ans)


def test_key_order_and_json_errors():
    ans = _answer()
    reordered = {k: ans[k] for k in ("explanation", "critical_objects", "meta_behaviour", "future_trajectory")}
    with pytest.raises(AnswerError, match="in this order"):
        validate_answer(reordered)
    with pytest.raises(AnswerError, match="not valid JSON"):
        parse_answer_text('{"critical_objects": ')
