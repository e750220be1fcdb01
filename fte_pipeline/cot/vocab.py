"""The released four-stage CoT vocabularies (curious-vla-formats §1.4, §3), verbatim and in order."""

from __future__ import annotations

#: The 12 critical-object classes, in the order of the released prompt and answer.
CRITICAL_OBJECT_CLASSES: tuple[str, ...] = (
    "nearby_vehicle",
    "conflicting_pedestrian",
    "cyclist",
    "construction",
    "traffic_element",
    "weather_condition",
    "road_hazard",
    "emergency_vehicle",
    "animal",
    "special_vehicle",
    "conflicting_vehicle",
    "door_opening_vehicle",
)

#: Values of every critical-object class.
YES, NO = "yes", "no"

#: ``meta_behaviour.speed`` labels; ``other`` is the released fallback.
SPEEDS: tuple[str, ...] = ("keep", "accelerate", "decelerate", "other")

#: ``meta_behaviour.command`` labels; ``other`` is the released fallback.
META_COMMANDS: tuple[str, ...] = (
    "straight",
    "yield",
    "left_turn",
    "right_turn",
    "lane_follow",
    "lane_change_left",
    "lane_change_right",
    "reverse",
    "other",
)

#: Top-level keys of the answer object, in the released order.
ANSWER_KEYS: tuple[str, ...] = ("critical_objects", "explanation", "meta_behaviour", "future_trajectory")

#: Keys of ``meta_behaviour``, in order.
META_KEYS: tuple[str, ...] = ("speed", "command")

#: The released prompt's intent strings for the NAVSIM command one-hot (left, straight, right, unknown).
INTENT_TEXT: dict[str, str] = {"left": "turn left", "straight": "go straight", "right": "turn right", "unknown": "unknown"}
