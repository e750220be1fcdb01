"""A grounded, varied explanation of about 100 words for one trajectory (the rules backend).

The text is assembled from the sample's facts: the maneuver and speed change (``behaviour``), the
objects that support a "yes" class (``objects``), most important first, each with where it is relative
to the path, what it does and how it shapes the trajectory, the map conditions behind
``traffic_element``, and the route intent. Every fact has several phrasings; choices, and the order
of the middle sentences, come from a generator seeded by (seed, sample id), so the same sample always
gets the same text and neighbouring samples read differently.

Only classes marked "yes" are mentioned. Numbers appear singly ("about 12 m ahead") and never in
brackets, so nothing looks like a waypoint tuple to the released eval parser.
"""

from __future__ import annotations

import hashlib
from collections import defaultdict

import numpy as np

from fte_pipeline.cot.behaviour import MetaBehaviour
from fte_pipeline.cot.objects import CriticalFacts, SceneObject
from fte_pipeline.cot.vocab import INTENT_TEXT
from fte_pipeline.scene.trajectory_text import find_numeric_triples
from fte_pipeline.scene.datatypes import Scene

#: Word-count window the composer aims for.
MIN_WORDS = 80
MAX_WORDS = 115
#: At most this many object sentences.
MAX_OBJECT_SENTENCES = 4


