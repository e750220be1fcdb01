"""The VLM teacher path: a Poutine-style labelling prompt per sample, validated answers, retries.

Poutine-style (curious-vla-formats §3): the teacher sees the front image with the sample's future drawn
on it, the past and future poses with speeds, and here also the scene facts the rules derived relative
to the sample's swept path; it answers the released JSON without the trajectory (``critical_objects``,
``explanation``, ``meta_behaviour``). The sample's own normalized trajectory is appended afterwards.
Poses in the prompt are NAVSIM ego rear-axle frame at t0 (x forward, y left; metres, radians).

Each answer is parsed and validated (:func:`answer.parse_answer_text`); an invalid or failed answer is
asked again with the rejection reason appended, up to ``max_attempts`` times. Every rejection is kept
in :class:`TeacherResult.errors` so the stage can record it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from fte_pipeline.cot.answer import AnswerError, load_json, validate_answer
from fte_pipeline.cot.behaviour import MetaBehaviour
from fte_pipeline.cot.objects import CriticalFacts, SceneObject
from fte_pipeline.cot.path import densify
from fte_pipeline.cot.vocab import CRITICAL_OBJECT_CLASSES, INTENT_TEXT, META_COMMANDS, SPEEDS
from fte_pipeline.cot.prompt import format_number, history_text
from fte_pipeline.scene.datatypes import Camera, Scene
from fte_pipeline.vlm.base import VLMBackend, VLMRequest

TEACHER_SYSTEM = "You are an expert driving instructor who labels driving data for training autonomous vehicles."

_CLASS_HELP = (
    "A vehicle can be a car, bus, truck, motorcyclist, scooter, etc. traffic_element includes traffic signs and traffic "
    "lights. road_hazard may include hazardous road conditions, road debris, obstacles, etc. A conflicting_vehicle is a "
    "vehicle that may potentially conflict with the ego's future path; a nearby_vehicle is close to the path without "
    "conflicting with it. construction covers cones, barriers and road works. door_opening_vehicle is a parked vehicle "
    "whose opening door could reach the path."
)


@dataclass
class TeacherItem:
    """One sample to label: its scene, trajectory (8, 3), intent, id and the rules' facts."""

    scene: Scene
    poses: np.ndarray
    intent: str
    sample_id: str
    facts: CriticalFacts
    meta: MetaBehaviour
    seed: int = 0


@dataclass
class TeacherResult:
    """The teacher's validated answer (three keys, no trajectory) or None, with every rejection.

    Attributes:
        answer: ``{"critical_objects", "explanation", "meta_behaviour"}`` or None after ``attempts`` failures.
        attempts: requests sent for this sample.
        errors: one message per rejected attempt (backend error or schema violation).
        raw: the last response text.
        model: the model that answered.
    """

    answer: dict[str, Any] | None
    attempts: int
    errors: list[str] = field(default_factory=list)
    raw: str = ""
    model: str = ""


def draw_trajectory(camera: Camera, poses: np.ndarray) -> bytes:
    """The camera JPEG with the (8, 3) trajectory drawn as a green ground line (points behind the camera skipped)."""
    image = cv2.imdecode(np.frombuffer(camera.jpeg, dtype=np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"camera {camera.name}: JPEG does not decode")
    dense = densify(poses)
    pts = np.column_stack([dense[:, :2], np.zeros(len(dense)), np.ones(len(dense))])
    cam = (np.linalg.inv(camera.sensor2ego) @ pts.T).T[:, :3]
    front = cam[:, 2] > 0.5
    if front.sum() >= 2:
        uvw = (camera.intrinsics @ cam[front].T).T
        uv = np.round(uvw[:, :2] / uvw[:, 2:3]).astype(np.int32)
        thickness = max(2, image.shape[1] // 200)
        cv2.polylines(image, [uv.reshape(-1, 1, 2)], False, (0, 200, 0), thickness, lineType=cv2.LINE_AA)
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])
    if not ok:
        raise ValueError(f"camera {camera.name}: JPEG encoding failed")
    return buf.tobytes()


def _object_line(o: SceneObject) -> str:
    where = {"center": "in line with the path", "left": "left of the path", "right": "right of the path"}[o.side]
    along = {"ahead": f"about {o.distance:.0f} m ahead", "alongside": "beside the ego", "behind": "behind the ego",
             "beyond": f"about {o.distance:.0f} m ahead, beyond the end of the planned path"}[o.longitudinal]
    motion = {"parked": "parked beside the road", "stopped": "stopped", "static": "static", "same_direction": "moving in the same direction",
              "oncoming": "oncoming", "crossing": "moving across the ego's direction", "walking": "walking"}[o.motion]
    if o.conflict:
        relation = "enters the ego's swept path"
    elif o.gap > 0:
        relation = f"stays {o.gap:.1f} m clear of the ego's swept path"
    else:
        relation = "does not meet the ego's swept path in time"
    return f"   - {o.noun}, {along}, {where}, {motion}, {relation} (supports: {', '.join(o.classes)})"


