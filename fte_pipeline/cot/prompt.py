"""The released Curious-VLA prompts: system "You are an expert driver." and the four-task user prompt.

The user prompt reproduces the released template (curious-vla-formats §1.4) character for character, quirks
included: four blocks joined with ``"\\n"`` (each block ends in ``"\\n"``, so a blank line separates tasks 1-2,
2-3, 3-4 and the text ends with ``"}\\n"``); the history is the 4 NAVSIM ego poses t-3 ... t-0 (x, y, heading in
the ego rear-axle frame at t0, metres/radians, not normalized) plus one more duplicated ``t-0: (0.0, 0.0, 0.0)``,
joined with ``", "`` on one line; numbers use the released ``format_number`` (``0.0`` if
``abs(round(v, 2)) <= 0.01``, else a sign and 2 decimals); no velocity or acceleration; "5-second" in task 2 but
"4-second" in task 4; the literal "(answer output should be wrapped in ...)". The single ``<image>`` sits at
"Picture 1: <image> the front view of the ego-vehicle".
"""

from __future__ import annotations

import numpy as np

from fte_pipeline.cot.vocab import CRITICAL_OBJECT_CLASSES, INTENT_TEXT, META_COMMANDS, SPEEDS
from fte_pipeline.scene.datatypes import COMMANDS, NUM_HISTORY, Scene

SYSTEM_PROMPT = "You are an expert driver."
IMAGE_PLACEHOLDER = "<image>"

OTHER_LABEL = "other"
#: meta_behaviour labels the prompt's task 3 lists (its JSON schema adds the sparing fallback "other").
SPEED_LABELS = tuple(label for label in SPEEDS if label != OTHER_LABEL)
COMMAND_LABELS = tuple(label for label in META_COMMANDS if label != OTHER_LABEL)
#: Intent strings indexed by the NAVSIM one-hot command (left, straight, right, unknown).
INTENT_STRINGS = tuple(INTENT_TEXT[name] for name in COMMANDS)

_Q1_INTRO = (
    "Suppose you are driving. Let's complete the following tasks step by step.\n"
    "Input:\n"
    "- 1 frame of front-view image collected from the ego-vehicle at the present timestep\n"
    f"Picture 1: {IMAGE_PLACEHOLDER} the front view of the ego-vehicle\n"
)
_Q1_TASK = (
    "Each trajectory point format: (x:float, y:float, heading:float)\n"
    "Task 1: Critical Objects and Conditions Detection\n"
    "Decide whether at least one critical instance of each class could influence the ego-vehicle's future path "
    "(no omissions). A vehicle can be a car, bus, truck, motorcyclist, scooter, etc. traffic_element includes "
    "traffic signs and traffic lights. road_hazard may include hazardous road conditions, road debris, obstacles, "
    "etc. A conflicting_vehicle is a vehicle that may potentially conflict with the ego's future path. "
    'Output "yes" or "no" for every class (no omissions).\n'
    "   Object classes to audit:\n" + "".join(f"     - {name}\n" for name in CRITICAL_OBJECT_CLASSES)
)
_Q2 = (
    "Task 2: Natural Language Explanation\n"
    "Compose a concise natural-language description of the optimal future 5-second trajectory for the ego vehicle "
    "that the expert driver (you) plans and explain why the expert driver plans to execute this trajectory.\n"
    '   - Mention only the classes you marked "yes" in the previous task.\n'
    "   - Describe how each of those critical objects or conditions influences the optimal trajectory.\n"
    "   - Do not invent objects or conditions not present in the input.\n"
)
_Q3 = (
    "Task 3: Meta-Behaviour Selection\n"
    "Assign exactly one category from each list. Choose the label that best summarises the overall behaviour of "
    "the optimal future trajectory:\n"
    f"   - speed \u2208 {{ {', '.join(SPEED_LABELS)} }}\n"
    f"   - command \u2208 {{ {', '.join(COMMAND_LABELS)} }}\n"
    "   Choose the label that best summarises the overall behaviour of the optimal future trajectory.\n"
    "   - If none fits, use 'other', but do this sparingly.\n"
)
_Q4 = (
    "Task 4: Future Trajectory Prediction\n"
    "(answer output should be wrapped in ...)\n"
    "Given the input, critical objects/conditions, natural language explanation, and meta-behaviour, predict the "
    "optimal 4-second normalized future trajectory (8 steps at 2 Hz) of the ego vehicle. Predict 8 normalized "
    "future trajectory points in [PT, ...] format. Each point is (x, y, heading).\n"
    "Output format (strict JSON, no extra keys, no markdown codeblock chars(```), no commentary):\n"
    "{\n"
    '  "critical_objects": {\n'
    + ",\n".join(f'    "{name}": "yes | no"' for name in CRITICAL_OBJECT_CLASSES)
    + "\n"
    "  },\n"
    "  \"explanation\": \"100-word description that references only the classes marked 'yes'\",\n"
    '  "meta_behaviour": {\n'
    f'    "speed": "{" | ".join(SPEED_LABELS + (OTHER_LABEL,))}",\n'
    f'    "command": "{" | ".join(COMMAND_LABELS + (OTHER_LABEL,))}"\n'
    "  },\n"
    '  "future_trajectory": [PT, ...]\n'
    "}\n"
)


def format_number(value: float) -> str:
    """The released prompt number style: ``0.0`` if ``abs(round(v, 2)) <= 0.01``, else ``f"{v:+.2f}"``."""
    value = float(value)
    if abs(round(value, 2)) <= 0.01:
        return str(0.0)
    return f"{value:+.2f}"


def intent_string(command: np.ndarray) -> str:
    """(4,) one-hot command (left, straight, right, unknown) -> the released intent string.

    The first hot entry wins; no hot entry gives "unknown".
    """
    command = np.asarray(command).reshape(-1)
    if command.shape != (len(INTENT_STRINGS),):
        raise ValueError(f"command must be a (4,) one-hot, got shape {command.shape}")
    hot = np.flatnonzero(command > 0)
    return INTENT_STRINGS[int(hot[0])] if len(hot) else "unknown"


def history_text(history_poses: np.ndarray) -> str:
    """(4, 3) history poses at t-3 ... t-0 -> the one-line history with the duplicated ``t-0`` entry."""
    poses = np.asarray(history_poses, dtype=np.float64)
    if poses.shape != (NUM_HISTORY, 3):
        raise ValueError(f"history_poses must be ({NUM_HISTORY}, 3), got {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError("history_poses has non-finite values")
    entries = [
        f"   - t-{NUM_HISTORY - 1 - i}: ({format_number(x)}, {format_number(y)}, {format_number(h)})"
        for i, (x, y, h) in enumerate(poses)
    ]
    entries.append(f"   - t-0: ({format_number(0.0)}, {format_number(0.0)}, {format_number(0.0)})")
    return ", ".join(entries)


def user_prompt(history_poses: np.ndarray, command: np.ndarray) -> str:
    """The released user prompt for (4, 3) ego history poses and a (4,) one-hot command."""
    q1 = (
        _Q1_INTRO
        + f"- Current high-level intent (string): {intent_string(command)}\n"
        + f"- 1.5-second past trajectory(3 steps at 2 Hz): {history_text(history_poses)}\n"
        + _Q1_TASK
    )
    return f"{q1}\n{_Q2}\n{_Q3}\n{_Q4}"


def scene_user_prompt(scene: Scene) -> str:
    """The released user prompt for a canonical scene (its ego history poses and command)."""
    try:
        return user_prompt(scene.ego.history_poses, scene.ego.command)
    except ValueError as exc:
        raise ValueError(f"scene {scene.token}: {exc}") from exc
