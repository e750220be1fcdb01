"""The user prompt matches the released Curious-VLA template character for character (curious-vla-formats §1.4)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fte_pipeline.cot import prompt as P

SPEC = Path(__file__).resolve().parents[2] / "shared" / "specs" / "curious-vla-formats.md"

#: The spec's rendering for intent "go straight" and history x = -6.83 / -4.55 / -2.27 m, with the JSON
#: schema's "... (all 12 classes ...)" line written out as the spec says the source has it.
EXPECTED = r"""Suppose you are driving. Let's complete the following tasks step by step.
Input:
- 1 frame of front-view image collected from the ego-vehicle at the present timestep
Picture 1: <image> the front view of the ego-vehicle
- Current high-level intent (string): go straight
- 1.5-second past trajectory(3 steps at 2 Hz):    - t-3: (-6.83, +0.05, 0.0),    - t-2: (-4.55, 0.0, 0.0),    - t-1: (-2.27, 0.0, 0.0),    - t-0: (0.0, 0.0, 0.0),    - t-0: (0.0, 0.0, 0.0)
Each trajectory point format: (x:float, y:float, heading:float)
Task 1: Critical Objects and Conditions Detection
Decide whether at least one critical instance of each class could influence the ego-vehicle's future path (no omissions). A vehicle can be a car, bus, truck, motorcyclist, scooter, etc. traffic_element includes traffic signs and traffic lights. road_hazard may include hazardous road conditions, road debris, obstacles, etc. A conflicting_vehicle is a vehicle that may potentially conflict with the ego's future path. Output "yes" or "no" for every class (no omissions).
   Object classes to audit:
     - nearby_vehicle
     - conflicting_pedestrian
     - cyclist
     - construction
     - traffic_element
     - weather_condition
     - road_hazard
     - emergency_vehicle
     - animal
     - special_vehicle
     - conflicting_vehicle
     - door_opening_vehicle

Task 2: Natural Language Explanation
Compose a concise natural-language description of the optimal future 5-second trajectory for the ego vehicle that the expert driver (you) plans and explain why the expert driver plans to execute this trajectory.
   - Mention only the classes you marked "yes" in the previous task.
   - Describe how each of those critical objects or conditions influences the optimal trajectory.
   - Do not invent objects or conditions not present in the input.

Task 3: Meta-Behaviour Selection
Assign exactly one category from each list. Choose the label that best summarises the overall behaviour of the optimal future trajectory:
   - speed ∈ { keep, accelerate, decelerate }
   - command ∈ { straight, yield, left_turn, right_turn, lane_follow, lane_change_left, lane_change_right, reverse }
   Choose the label that best summarises the overall behaviour of the optimal future trajectory.
   - If none fits, use 'other', but do this sparingly.

