"""The VLM's BEV raster: ego-up geometry, layers, determinism, PNG size."""

from __future__ import annotations

import cv2
import numpy as np
from test_filter_heuristic import road_scene

from fte_pipeline.filter.bev_view import BevParams, bev_png, render_bev
from fte_pipeline.vlm.images import image_format


def test_raster_geometry_and_layers():
    p = BevParams()
    scene = road_scene(num_lanes=2, ego_lane=0, agents=[(15.0, -3.5, "vehicle"), (10.0, 6.0, "pedestrian")])
    img = render_bev(scene, p)
    assert img.shape == (p.size, p.size, 3) and img.dtype == np.uint8

    def px(x: float, y: float) -> tuple[int, int]:
        return int(round(p.size * p.ego_row - x / p.meters_per_pixel)), int(round(p.size / 2 - y / p.meters_per_pixel))

    assert tuple(img[px(0.5, 0.6)]) == (0, 0, 255)  # the ego box is red (BGR)
    assert tuple(img[px(15.0, -3.5)]) == (230, 140, 40)  # the vehicle in the right lane
    assert tuple(img[px(10.0, 6.0)]) == (0, 150, 255)  # the pedestrian
    assert tuple(img[px(-20.0, -2.7)]) == (100, 100, 100)  # lane surface behind the ego
    assert tuple(img[px(30.0, 30.0)]) == (20, 20, 20)  # off-road
    # the dashed divider between the lanes: some but not all pixels along y = -1.75 are white
    row = np.array([img[px(x, -1.75)] for x in np.arange(-20.0, 40.0, 0.2)])
    white = (row > 200).all(axis=1)
    assert 0.2 < white.mean() < 0.8


def test_png_is_deterministic_small_and_decodable():
    scene = road_scene(num_lanes=3, ego_lane=1, branch_at=25.0, red=("left",))
    data = bev_png(scene)
    assert data == bev_png(scene) and image_format(data) == "png" and len(data) < 200_000
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert np.array_equal(decoded, render_bev(scene))
    # the red connector is drawn in red
    assert ((decoded == (40, 40, 230)).all(axis=2)).sum() > 20


def test_pseudo_front_view_and_view_selection():
    from fte_pipeline.filter.front_view import FrontParams, front_png, render_front
    from fte_pipeline.filter.stage import scene_image

    scene = road_scene(num_lanes=2, ego_lane=0, agents=[(20.0, 0.0, "vehicle")])
    p = FrontParams()
    img = render_front(scene, p)
    assert img.shape == (p.height, p.width, 3)
    assert tuple(img[5, 5]) == (200, 170, 140)  # sky
    assert tuple(img[p.height - 5, p.width // 2]) == (100, 100, 100)  # the ego lane right in front
    assert tuple(img[p.height // 2 + 3, p.width // 2]) == (230, 140, 40)  # the vehicle 20 m ahead, on the horizon line
    assert front_png(scene) == front_png(scene)
    assert scene_image(scene, "pseudo_front")[1] == "pseudo_front" and scene_image(scene, "auto")[1] == "bev"
    with_camera = road_scene(with_camera=True)
    assert scene_image(with_camera, "auto") == (with_camera.camera.jpeg, "camera")
    assert scene_image(with_camera, "bev")[1] == "bev"
