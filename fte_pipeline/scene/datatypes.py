"""Canonical scene: one NAVSIM-style sample at a "current" frame t0.

Every array is in the **ego rear-axle local frame at t0** (x forward, y left, z up), in
metres, radians and seconds, unless a docstring says otherwise. Headings are yaw angles
wrapped to [-pi, pi). Ragged collections (polylines of differing length, adjacency lists)
use compressed-row storage: ``values`` of all items concatenated plus ``offsets`` of
length ``num_items + 1`` (item ``i`` is ``values[offsets[i]:offsets[i + 1]]``).

Time grids (module constants):

* ego history: ``EGO_HISTORY_TIMES`` = -1.5, -1.0, -0.5, 0.0 s (NAVSIM's 4 history frames).
* ego future: ``EGO_FUTURE_TIMES`` = 0.5 ... 4.0 s (8 poses, NAVSIM ``TrajectorySampling``).
* agents: ``AGENT_TIMES`` = -1.5 ... 5.0 s at 0.1 s (66 steps, ``AGENT_T0_INDEX`` = 15 is t0);
  the 5 s future is what the v1.1 PDM scorer's time-to-collision check observes.
* traffic lights: ``TRAFFIC_LIGHT_TIMES`` = 0.0 ... 4.0 s at 0.5 s (NAVSIM's 2 Hz frames).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

EGO_HISTORY_TIMES = np.array([-1.5, -1.0, -0.5, 0.0])
EGO_FUTURE_TIMES = np.arange(1, 9) * 0.5
AGENT_DT = 0.1
AGENT_T0_INDEX = 15
AGENT_TIMES = np.round(np.arange(-15, 51) * AGENT_DT, 6)
TRAFFIC_LIGHT_TIMES = np.arange(0, 9) * 0.5

NUM_HISTORY = len(EGO_HISTORY_TIMES)
NUM_FUTURE = len(EGO_FUTURE_TIMES)
NUM_AGENT_STEPS = len(AGENT_TIMES)

#: NAVSIM driving command order; the command is a one-hot over these.
COMMANDS = ("left", "straight", "right", "unknown")

#: NAVSIM / nuPlan object classes. The first three are dynamic agents, the rest static objects.
AGENT_TYPES = ("vehicle", "pedestrian", "bicycle")
STATIC_TYPES = ("traffic_cone", "barrier", "czone_sign", "generic_object")
OBJECT_TYPES = AGENT_TYPES + STATIC_TYPES


class MapLayer(IntEnum):
    """Semantic layer of an area polygon, mirroring nuPlan's ``SemanticMapLayer`` roles.

    The PDM score treats ROADBLOCK, INTERSECTION, CARPARK_AREA and DRIVABLE_AREA as drivable;
    lanes (LANE, LANE_CONNECTOR) count for multiple-lanes / oncoming-traffic checks only.
    """

    LANE = 0
    LANE_CONNECTOR = 1
    ROADBLOCK = 2
    INTERSECTION = 3
    CARPARK_AREA = 4
    DRIVABLE_AREA = 5
    CROSSWALK = 6


DRIVABLE_LAYERS = (MapLayer.ROADBLOCK, MapLayer.INTERSECTION, MapLayer.CARPARK_AREA, MapLayer.DRIVABLE_AREA)


@dataclass
class Ragged:
    """A list of variable-length arrays in compressed-row form.

    Attributes:
        values: (V, *item_shape) concatenated items (e.g. (V, 2) points, or (V,) ints).
        offsets: (N + 1,) int64, ``offsets[0] == 0`` and ``offsets[-1] == V``.
    """

    values: np.ndarray
    offsets: np.ndarray

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def __getitem__(self, i: int) -> np.ndarray:
        return self.values[self.offsets[i] : self.offsets[i + 1]]

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def lengths(self) -> np.ndarray:
        """(N,) number of values in each item."""
        return np.diff(self.offsets)

    @classmethod
    def from_list(cls, items, item_shape: tuple[int, ...] = (2,), dtype=np.float64) -> "Ragged":
        """Builds from a sequence of arrays shaped (n_i, *item_shape)."""
        arrays = [np.asarray(a, dtype=dtype).reshape((-1,) + item_shape) for a in items]
        lengths = np.array([len(a) for a in arrays], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        values = np.concatenate(arrays, axis=0) if arrays else np.zeros((0,) + item_shape, dtype=dtype)
        return cls(values=values.astype(dtype, copy=False), offsets=offsets)

    @classmethod
    def empty(cls, item_shape: tuple[int, ...] = (2,), dtype=np.float64) -> "Ragged":
        return cls(values=np.zeros((0,) + item_shape, dtype=dtype), offsets=np.zeros(1, dtype=np.int64))

    def take(self, indices: np.ndarray) -> "Ragged":
        """A new Ragged holding items ``indices`` in that order."""
        return Ragged.from_list([self[int(i)] for i in indices], self.values.shape[1:], self.values.dtype)


@dataclass
class EgoState:
    """The ego vehicle: logged history, state at t0, the logged (human) future, and the command.

    Attributes:
        history_poses: (4, 3) x, y, heading at ``EGO_HISTORY_TIMES``; the last row is (0, 0, 0).
        history_velocities: (4, 2) vx, vy of the rear axle in the body frame of each history frame, m/s.
        history_accelerations: (4, 2) ax, ay in the body frame of each history frame, m/s^2.
        future_poses: (8, 3) the logged future at ``EGO_FUTURE_TIMES`` (the human GT trajectory).
        size: (3,) length, width, height of the real vehicle, metres.
        command: (4,) int8 one-hot in ``COMMANDS`` order (left, straight, right, unknown).
        command_source: "log" (given by the source), "route" (from a map route), or "gt_future"
            (derived from the logged future, the way OpenScene derives it when no route exists).
        global_pose: (3,) x, y, heading of the ego rear axle at t0 in the source's map/city frame.
        history_valid: (4,) bool, False where a history frame was not recorded (e.g. a window at the very
            start of a log) and was filled by constant-velocity extrapolation instead.
        rear_axle_to_center: metres from the rear axle forward to the box centre.
    """

    history_poses: np.ndarray
    history_velocities: np.ndarray
    history_accelerations: np.ndarray
    future_poses: np.ndarray
    size: np.ndarray
    command: np.ndarray
    command_source: str
    global_pose: np.ndarray
    history_valid: np.ndarray = field(default_factory=lambda: np.ones(NUM_HISTORY, dtype=bool))
    rear_axle_to_center: float = 1.461

    @property
    def velocity(self) -> np.ndarray:
        """(2,) rear-axle velocity at t0 in the ego frame, m/s."""
        return self.history_velocities[-1]

    @property
    def acceleration(self) -> np.ndarray:
        """(2,) acceleration at t0 in the ego frame, m/s^2."""
        return self.history_accelerations[-1]

    @property
    def command_name(self) -> str:
        return COMMANDS[int(np.argmax(self.command))]


@dataclass
class Agents:
    """Every tracked object around the ego, on the ``AGENT_TIMES`` grid (0.1 s, t0 at index 15).

    Attributes:
        ids: (N,) str, stable track ids from the source.
        types: (N,) str, one of ``OBJECT_TYPES``.
        sizes: (N, 3) length, width, height in metres (positive).
        poses: (N, 66, 3) box-centre x, y, heading; meaningless where ``valid`` is False.
        velocities: (N, 66, 2) vx, vy in the ego t0 frame, m/s.
        valid: (N, 66) bool, whether the object was observed at that step.
    """

    ids: np.ndarray
    types: np.ndarray
    sizes: np.ndarray
    poses: np.ndarray
    velocities: np.ndarray
    valid: np.ndarray

    def __len__(self) -> int:
        return len(self.ids)

    @classmethod
    def empty(cls) -> "Agents":
        return cls(
            ids=np.zeros(0, dtype=object),
            types=np.zeros(0, dtype=object),
            sizes=np.zeros((0, 3)),
            poses=np.zeros((0, NUM_AGENT_STEPS, 3)),
            velocities=np.zeros((0, NUM_AGENT_STEPS, 2)),
            valid=np.zeros((0, NUM_AGENT_STEPS), dtype=bool),
        )

    def select(self, mask_or_index: np.ndarray) -> "Agents":
        """The subset of agents picked by a boolean mask or index array."""
        return Agents(**{f.name: getattr(self, f.name)[mask_or_index] for f in dataclasses.fields(self)})


@dataclass
class MapData:
    """The HD map cropped around the ego, in the ego t0 frame.

    Lanes (M of them):
        lane_ids: (M,) str.
        lane_centerlines: Ragged of (n_i, 2) x, y polylines in driving direction.
        lane_polygons: Ragged of (n_i, 2) closed rings (first point not repeated); may be empty rings.
        lane_is_intersection: (M,) bool (lanes inside an intersection are LANE_CONNECTORs in the PDM sense).
        lane_types: (M,) str, e.g. VEHICLE, BIKE, BUS.
        lane_left_marks / lane_right_marks: (M,) str boundary mark types, e.g. SOLID_WHITE, DASHED_WHITE,
            DOUBLE_SOLID_YELLOW, NONE, UNKNOWN.
        lane_successors / lane_predecessors: Ragged of (k_i,) int64 indices into the lane arrays
            (links to lanes outside the crop are dropped).
        lane_left_neighbors / lane_right_neighbors: (M,) int64 index of the adjacent same-direction
            lane, -1 if none.
    Areas (A of them):
        area_ids: (A,) str.
        area_layers: (A,) int8 ``MapLayer`` of each polygon (drivable areas, intersections, crosswalks, ...).
        area_polygons: Ragged of (n_i, 2) shell rings.
        area_holes: Ragged of (h_j, 2) hole rings; ``area_hole_owner`` (H,) int64 gives each hole's polygon.
        radius: metres of the crop around the ego.
        lane_speed_limits: (M,) float64 speed limit of each lane in m/s, NaN where the source has none
            (nuPlan maps carry them; PDM-Closed falls back to 15 m/s where NaN). Defaults to all NaN.
    """

    lane_ids: np.ndarray
    lane_centerlines: Ragged
    lane_polygons: Ragged
    lane_is_intersection: np.ndarray
    lane_types: np.ndarray
    lane_left_marks: np.ndarray
    lane_right_marks: np.ndarray
    lane_successors: Ragged
    lane_predecessors: Ragged
    lane_left_neighbors: np.ndarray
    lane_right_neighbors: np.ndarray
    area_ids: np.ndarray
    area_layers: np.ndarray
    area_polygons: Ragged
    area_holes: Ragged
    area_hole_owner: np.ndarray
    radius: float = 100.0
    lane_speed_limits: np.ndarray = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.lane_speed_limits is None:
            self.lane_speed_limits = np.full(len(self.lane_ids), np.nan)

    @property
    def num_lanes(self) -> int:
        return len(self.lane_ids)

    def areas_of(self, *layers: MapLayer) -> np.ndarray:
        """(k,) indices of the area polygons in any of ``layers``."""
        return np.flatnonzero(np.isin(self.area_layers, [int(layer) for layer in layers]))

    def lane_index(self) -> dict[str, int]:
        return {str(lane_id): i for i, lane_id in enumerate(self.lane_ids)}


@dataclass
class Route:
    """The planned route through the map.

    Attributes:
        lane_ids: (R,) str, the on-route lanes in travel order (may be empty when unknown).
        centerline: (C, 3) x, y, heading of the route centerline, starting near the ego.
        source: "map" (from a routing graph / the source's route) or "gt_future" (lanes followed by the
            logged future, as a NAVSIM-style stand-in when the source has no route).
    """

    lane_ids: np.ndarray
    centerline: np.ndarray
    source: str


@dataclass
class TrafficLights:
    """Traffic-light states of lanes at ``TRAFFIC_LIGHT_TIMES`` (2 Hz, t0 .. t0 + 4 s).

    Attributes:
        lane_ids: (L,) str, lanes (connectors) the light controls.
        is_red: (L, 9) bool.
    """

    lane_ids: np.ndarray
    is_red: np.ndarray

    @classmethod
    def empty(cls) -> "TrafficLights":
        return cls(lane_ids=np.zeros(0, dtype=object), is_red=np.zeros((0, len(TRAFFIC_LIGHT_TIMES)), dtype=bool))


@dataclass
class Camera:
    """One camera frame at t0.

    Attributes:
        name: e.g. "CAM_FRONT" / "CAM_F0".
        jpeg: encoded JPEG bytes.
        width, height: image size in pixels.
        intrinsics: (3, 3) pinhole matrix, pixels.
        sensor2ego: (4, 4) camera-to-ego-rear-axle transform (camera axes: x right, y down, z forward).
    """

    name: str
    jpeg: bytes
    width: int
    height: int
    intrinsics: np.ndarray
    sensor2ego: np.ndarray


@dataclass
class Scene:
    """One canonical sample: identity, ego, agents, map, route, lights and the front camera.

    Attributes:
        token: unique stable id (16 hex chars, derived from source, log and timestamp).
        log_id: the source log / scenario id.
        source: dataset name, e.g. "av2", "nuscenes", "waymo", "nuplan", "navsim".
        map_location: city / map name.
        timestamp_us: t0 in microseconds (the source's clock).
        license: data license of the source.
        has_route: True if ``route.source == "map"`` (a real route), False if derived.
    """

    token: str
    log_id: str
    source: str
    map_location: str
    timestamp_us: int
    license: str
    ego: EgoState
    agents: Agents
    map: MapData
    route: Route
    traffic_lights: TrafficLights = field(default_factory=TrafficLights.empty)
    camera: Camera | None = None

    @property
    def has_route(self) -> bool:
        return self.route.source == "map"