Task 4: Future Trajectory Prediction
(answer output should be wrapped in ...)
Given the input, critical objects/conditions, natural language explanation, and meta-behaviour, predict the optimal 4-second normalized future trajectory (8 steps at 2 Hz) of the ego vehicle. Predict 8 normalized future trajectory points in [PT, ...] format. Each point is (x, y, heading).
Output format (strict JSON, no extra keys, no markdown codeblock chars(```), no commentary):
{
  "critical_objects": {
    "nearby_vehicle": "yes | no",
    "conflicting_pedestrian": "yes | no",
    "cyclist": "yes | no",
    "construction": "yes | no",
    "traffic_element": "yes | no",
    "weather_condition": "yes | no",
    "road_hazard": "yes | no",
    "emergency_vehicle": "yes | no",
    "animal": "yes | no",
    "special_vehicle": "yes | no",
    "conflicting_vehicle": "yes | no",
    "door_opening_vehicle": "yes | no"
  },
  "explanation": "100-word description that references only the classes marked 'yes'",
  "meta_behaviour": {
    "speed": "keep | accelerate | decelerate | other",
    "command": "straight | yield | left_turn | right_turn | lane_follow | lane_change_left | lane_change_right | reverse | other"
  },
  "future_trajectory": [PT, ...]
}
"""

KNOWN_HISTORY = np.array([[-6.83, 0.05, 0.0], [-4.55, 0.0, 0.0], [-2.27, 0.0, 0.0], [0.0, 0.0, 0.0]])
STRAIGHT = np.array([0, 1, 0, 0], dtype=np.int8)


def test_known_history_matches_template_exactly():
    assert P.user_prompt(KNOWN_HISTORY, STRAIGHT) == EXPECTED


def test_structure_quirks():
    text = P.user_prompt(KNOWN_HISTORY, STRAIGHT)
    assert text.count(P.IMAGE_PLACEHOLDER) == 1
    assert "Picture 1: <image> the front view of the ego-vehicle\n" in text
    assert text.endswith("}\n")
    assert text.count("   - t-0: (0.0, 0.0, 0.0)") == 2
    assert "5-second trajectory" in text and "4-second normalized" in text
    assert "(answer output should be wrapped in ...)\n" in text
    assert "\n\nTask 2:" in text and "\n\nTask 3:" in text and "\n\nTask 4:" in text
    assert "\n\nTask 1:" not in text
    assert P.SYSTEM_PROMPT == "You are an expert driver."


@pytest.mark.skipif(not SPEC.exists(), reason="spec not available")
def test_matches_spec_block():
    """The spec's rendered block, its shortened schema line written out, equals our prompt."""
    lines = SPEC.read_text().splitlines(keepends=True)
    start = lines.index("Suppose you are driving. Let's complete the following tasks step by step.\n")
    end = lines.index("```\n", start)
    block = "".join(lines[start:end])
    schema = ",\n".join(f'    "{name}": "yes | no"' for name in P.CRITICAL_OBJECT_CLASSES[1:]) + "\n"
    block = block.replace('    ... (all 12 classes, same order as above, each "yes | no")\n', schema)
    assert P.user_prompt(KNOWN_HISTORY, STRAIGHT) == block


@pytest.mark.parametrize(
    "value,text",
    [(0.0, "0.0"), (-0.0, "0.0"), (0.01, "0.0"), (-0.01, "0.0"), (0.014, "0.0"), (0.016, "+0.02"),
     (-6.83, "-6.83"), (0.05, "+0.05"), (12.345678, "+12.35"), (-0.02, "-0.02")],
)
def test_format_number(value, text):
    assert P.format_number(value) == text


@pytest.mark.parametrize(
    "command,intent",
    [([1, 0, 0, 0], "turn left"), ([0, 1, 0, 0], "go straight"), ([0, 0, 1, 0], "turn right"),
     ([0, 0, 0, 1], "unknown"), ([0, 0, 0, 0], "unknown")],
)
def test_intent_strings(command, intent):
    assert P.intent_string(np.array(command)) == intent
    assert f"- Current high-level intent (string): {intent}\n" in P.user_prompt(KNOWN_HISTORY, np.array(command))


def test_history_line_uses_poses_only():
    hist = np.array([[-9.876, -1.234, -0.05], [-6.5, 0.009, 0.02], [-3.0, -0.3, 0.011], [0.0, 0.0, 0.0]])
    assert P.history_text(hist) == (
        "   - t-3: (-9.88, -1.23, -0.05),    - t-2: (-6.50, 0.0, +0.02),    - t-1: (-3.00, -0.30, 0.0),"
        "    - t-0: (0.0, 0.0, 0.0),    - t-0: (0.0, 0.0, 0.0)"
    )


def test_bad_history_raises_named_error():
    with pytest.raises(ValueError, match="history_poses"):
        P.user_prompt(np.zeros((3, 3)), STRAIGHT)
    with pytest.raises(ValueError, match="non-finite"):
        P.user_prompt(np.full((4, 3), np.nan), STRAIGHT)
