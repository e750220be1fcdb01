"""The paper's prompt text and the robust three-field answer parser."""

from __future__ import annotations

import pytest

from fte_pipeline.filter.parse import AnswerParseError, intent_command, parse_answer
from fte_pipeline.filter.prompt import EXAMPLE_1, EXAMPLE_2, FEW_SHOT, QUESTION, build_request


def test_prompt_is_the_papers_text():
    for line in (
        "Give you a scene during driving. Observe the provided image to identify challenging scenarios, such as intersections, multi-lane roads, and occlusions.",
        "Pay strict attention to the ego vehicle's current lane, ground markings, and traffic signs.",
        "Always make conservative decisions. Unless the non-lane-keeping driving intention is very safe and necessary, only stay in the lane.",
        '- An "intent" is an immediately executable and traffic-compliant high-level maneuver (e.g., turn left, change lane).',
        "1. SCENE_SUMMARY: [Provide a brief (200-word max) description of the ego vehicle's situation.]",
        "2. ALL_INTENTS: [List all plausible driving intents, separated by commas.]",
        '3. NON_LANE_KEEPING_INTENT: [Based on the list in #2, is there any valid intent other than lane following? Answer "Yes" or "No"]',
    ):
        assert line in QUESTION.split("\n")
    assert "<image>" not in QUESTION
    assert [a for _, a in FEW_SHOT] == [EXAMPLE_1, EXAMPLE_2] and all(q == QUESTION for q, _ in FEW_SHOT)
    assert EXAMPLE_2.endswith("2. ALL_INTENTS: stop at the red light, change lane left, change lane right.\n3. NON_LANE_KEEPING_INTENT: Yes")
    req = build_request(b"\xff\xd8\xffimage", "tok", max_tokens=64)
    assert req.prompt == QUESTION and req.images == [b"\xff\xd8\xffimage"] and req.few_shot == FEW_SHOT and req.key == "tok"


def test_the_papers_examples_parse():
    one, two = parse_answer(EXAMPLE_1), parse_answer(EXAMPLE_2)
    assert one.intent_phrases == ["continue straight"] and one.intents == ["straight"] and not one.non_lane_keeping
    assert two.intent_phrases == ["stop at the red light", "change lane left", "change lane right"]
    assert two.intents == ["left", "straight", "right"] and two.non_lane_keeping
    assert one.summary.startswith("The ego vehicle is on a two-lane road") and one.summary.endswith("hazards on the road.")


@pytest.mark.parametrize(
    "text",
    [
        "1. SCENE_SUMMARY: A junction.\n2. ALL_INTENTS: turn left, continue straight\n3. NON_LANE_KEEPING_INTENT: Yes",
        "Sure, here is my analysis:\n\n1. **Scene Summary:** A junction.\n2. **All Intents:** Turn Left; Continue Straight.\n"
        "3. **Non-Lane-Keeping Intent:** YES - turning left is safe.\nLet me know if you need more.",
        "scene_summary: A junction.   all_intents:  [turn left, continue straight]   non_lane_keeping_intent: \"Yes\"",
        "1) SCENE SUMMARY - A junction.\n2) ALL INTENTS -\n  - turn left\n  - continue straight\n3) NON LANE KEEPING INTENT - yes.",
        QUESTION + "\n\n1. SCENE_SUMMARY: A junction.\n2. ALL_INTENTS: turn left, continue straight\n3. NON_LANE_KEEPING_INTENT: Yes",
    ],
)
def test_robust_to_numbering_casing_whitespace_and_prose(text):
    a = parse_answer(text)
    assert a.summary == "A junction." and a.non_lane_keeping
    assert [p.lower() for p in a.intent_phrases] == ["turn left", "continue straight"] and a.intents == ["left", "straight"]


@pytest.mark.parametrize(
    "text, message",
    [
        ("I cannot see the image.", "no SCENE_SUMMARY"),
        ("SCENE_SUMMARY: road. NON_LANE_KEEPING_INTENT: No", "no ALL_INTENTS"),
        ("SCENE_SUMMARY: road. ALL_INTENTS: continue straight", "no NON_LANE_KEEPING_INTENT"),
        ("SCENE_SUMMARY: road. ALL_INTENTS: continue straight NON_LANE_KEEPING_INTENT: maybe", "not Yes/No"),
        ("SCENE_SUMMARY: ALL_INTENTS: continue straight NON_LANE_KEEPING_INTENT: No", "SCENE_SUMMARY is empty"),
        ("SCENE_SUMMARY: road. ALL_INTENTS: , . NON_LANE_KEEPING_INTENT: No", "ALL_INTENTS is empty"),
        (QUESTION, "SCENE_SUMMARY is empty"),  # an echo of the format is not an answer
    ],
)
def test_unparseable_answers_are_errors_never_guesses(text, message):
    with pytest.raises(AnswerParseError, match=message):
        parse_answer(text)


def test_intent_phrases_map_to_commands():
    assert [intent_command(p) for p in ("Turn Left at the light", "merge right", "keep lane", "stop at the red light", "pull over", "make a U-turn")] == [
        "left", "right", "straight", "straight", "unknown", "unknown"
    ]
