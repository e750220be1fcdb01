"""nuScenes CAM_FRONT frames from mmdetection3d info pickles, attached to ScenarioNet recordings.

An mmdetection3d (v1.1 "info_version") nuScenes info file is a pickle ``{metainfo, data_list}``;
each sample has ``timestamp`` (s), ``ego2global`` (4, 4), ``lidar_points.lidar2ego`` and
``images[CAM]`` with ``img_path``, ``cam2img`` (3, 3 intrinsics), ``cam2ego`` (4, 4) and
``lidar2cam`` (4, 4). It is read with the restricted unpickler. The nuScenes ego frame is the
rear-axle frame (x forward, y left), so ``cam2ego`` is already the camera -> rear-axle transform
(camera axes x right, y down, z forward); without it, ``lidar2ego @ inv(lidar2cam)`` is used, an
approximation: mmdetection3d's ``lidar2cam`` also holds the ego motion between the lidar and camera
timestamps (0.33 m for the bundled frame at 8.6 m/s).

ScenarioNet recordings carry no absolute timestamps or sample tokens, so a frame is matched to a
recording step by its ego pose: the step whose rear-axle pose is nearest to the frame's
``ego2global`` (within ``MAX_MATCH_DISTANCE`` and ``MAX_MATCH_HEADING``), on the same capture
date (the log name starts ``nXXX-YYYY-MM-DD``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from fte_pipeline.geometry.se2 import wrap_angle
from fte_pipeline.scene.datatypes import Camera
from fte_pipeline.sources.base import Recording, SourceError
from fte_pipeline.sources.safe_pickle import load_pickle

CAMERA_NAME = "CAM_FRONT"
#: metres between a frame's ego position and the matched recording step.
MAX_MATCH_DISTANCE = 1.0
#: radians between a frame's ego heading and the matched recording step.
MAX_MATCH_HEADING = 0.2

_DATE = re.compile(r"(\d{4}-\d{2}-\d{2})")


@dataclass
class CameraFrame:
    """A front-camera frame with the ego pose it was taken at.

    Attributes:
        camera: the frame (JPEG bytes, intrinsics, sensor2ego).
        ego_pose: (3,) global rear-axle x, y, heading at the sample.
        timestamp_us: camera exposure time, microseconds (nuScenes clock).
        date: capture date "YYYY-MM-DD" from the log name ("" if unknown).
        origin: the info file it came from.
    """

    camera: Camera
    ego_pose: np.ndarray
    timestamp_us: int
    date: str
    origin: str


def _matrix(value, shape: tuple[int, int], path: Path, field: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape or not np.isfinite(arr).all():
        raise SourceError(path, f"expected a finite {shape} matrix, got shape {arr.shape}", field=field)
    return arr


def jpeg_size(data: bytes, path: Path) -> tuple[int, int]:
    """(width, height) of a JPEG (decoded once to check that it is a readable image)."""
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED) if data[:2] == b"\xff\xd8" else None
    if image is None:
        raise SourceError(path, "not a readable JPEG image")
    return int(image.shape[1]), int(image.shape[0])


def load_info_frames(info_path: str | Path, image_dir: str | Path | None = None) -> list[CameraFrame]:
    """The CAM_FRONT frames of an info pickle whose JPEG exists in ``image_dir`` (default: beside the pickle)."""
    info_path = Path(info_path)
    image_dir = Path(image_dir) if image_dir else info_path.parent
    info = load_pickle(info_path)
    samples = info.get("data_list") if isinstance(info, dict) else None
    if not isinstance(samples, list):
        raise SourceError(info_path, "expected an mmdetection3d info dict with a 'data_list' list", field="data_list")
    date_match = _DATE.search(info_path.stem)
    frames = []
    for k, sample in enumerate(samples):
        cam = (sample.get("images") or {}).get(CAMERA_NAME)
        if not cam or not cam.get("img_path"):
            continue
        image = image_dir / Path(str(cam["img_path"])).name
        if not image.is_file():
            continue
        field = f"data_list[{k}].images.{CAMERA_NAME}"
        intrinsics = _matrix(cam.get("cam2img"), (3, 3), info_path, f"{field}.cam2img")
        if cam.get("cam2ego") is not None:
            sensor2ego = _matrix(cam["cam2ego"], (4, 4), info_path, f"{field}.cam2ego")
        else:
            lidar2cam = _matrix(cam.get("lidar2cam"), (4, 4), info_path, f"{field}.lidar2cam")
            lidar2ego = _matrix((sample.get("lidar_points") or {}).get("lidar2ego"), (4, 4), info_path, f"data_list[{k}].lidar_points.lidar2ego")
            sensor2ego = lidar2ego @ np.linalg.inv(lidar2cam)
        ego2global = _matrix(sample.get("ego2global"), (4, 4), info_path, f"data_list[{k}].ego2global")
        jpeg = image.read_bytes()
        width, height = jpeg_size(jpeg, image)
        stamp = cam.get("timestamp", sample.get("timestamp"))
        if stamp is None:
            raise SourceError(info_path, "frame without a timestamp", field=f"{field}.timestamp")
        frames.append(
            CameraFrame(
                camera=Camera(name=CAMERA_NAME, jpeg=jpeg, width=width, height=height, intrinsics=intrinsics, sensor2ego=sensor2ego),
                ego_pose=np.array([ego2global[0, 3], ego2global[1, 3], np.arctan2(ego2global[1, 0], ego2global[0, 0])]),
                timestamp_us=int(round(float(stamp) * 1e6)),
                date=date_match.group(1) if date_match else "",
                origin=str(info_path),
            )
        )
    return frames


def load_camera_frames(camera_dir: str | Path) -> list[CameraFrame]:
    """The frames of every mmdetection3d info pickle in ``camera_dir`` (images in the same folder), sorted by file."""
    frames = []
    for path in sorted(Path(camera_dir).glob("*.pkl")):
        if not path.name.startswith(("sd_", "dataset_summary", "dataset_mapping")):  # ScenarioNet's own files
            frames += load_info_frames(path, camera_dir)
    return frames


def matching_step(frame: CameraFrame, rec: Recording, date: str = "") -> int | None:
    """The step of ``rec`` at which ``frame`` was taken, or None when no step's ego pose matches.

    ``date`` is the recording's capture date; when both are known they must agree (map frames of
    different cities overlap numerically).
    """
    if date and frame.date and date != frame.date:
        return None
    dist = np.linalg.norm(rec.ego_poses[:, :2] - frame.ego_pose[:2], axis=1)
    step = int(np.argmin(dist))
    if dist[step] > MAX_MATCH_DISTANCE or abs(float(wrap_angle(rec.ego_poses[step, 2] - frame.ego_pose[2]))) > MAX_MATCH_HEADING:
        return None
    return step