def teacher_prompt(item: TeacherItem) -> str:
    """The user text of the labelling request for one sample."""
    scene, poses, kin = item.scene, np.asarray(item.poses), item.meta.kinematics
    full = np.vstack([np.zeros(3), poses])
    speeds = np.linalg.norm(np.diff(full[:, :2], axis=0), axis=-1) / 0.5
    future = ", ".join(
        f"   - t+{i + 1}: ({format_number(x)}, {format_number(y)}, {format_number(h)}) at {v:.1f} m/s" for i, ((x, y, h), v) in enumerate(zip(poses, speeds))
    )
    facts = [_object_line(o) for o in item.facts.objects[:8]]
    m = item.facts.map
    if m is not None:
        if m.light_state is not None:
            facts.append(f"   - a traffic light controls a lane of the path; state: {m.light_state.replace('_', ' ')}")
        if m.intersection_distance is not None:
            facts.append("   - the ego is inside an intersection" if m.intersection_distance <= 0.5
                         else f"   - the path enters an intersection about {m.intersection_distance:.0f} m ahead")
        if m.crosswalk_distance is not None:
            facts.append(f"   - the path crosses a crosswalk about {m.crosswalk_distance:.0f} m ahead")
    image_line = (
        "- 1 front-view image of the ego-vehicle at the present timestep; the planned future trajectory is drawn on it as a green line\n"
        if scene.camera is not None else "- no camera image is available for this sample; rely on the facts below\n"
    )
    return (
        "You are labelling one driving sample. The expert driver executed the planned trajectory below; explain it.\n"
        "Input:\n" + image_line
        + f"- High-level intent: {INTENT_TEXT.get(item.intent, 'unknown')}\n"
        + f"- 1.5-second past trajectory (3 steps at 2 Hz): {history_text(scene.ego.history_poses)}\n"
        + f"- Current speed: {kin.start_speed:.1f} m/s; speed over the last planned second: {kin.end_speed:.1f} m/s; "
        + f"heading change over the plan: {kin.heading_change:+.2f} rad\n"
        + f"- Planned 4-second future trajectory (8 steps at 2 Hz) with speeds: {future}\n"
        + "Each trajectory point format: (x:float, y:float, heading:float), x forward, y left, metres and radians.\n"
        + "- Facts from the HD map and the tracked objects, relative to the ego box swept along the planned trajectory:\n"
        + ("\n".join(facts) if facts else "   - no tracked object or map condition is close to the path") + "\n"
        + f"- Geometric reference labels (override them if the image shows otherwise): speed {item.meta.speed}, command {item.meta.command}\n"
        + "\nTask 1: Critical Objects and Conditions Detection\n"
        + "Decide whether at least one critical instance of each class could influence this trajectory (no omissions). "
        + _CLASS_HELP + ' Output "yes" or "no" for every class: ' + ", ".join(CRITICAL_OBJECT_CLASSES) + ".\n"
        + "\nTask 2: Natural Language Explanation\n"
        + "In about 100 words, describe the planned trajectory and explain why the expert driver executes it. Mention only "
        + 'the classes you marked "yes", name the objects that shaped the trajectory and where they are (for example "the parked '
        + 'truck on the right"), and do not invent objects or conditions. Write no coordinates and no bracketed lists of numbers.\n'
        + "\nTask 3: Meta-Behaviour Selection\n"
        + f"Choose exactly one speed from {{ {', '.join(SPEEDS)} }} and one command from {{ {', '.join(META_COMMANDS)} }} that "
        + "best summarise the planned trajectory; use 'other' sparingly.\n"
        + "\nOutput format (strict JSON, no extra keys, no markdown code fences, no commentary):\n"
        + '{"critical_objects": {' + ", ".join(f'"{c}": "yes | no"' for c in CRITICAL_OBJECT_CLASSES) + '}, '
        + '"explanation": "...", "meta_behaviour": {"speed": "...", "command": "..."}}\n'
    )


def validate_teacher_answer(text: str) -> dict[str, Any]:
    """A teacher answer: strict JSON with the three CoT keys in order (a ``future_trajectory`` it adds is dropped)."""
    obj = load_json(text)
    if isinstance(obj, dict):
        obj.pop("future_trajectory", None)
    return validate_answer(obj, require_trajectory=False)


class Teacher:
    """Labels samples with a VLM backend, validating and retrying each answer."""

    def __init__(self, backend: VLMBackend, max_attempts: int = 3, max_tokens: int = 1024, temperature: float = 0.0):
        if max_attempts < 1:
            raise ValueError("cot.max_attempts must be >= 1")
        self.backend, self.max_attempts, self.max_tokens, self.temperature = backend, max_attempts, max_tokens, temperature

    def request(self, item: TeacherItem, attempt: int, feedback: str | None) -> VLMRequest:
        prompt = teacher_prompt(item)
        if feedback:
            prompt += f"\nYour previous answer was rejected: {feedback}\nReply again with only the corrected strict JSON object.\n"
        images = [draw_trajectory(item.scene.camera, item.poses)] if item.scene.camera is not None else []
        return VLMRequest(prompt=prompt, images=images, system=TEACHER_SYSTEM, max_tokens=self.max_tokens, temperature=self.temperature,
                          seed=item.seed + attempt if self.temperature > 0 else None, key=item.sample_id)

    def label(self, items: list[TeacherItem]) -> list[TeacherResult]:
        """One result per item, same order; pending items are re-asked together, one batch per attempt."""
        results = [TeacherResult(None, 0, model=self.backend.model) for _ in items]
        pending, feedback = list(range(len(items))), {}
        for attempt in range(self.max_attempts):
            if not pending:
                break
            responses = self.backend.generate([self.request(items[i], attempt, feedback.get(i)) for i in pending])
            still = []
            for i, resp in zip(pending, responses):
                res = results[i]
                res.attempts += 1
                res.raw, res.model = resp.text, resp.model or res.model
                if not resp.ok:
                    res.errors.append(f"attempt {attempt + 1}: backend error: {resp.error}")
                    still.append(i)
                    continue
                try:
                    res.answer = validate_teacher_answer(resp.text)
                except AnswerError as exc:
                    res.errors.append(f"attempt {attempt + 1}: {exc}")
                    feedback[i] = str(exc)
                    still.append(i)
            pending = still
        return results
