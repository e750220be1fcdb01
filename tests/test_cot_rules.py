"""Rules backend properties: classes against the swept path, meta-behaviour, grounded varied explanations."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cot_fixtures import agent, braking, left_change, make_scene, sample_scenes, straight_poses
from fte_pipeline.cot.answer import dumps, validate_answer
from fte_pipeline.cot.rules import derive
from fte_pipeline.scene.trajectory_text import find_numeric_triples, navtrain_stats, parse_trajectory

STATS = navtrain_stats()


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    found = sample_scenes(tmp_path_factory)
    if not found:
        pytest.skip("no bundled AV2 sample")
    return found


def _yes(answer):
    return {k for k, v in answer["critical_objects"].items() if v == "yes"}


def test_lane_change_into_left_neighbour_is_lane_change_left(scenes):
    tried = 0
    for scene in scenes:
        poses = left_change(scene)
        if poses is None:
            continue
        d = derive(scene, poses, "left", f"{scene.token}:left:1:0", STATS)
        assert d.answer["meta_behaviour"]["command"] == "lane_change_left", scene.token
        assert "left" in d.answer["explanation"]
        human = derive(scene, scene.ego.future_poses, "straight", f"{scene.token}:human", STATS)
        assert human.answer["meta_behaviour"]["command"] not in ("lane_change_left", "lane_change_right")
        tried += 1
    assert tried >= 2


def test_braking_expansion_is_decelerate_and_human_turn_is_a_turn(scenes):
    moving = [s for s in scenes if np.linalg.norm(s.ego.velocity) > 5]
    assert moving
    for scene in moving[:6]:
        v0 = float(np.linalg.norm(scene.ego.velocity))
        d = derive(scene, braking(scene.ego.future_poses, v0, 3.0), scene.ego.command_name, f"{scene.token}:brake", STATS)
        assert d.answer["meta_behaviour"]["speed"] == "decelerate"
        assert any(word in d.answer["explanation"] for word in ("brak", "slow", "stop", "halt", "eases off"))
    turning = [s for s in scenes if abs(s.ego.future_poses[-1, 2]) > 0.7]
    assert turning
    for scene in turning:
        d = derive(scene, scene.ego.future_poses, scene.ego.command_name, f"{scene.token}:human", STATS)
        want = "left_turn" if scene.ego.future_poses[-1, 2] > 0 else "right_turn"
        assert d.answer["meta_behaviour"]["command"] == want


def test_answers_on_real_scenes_are_valid_grounded_and_triple_free(scenes):
    texts = []
    for scene in scenes:
        d = derive(scene, scene.ego.future_poses, scene.ego.command_name, f"{scene.token}:human", STATS)
        text = dumps(d.answer)
        validate_answer(json.loads(text))
        expl = d.answer["explanation"]
        assert find_numeric_triples(expl) == []
        # the eval parser scans the whole answer: the only triples it finds are the 8 trajectory tuples
        assert len(find_numeric_triples(text)) == 8
        np.testing.assert_allclose(parse_trajectory(text) * STATS.std + STATS.mean, scene.ego.future_poses, atol=0.005 * STATS.std.max() + 1e-9)
        assert 70 <= len(expl.split()) <= 120
        for o in d.facts.objects[:2]:
            assert o.noun.split()[-1] in expl, (scene.token, o.noun, expl)
        # every yes class is supported by an object or a map fact, and no object of a "no" class is described
        supported = {c for o in d.facts.objects for c in o.classes}
        assert _yes(d.answer) - {"traffic_element"} == supported
        texts.append(expl)
    openings = {t.split(" ")[0:3].__str__() for t in texts}
    assert len(set(texts)) == len(texts) and len(openings) >= 3


def test_classes_follow_the_swept_path_not_the_scene():
    """The same parked truck and crossing pedestrian matter to one trajectory and not to another."""
    fut = straight_poses(8.0)
    actors = [
        agent("vehicle", (24, -3.0), (0, 0), (8.0, 2.5, 3.0)),  # parked truck at the kerb, right
        agent("pedestrian", (30, -7), (0, 1.6), (0.6, 0.6, 1.7)),  # crosses x = 30 within 5 s
        agent("traffic_cone", (18, -1.9), (0, 0), (0.4, 0.4, 0.7)),
        agent("traffic_cone", (21, -1.9), (0, 0), (0.4, 0.4, 0.7)),
        agent("vehicle", (10, 7.0), (-8, 0), (4.6, 1.9, 1.5), heading=np.pi),  # oncoming, two lanes over
    ]
    scene = make_scene("a1b2c3d4e5f60708", 8.0, fut, actors, crosswalk_x=28)
    full = derive(scene, fut, "straight", "a1b2c3d4e5f60708:human", STATS)
    yes = _yes(full.answer)
    assert {"nearby_vehicle", "conflicting_pedestrian", "construction", "traffic_element", "door_opening_vehicle"} <= yes
    assert "conflicting_vehicle" not in yes
    expl = full.answer["explanation"]
    assert "parked truck" in expl and "right" in expl and "pedestrian" in expl and "crosswalk" in expl
    oncoming = [o for o in full.facts.objects if o.motion == "oncoming"]
    assert not oncoming  # 6 m away laterally: not nearby
    stop = derive(scene, braking(fut, 8.0, 4.0), "straight", "a1b2c3d4e5f60708:brake", STATS)
    stop_yes = _yes(stop.answer)
    assert stop.answer["meta_behaviour"]["speed"] == "decelerate"
    assert "conflicting_pedestrian" not in stop_yes and "traffic_element" not in stop_yes  # both lie past the stopping point
    assert "pedestrian" not in stop.answer["explanation"] and "crosswalk" not in stop.answer["explanation"]


def test_lead_vehicle_conflicts_and_hand_built_lane_change():
    lead = [agent("vehicle", (18, 0.0), (3.0, 0), (4.5, 1.9, 1.5))]
    fut = straight_poses(8.0, -1.2)
    scene = make_scene("0011223344556677", 8.0, fut, lead)
    d = derive(scene, fut, "straight", "0011223344556677:human", STATS)
    assert "conflicting_vehicle" in _yes(d.answer) and d.answer["meta_behaviour"] == {"speed": "decelerate", "command": "lane_follow"}
    assert "car ahead" in d.answer["explanation"] or "vehicle ahead" in d.answer["explanation"]
    change = straight_poses(8.0, 0.0, 3.5)
    d2 = derive(scene, change, "straight", "0011223344556677:straight:1:0", STATS)
    assert d2.answer["meta_behaviour"]["command"] == "lane_change_left"
    assert "dashed white" in d2.answer["explanation"]
    right = derive(scene, straight_poses(8.0, 0.0, -3.5), "straight", "0011223344556677:straight:1:1", STATS)
    assert right.answer["meta_behaviour"]["command"] != "lane_change_left"


def test_wording_is_deterministic_and_seeded_by_sample_id(scenes):
    scene = scenes[0]
    a = derive(scene, scene.ego.future_poses, "straight", "x:human", STATS, seed=0).answer
    b = derive(scene, scene.ego.future_poses, "straight", "x:human", STATS, seed=0).answer
    assert dumps(a) == dumps(b)
    variants = {derive(scene, scene.ego.future_poses, "straight", f"x:{i}", STATS).answer["explanation"] for i in range(8)}
    assert len(variants) >= 4
    assert all(v.split()[0] for v in variants)


def test_lane_change_found_geometrically_without_neighbour_links():
    fut = straight_poses(8.0)
    scene = make_scene("8899aabbccddeeff", 8.0, fut, [])
    scene.map.lane_left_neighbors[:] = -1
    scene.map.lane_right_neighbors[:] = -1
    d = derive(scene, straight_poses(8.0, 0.0, 3.5), "left", "8899aabbccddeeff:left:1:0", STATS)
    assert d.answer["meta_behaviour"]["command"] == "lane_change_left"
    assert derive(scene, fut, "straight", "8899aabbccddeeff:human", STATS).answer["meta_behaviour"]["command"] == "lane_follow"


def test_red_light_cyclist_and_obstacle():
    from fte_pipeline.scene.datatypes import TrafficLights

    red = TrafficLights(np.array(["ego_lane"], dtype=object), np.ones((1, 9), dtype=bool))
    stop = straight_poses(6.0, -3.0)
    cyclist = agent("bicycle", (6, -2.4), (5.0, 0), (1.8, 0.6, 1.7))
    scene = make_scene("1234123412341234", 6.0, stop, [cyclist], lights=red)
    d = derive(scene, stop, "straight", "1234123412341234:human", STATS)
    assert {"traffic_element", "cyclist"} <= _yes(d.answer)
    assert d.answer["meta_behaviour"] == {"speed": "decelerate", "command": "yield"}
    assert "red" in d.answer["explanation"] and "cyclist" in d.answer["explanation"]
    debris = agent("generic_object", (20, 0.2), (0, 0), (1.0, 1.0, 0.5))
    scene2 = make_scene("4321432143214321", 8.0, straight_poses(8.0), [debris])
    around = derive(scene2, straight_poses(8.0, 0.0, 3.5), "straight", "4321432143214321:straight:1:0", STATS)
    assert "road_hazard" in _yes(around.answer) and around.answer["meta_behaviour"]["command"] == "lane_change_left"
    obstacle_sentence = around.answer["explanation"].split("obstacle")[1].split(".")[0]
    assert "neighbouring lane" in obstacle_sentence or "changes lanes" in obstacle_sentence  # named as the reason
    far = make_scene("4321432143214322", 8.0, straight_poses(8.0), [agent("generic_object", (20, 9.0), (0, 0), (1.0, 1.0, 0.5))])
    assert "road_hazard" not in _yes(derive(far, straight_poses(8.0), "straight", "x", STATS).answer)


def test_a_drift_into_the_left_lane_and_back_is_no_lane_change():
    scene = make_scene("5566778899aabbcc", 8.0, straight_poses(8.0), [])
    t = np.arange(1, 9) * 0.5
    y = 3.5 * np.sin(np.pi * t / 4.0)
    weave = np.column_stack([8.0 * t, y, np.arctan2(np.gradient(y, 8.0 * t), 1.0)])
    assert derive(scene, weave, "straight", "5566778899aabbcc:straight:1:2", STATS).answer["meta_behaviour"]["command"] == "lane_follow"
