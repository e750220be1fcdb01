"""Reads the filter prompt's three-field answer (SCENE_SUMMARY, ALL_INTENTS, NON_LANE_KEEPING_INTENT).

Robust to what VLMs do around the format: list numbering ("1.", "2)", "#3"), markdown emphasis, any casing,
spaces/hyphens instead of underscores, extra whitespace, prose before or after, one-line answers, an echo of
the format description before the answer (the last complete answer wins). It never guesses: a missing field
or a NON_LANE_KEEPING_INTENT that is neither yes nor no raises :class:`AnswerParseError`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from fte_pipeline.scene.datatypes import COMMANDS

_SEP = r"[\s_\-]*"
_KEY_TAIL = r"[*_`'\"\]\)]*\s*[:：=\-–—]?"
_KEYS = {
    "summary": re.compile(rf"\bscene{_SEP}summary\b{_KEY_TAIL}", re.IGNORECASE),
    "intents": re.compile(rf"\ball{_SEP}intents?\b{_KEY_TAIL}", re.IGNORECASE),
    "non_lane_keeping": re.compile(rf"\bnon{_SEP}lane{_SEP}keeping{_SEP}intents?\b{_KEY_TAIL}", re.IGNORECASE),
}
#: list numbering / markdown left at the end of a field value (the next field's "2." or "**").
_TRAILING_NUMBER = re.compile(r"(?:\s*(?:#?\d+\s*[.)]|#\d+|[*_`>#\-]+))+\s*$")
_WRAPPERS = "[]()\"'`*_ \t\n"
_YES_NO = re.compile(r"\b(yes|no)\b", re.IGNORECASE)
_SPLIT = re.compile(r"[,;\n]+")
_ITEM_PREFIX = re.compile(r"^\s*(?:[-*•]+|\(?[a-z0-9]\)|\d+\s*[.)])\s+", re.IGNORECASE)
_STRAIGHT_WORDS = re.compile(
    r"\b(straight|keep|follow|continue|stop|yield|slow|wait|proceed|go|maintain|cruise|accelerate|decelerate|brake)\b"
)


#: The output format's placeholder texts; an echo of the format therefore parses as empty fields.
_PLACEHOLDERS = (
    "Provide a brief (200-word max) description of the ego vehicle's situation.",
    "List all plausible driving intents, separated by commas.",
    'Based on the list in #2, is there any valid intent other than lane following? Answer "Yes" or "No"',
)


class AnswerParseError(ValueError):
    """The answer does not follow the output format; the message says which field is missing or bad."""


@dataclass
class FilterAnswer:
    """A parsed answer.

    Attributes:
        summary: SCENE_SUMMARY text.
        intent_phrases: ALL_INTENTS items as written (trimmed), in order.
        intents: the phrases mapped to ``COMMANDS`` names (unique, in ``COMMANDS`` order).
        non_lane_keeping: NON_LANE_KEEPING_INTENT == "Yes" (the challenging flag).
    """

    summary: str
    intent_phrases: list[str]
    intents: list[str]
    non_lane_keeping: bool


def intent_command(phrase: str) -> str:
    """The ``COMMANDS`` name of an intent phrase: left / right by keyword, lane keeping / stopping -> straight,
    anything else (e.g. "pull over", "u-turn") -> unknown."""
    text = phrase.lower()
    if re.search(r"\bleft\b", text):
        return "left"
    if re.search(r"\bright\b", text):
        return "right"
    if _STRAIGHT_WORDS.search(text):
        return "straight"
    return "unknown"


def _clean(value: str) -> str:
    return _TRAILING_NUMBER.sub("", value).strip(_WRAPPERS).strip()


def _fields(text: str) -> dict[str, str]:
    """Field name -> raw value of the last summary and the first intents / flag fields after it."""
    summaries = list(_KEYS["summary"].finditer(text))
    if not summaries:
        raise AnswerParseError("no SCENE_SUMMARY field")
    start = summaries[-1]
    intents = _KEYS["intents"].search(text, start.end())
    if intents is None:
        raise AnswerParseError("no ALL_INTENTS field after SCENE_SUMMARY")
    flag = _KEYS["non_lane_keeping"].search(text, intents.end())
    if flag is None:
        raise AnswerParseError("no NON_LANE_KEEPING_INTENT field after ALL_INTENTS")
    return {
        "summary": text[start.end() : intents.start()],
        "intents": text[intents.end() : flag.start()],
        "non_lane_keeping": text[flag.end() :],
    }


def parse_answer(text: str) -> FilterAnswer:
    """Parses one answer; :class:`AnswerParseError` names the missing or malformed field."""
    for placeholder in _PLACEHOLDERS:
        text = text.replace(placeholder, "")
    raw = _fields(text)
    summary = _clean(raw["summary"])
    if not summary:
        raise AnswerParseError("SCENE_SUMMARY is empty")
    phrases = []
    for item in _SPLIT.split(_clean(raw["intents"])):
        phrase = _ITEM_PREFIX.sub("", item).strip(_WRAPPERS + ".").strip()
        if phrase:
            phrases.append(phrase)
    if not phrases:
        raise AnswerParseError("ALL_INTENTS is empty")
    answer = _YES_NO.search(raw["non_lane_keeping"])
    if answer is None:
        raise AnswerParseError(f"NON_LANE_KEEPING_INTENT is not Yes/No: {raw['non_lane_keeping'].strip()[:80]!r}")
    commands = {intent_command(p) for p in phrases}
    return FilterAnswer(
        summary=summary,
        intent_phrases=phrases,
        intents=[c for c in COMMANDS if c in commands],
        non_lane_keeping=answer.group(1).lower() == "yes",
    )
