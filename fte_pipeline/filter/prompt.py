"""The paper's challenging-scenario prompt (appendix "Semantic-Aware Challenging Scenario Filtering", figure
"Prompt and Examples for Scenario Filtering"), word for word, and its two answer examples.

The figure's ``<image>`` placeholder is not part of the text: the image travels as a separate image part
before the text (OpenAI/vLLM and the Qwen chat template place it there). The figure's bold/list markup is
rendered as plain lines ("Analysis Guidelines", "- ...", "1. ..."). The two answer examples are sent as
few-shot turns (the question, then the example answer as the assistant's reply) before the real question.
"""

from __future__ import annotations

from fte_pipeline.vlm.base import VLMRequest

QUESTION = (
    "Give you a scene during driving. Observe the provided image to identify challenging scenarios, such as "
    "intersections, multi-lane roads, and occlusions.\n"
    "Pay strict attention to the ego vehicle's current lane, ground markings, and traffic signs.\n"
    "Provide your analysis strictly in the format below. Do not add any extra explanations.\n"
    "Always make conservative decisions. Unless the non-lane-keeping driving intention is very safe and necessary, "
    "only stay in the lane.\n"
    "\n"
    "Analysis Guidelines\n"
    '- An "intent" is an immediately executable and traffic-compliant high-level maneuver (e.g., turn left, change lane).\n'
    "- Do not list intents that are clearly unreasonable or illegal (e.g., turning left from a straight-only lane, "
    "or changing lanes over a solid line).\n"
    "\n"
    "Output Format\n"
    "1. SCENE_SUMMARY: [Provide a brief (200-word max) description of the ego vehicle's situation.]\n"
    "2. ALL_INTENTS: [List all plausible driving intents, separated by commas.]\n"
    "3. NON_LANE_KEEPING_INTENT: [Based on the list in #2, is there any valid intent other than lane following? "
    'Answer "Yes" or "No"]'
)


def format_answer(summary: str, intents: list[str], non_lane_keeping: bool) -> str:
    """An answer in the prompt's output format (the schema the parser reads)."""
    return (
        f"1. SCENE_SUMMARY: {summary}\n"
        f"2. ALL_INTENTS: {', '.join(intents)}\n"
        f"3. NON_LANE_KEEPING_INTENT: {'Yes' if non_lane_keeping else 'No'}"
    )


EXAMPLE_1 = format_answer(
    "The ego vehicle is on a two-lane road with a clear view ahead. The road is relatively empty, with no immediate "
    "traffic or pedestrians in sight. On the left side, there are trees, a sidewalk, and streetlights, while the "
    'right side has some vegetation and a "No Parking" sign. The road markings include a double yellow line in the '
    "center and a single yellow line on the right edge. The sky is partly cloudy, and a bridge is visible in the "
    "distance. The overall environment appears calm and safe for driving. There are no immediate obstacles or "
    "hazards on the road.",
    ["continue straight"],
    False,
)

EXAMPLE_2 = (
    "1. SCENE_SUMMARY: The ego vehicle is driving on a busy urban street, likely in a commercial area with multiple "
    "lanes and traffic signals. The vehicle is positioned in the right lane, following a red pickup truck. To the "
    "left, there is an orange van with advertisements, and to the right, there are various commercial buildings, "
    "including a Starbucks and a Planet 13 dispensary. The traffic signal ahead is red, indicating that vehicles must "
    "stop. The road markings are clear, with solid and dashed lines indicating lane boundaries. There are no "
    "immediate obstacles or pedestrians in the immediate vicinity of the ego vehicle. The overall environment "
    "suggests a typical city street with moderate traffic.\n"
    "2. ALL_INTENTS: stop at the red light, change lane left, change lane right.\n"
    "3. NON_LANE_KEEPING_INTENT: Yes"
)

#: The figure's two answer examples as (user, assistant) few-shot turns.
FEW_SHOT: list[tuple[str, str]] = [(QUESTION, EXAMPLE_1), (QUESTION, EXAMPLE_2)]


def build_request(
    image: bytes | None, token: str, max_tokens: int = 512, temperature: float = 0.0, seed: int | None = None
) -> VLMRequest:
    """The filter request for one scene: the paper's question around its image (camera or BEV), few-shot examples."""
    return VLMRequest(
        prompt=QUESTION,
        images=[image] if image is not None else [],
        max_tokens=max_tokens,
        temperature=temperature,
        few_shot=list(FEW_SHOT),
        seed=seed,
        key=token,
    )