def sample_seed(seed: int, sample_id: str) -> int:
    """A 63-bit integer that depends only on ``seed`` and ``sample_id``."""
    digest = hashlib.sha256(f"{seed}:{sample_id}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def sample_rng(seed: int, sample_id: str) -> np.random.Generator:
    """A generator that depends only on ``seed`` and ``sample_id``."""
    return np.random.default_rng(sample_seed(seed, sample_id))


class _Writer:
    """Seeded phrase choice that avoids repeating a phrase within one explanation while others remain."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.used: set[str] = set()

    def pick(self, *options: str) -> str:
        fresh = [o for o in options if o not in self.used] or list(options)
        choice = fresh[int(self.rng.integers(len(fresh)))]
        self.used.add(choice)
        return choice


def _metres(d: float) -> str:
    return f"{max(1, int(round(d)))} m"


def _speed(v: float) -> str:
    return f"{int(round(v))} m/s"


def _maneuver(w: _Writer, command: str) -> str:
    options = {
        "lane_follow": ("follows its current lane", "stays in its lane", "keeps to the lane it is in", "continues along its lane"),
        "straight": ("goes straight through the intersection", "continues straight across the junction", "drives straight on through the junction"),
        "left_turn": ("turns left", "makes a left turn", "takes the left turn"),
        "right_turn": ("turns right", "makes a right turn", "takes the right turn"),
        "lane_change_left": ("changes into the lane on its left", "moves over into the left lane", "shifts one lane to the left"),
        "lane_change_right": ("changes into the lane on its right", "moves over into the right lane", "shifts one lane to the right"),
        "yield": ("holds back and yields", "yields instead of pressing on", "gives way"),
        "reverse": ("backs up", "reverses"),
        "other": ("adjusts its position", "makes a small maneuver"),
    }
    return w.pick(*options[command])


def _speed_phrase(w: _Writer, meta: MetaBehaviour) -> str:
    k = meta.kinematics
    if meta.speed == "accelerate":
        start = "a standstill" if k.start_speed < 0.5 else f"about {_speed(k.start_speed)}"
        return w.pick(f"while speeding up from {start} to about {_speed(k.end_speed)}",
                      f"and accelerates to roughly {_speed(k.end_speed)}", "while gaining speed")
    if meta.speed == "decelerate":
        if k.end_speed < 0.5:
            return w.pick("and brakes to a stop", "while slowing down to a standstill", f"and comes to a halt from about {_speed(k.start_speed)}")
        return w.pick(f"while braking from about {_speed(k.start_speed)} to about {_speed(k.end_speed)}", "while slowing down", "and eases off the speed")
    if k.max_speed < 0.5:
        return w.pick("and remains stationary", "while staying at a standstill")
    return w.pick(f"at a steady speed of about {_speed(k.start_speed)}", "while holding its speed", "at an unchanged pace")


def _opening(w: _Writer, meta: MetaBehaviour) -> str:
    subject = w.pick("The expert trajectory is chosen so that the ego vehicle", "Over the next four seconds the ego vehicle",
                     "In this plan the ego vehicle", "Here the ego car", "The expert driver plans a path in which the ego vehicle")
    return f"{subject} {_maneuver(w, meta.command)} {_speed_phrase(w, meta)}."


def _where(o: SceneObject) -> str:
    if o.side == "center":
        return {"ahead": "ahead in its path", "alongside": "right beside it in its path", "behind": "behind it",
                "beyond": "further down the road"}[o.longitudinal]
    return {"ahead": f"ahead on the {o.side}", "alongside": f"on its {o.side}", "behind": f"behind on the {o.side}",
            "beyond": f"further ahead on the {o.side}"}[o.longitudinal]


def _effect(w: _Writer, meta: MetaBehaviour, o: SceneObject, count: int) -> str:
    it = "it" if count == 1 else "them"
    if meta.command.startswith("lane_change") and o.in_ego_lane and o.longitudinal in ("ahead", "beyond"):
        return w.pick("which is why the ego moves over into the neighbouring lane", f"so the ego changes lanes to get around {it}")
    if meta.command.startswith("lane_change") and o.conflict:
        return w.pick(f"so the ego merges in with a safe gap to {it}", f"so the ego times the lane change to stay clear of {it}")
    if meta.command == "yield" or (meta.speed == "decelerate" and o.conflict):
        return w.pick(f"so the ego slows down and gives {it} room", "so the ego brakes to keep a safe gap", "which makes the ego reduce speed")
    if o.conflict:
        return w.pick(f"so the ego keeps a safe gap to {it}", f"so the ego plans its speed to stay clear of {it}", "and the ego keeps enough headway")
    if o.longitudinal == "behind":
        return w.pick(f"so the ego keeps its motion predictable for {it}", f"and {it} does not constrain the plan beyond a steady, predictable motion")
    if o.longitudinal == "beyond":
        return w.pick(f"so the ego keeps {it} in view", "which the ego keeps monitoring")
    away = {"left": "right", "right": "left"}.get(o.side, "")
    return w.pick("so the ego keeps a safe lateral margin", f"so the ego stays toward the {away} of its lane" if away else f"so the ego leaves {it} room",
                  f"and the ego passes {it} with enough clearance")


def _object_sentence(w: _Writer, meta: MetaBehaviour, o: SceneObject, count: int) -> str:
    where, effect = _where(o), _effect(w, meta, o, count)
    noun = o.noun if count == 1 else f"{o.noun}s" if not o.noun.endswith("s") else o.noun
    article = ("An" if noun[0] in "aeiou" else "A") if count == 1 else "Two" if count == 2 else w.pick("Several", "A group of")
    be = "is" if count == 1 else "are"
    if o.agent_type == "vehicle":
        if o.motion == "parked":
            text = f"{article} parked {noun} {be} standing at the roadside {where}"
            if "door_opening_vehicle" in o.classes:
                text += w.pick(", close enough that an opening door could reach the path", " and a door could swing open into the path")
            return f"{text}, {effect}."
        crossing = "is crossing the path" if o.conflict else "is travelling across the ego's direction"
        state = {"stopped": "is stopped", "same_direction": "is moving the same way", "oncoming": "is coming toward the ego", "crossing": crossing}[o.motion]
        if count > 1:
            state = state.replace("is ", "are ", 1)
        plain = f"{article} {noun} {where} {state}"
        lead = w.pick(plain, f"A vehicle {where}, a {o.noun}, {state}") if count == 1 and "vehicle" not in o.noun else plain
        if o.conflict and o.longitudinal == "ahead":
            lead += f" about {_metres(o.distance)} ahead" if o.side != "center" else f" about {_metres(o.distance)} away"
        return f"{lead}, {effect}."
    if o.agent_type == "pedestrian":
        action = w.pick("is crossing toward the path", "is stepping into the path", "walks across the path") if o.motion == "crossing" or o.side == "center" else "is walking close to the path"
        return f"{article} pedestrian {where} {action}, {effect}." if count == 1 else f"{article} pedestrians {where} are near the path, {effect}."
    if o.agent_type == "bicycle":
        ride = "crossing the path" if o.motion == "crossing" else "riding in the same direction" if o.motion == "same_direction" else "nearby"
        return f"{article} cyclist {where} is {ride}, {effect}." if count == 1 else f"{article} cyclists {where} are {ride}, {effect}."
    if o.agent_type in ("traffic_cone", "barrier", "czone_sign"):
        zone = w.pick("mark a construction zone", "narrow the usable road", "signal road works") if count > 1 else w.pick("marks road works", "signals a construction zone")
        return f"{article} {noun} {where} {zone}, {effect}."
    return f"{article} {noun} {be} lying {where} on the road, {effect}."


def _map_sentences(w: _Writer, scene: Scene, facts: CriticalFacts, meta: MetaBehaviour) -> list[str]:
    out = []
    m = facts.map
    if m is None:
        return out
    if m.light_state == "red":
        out.append(w.pick("The traffic light controlling its lane is red, so the ego must not enter the junction.",
                          "A red traffic light governs its lane and keeps the ego from proceeding."))
    elif m.light_state == "turning_red":
        out.append(w.pick("The traffic light on its lane is about to turn red, so the ego does not rush into the junction.",
                          "The light for its lane changes to red within the next seconds, which calls for caution."))
    elif m.light_state == "green":
        out.append(w.pick("The traffic light for its lane is green, so it may proceed.", "A green light on its lane allows the ego to continue."))
    if m.intersection_distance is not None:
        if m.intersection_distance <= 0.5:
            out.append(w.pick("The ego is already inside an intersection, where crossing traffic needs attention.", "It is driving through an intersection right now."))
        else:
            out.append(w.pick(f"An intersection begins about {_metres(m.intersection_distance)} ahead.",
                              f"The path reaches an intersection after about {_metres(m.intersection_distance)}."))
    if m.crosswalk_distance is not None and m.crosswalk_distance < 1.0:
        out.append(w.pick("A marked crosswalk lies right in front of the ego on the path.", "The path runs over a crosswalk immediately ahead."))
    elif m.crosswalk_distance is not None:
        out.append(w.pick(f"A marked crosswalk lies about {_metres(m.crosswalk_distance)} ahead on the path.",
                          f"The path crosses a crosswalk roughly {_metres(m.crosswalk_distance)} ahead."))
    if meta.lane_change_lanes is not None:
        a = meta.lane_change_lanes[0]
        side = "left" if meta.command == "lane_change_left" else "right"
        mark = str((scene.map.lane_left_marks if side == "left" else scene.map.lane_right_marks)[a])
        if mark and mark.upper() not in ("NONE", "UNKNOWN"):
            words = mark.lower().replace("_", " ")
            out.append(w.pick(f"The lanes are separated by a {words} line on its {side}, which the ego crosses.",
                              f"It crosses the {words} marking on its {side} to reach the neighbouring lane."))
    return out


def _intent_sentence(w: _Writer, intent: str, meta: MetaBehaviour) -> str:
    text = INTENT_TEXT.get(intent, "unknown")
    if text == "unknown":
        return w.pick("No specific navigation command is given, so the ego chooses the safest feasible motion.",
                      "Without a route command, the ego picks a feasible and safe motion.")
    agrees = (intent == "left" and meta.command in ("left_turn", "lane_change_left")) or (
        intent == "right" and meta.command in ("right_turn", "lane_change_right")) or (
        intent == "straight" and meta.command in ("straight", "lane_follow", "yield", "lane_change_left", "lane_change_right"))
    if agrees:
        return w.pick(f"This matches the navigation intent to {text}.", f"The maneuver follows the route command, {text}.", f"It is consistent with the high-level intent to {text}.")
    return w.pick(f"The high-level intent is to {text}, and this motion prepares for it safely.", f"With the route asking to {text}, the ego keeps the maneuver feasible.")


def _closing(w: _Writer, facts: CriticalFacts, meta: MetaBehaviour) -> str:
    if not any(facts.flags.values()):
        return w.pick("With no critical objects or conditions affecting the path, the ego simply makes smooth progress.",
                      "Nothing critical influences the path, so the ego drives on smoothly and efficiently.")
    if meta.speed == "decelerate":
        return w.pick("Slowing down here keeps every conflict at a comfortable distance.", "The reduced speed leaves time to react and avoids any conflict.")
    return w.pick("This keeps a safe margin to every critical object while still making steady progress.",
                  "The result is a smooth, comfortable path that stays clear of all conflicts.",
                  "The ego thus balances safety and progress.")


def _fillers(w: _Writer, meta: MetaBehaviour) -> list[str]:
    k = meta.kinematics
    out = [w.pick(f"In total it covers about {_metres(k.distance)} in four seconds.", f"It travels roughly {_metres(k.distance)} over the horizon.")
           if k.distance >= 1.0 else "It stays essentially in place over the horizon."]
    if abs(k.heading_change) > 0.1 and not meta.command.endswith("turn"):
        out.append(w.pick(f"The road bends gently to the {'left' if k.heading_change > 0 else 'right'}, and the path follows that curve.",
                          f"Its heading swings slightly to the {'left' if k.heading_change > 0 else 'right'} with the road."))
    out.append(w.pick("The motion stays smooth, without harsh steering or braking.", "Steering and speed changes remain gentle for comfort.",
                      "The ego keeps the motion comfortable and predictable for others."))
    out.append(w.pick(f"By the end of the four seconds it is moving at about {_speed(k.end_speed)}.", f"It finishes the horizon at roughly {_speed(k.end_speed)}.")
               if k.end_speed >= 0.5 else "By the end of the four seconds it is standing still.")
    out.append(w.pick("The plan keeps the ego's intention clear to the surrounding traffic.", "This leaves the surrounding traffic a clear picture of what the ego will do."))
    return out


def _group(objects: list[SceneObject]) -> list[tuple[SceneObject, int]]:
    """Merges objects of the same noun, place and motion (e.g. a row of cones) into one mention."""
    groups: dict[tuple, list[SceneObject]] = defaultdict(list)
    order = []
    for o in objects:
        key = (o.noun, o.side, o.longitudinal, o.motion, o.conflict)
        if key not in groups:
            order.append(key)
        groups[key].append(o)
    return [(groups[key][0], len(groups[key])) for key in order]


def compose(scene: Scene, facts: CriticalFacts, meta: MetaBehaviour, intent: str, sample_id: str, seed: int = 0) -> str:
    """The explanation for one sample: about ``MIN_WORDS`` .. ``MAX_WORDS`` words, deterministic in (seed, sample_id).

    Sentences carry a priority: the opening, the first mention of every "yes" class and the map facts are
    kept; further objects, the lane marking, the intent and the closing are dropped (in that reverse order)
    when the text runs long; detail sentences are added when it runs short.
    """
    w = _Writer(sample_rng(seed, sample_id))
    opening = (0, _opening(w, meta))
    objects = []
    covered: set[str] = set()
    for o, n in _group(facts.objects)[:MAX_OBJECT_SENTENCES]:
        new = not set(o.classes) <= covered
        covered.update(o.classes)
        objects.append((0 if new else 1, _object_sentence(w, meta, o, n)))
    context = [(0 if i < len(_map_sentences_core(facts)) else 1, t) for i, t in enumerate(_map_sentences(w, scene, facts, meta))]
    middle = objects + context if w.rng.random() < 0.6 else context + objects
    tail = [(2, _intent_sentence(w, intent, meta)), (2, _closing(w, facts, meta))]
    if w.rng.random() < 0.5:
        tail.reverse()
    sentences = [opening] + middle + tail
    for extra in _fillers(w, meta):
        if _words(sentences) >= MIN_WORDS:
            break
        sentences.insert(len(sentences) - 1, (3, extra))
    for level in (3, 2, 1):
        while _words(sentences) > MAX_WORDS and any(p == level for p, _ in sentences):
            last = max(i for i, (p, _) in enumerate(sentences) if p == level)
            sentences.pop(last)
    text = " ".join(t for _, t in sentences)
    if find_numeric_triples(text):
        raise ValueError(f"sample {sample_id}: explanation contains a numeric triple: {text!r}")
    return text


def _map_sentences_core(facts: CriticalFacts) -> list[str]:
    """The map facts behind ``traffic_element`` (light, intersection, crosswalk), one entry each."""
    m = facts.map
    if m is None:
        return []
    return [k for k, v in (("light", m.light_state), ("intersection", m.intersection_distance), ("crosswalk", m.crosswalk_distance)) if v is not None]


def _words(sentences: list[tuple[int, str]]) -> int:
    return sum(len(t.split()) for _, t in sentences)
