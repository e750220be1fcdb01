"""Slow, plainly written reference path of the scorer (tests only): explicit loops in NAVSIM's order,
per-timestep shapely geometry, matrix-composed LQR and pinv profile fits. Same inputs/outputs as
``simulation.simulate`` and ``metrics.evaluate.raw_metrics`` for one rollout at a time."""

from __future__ import annotations

import math

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon

from fte_pipeline.geometry.se2 import wrap_angle
from fte_pipeline.scene.datatypes import DRIVABLE_LAYERS, MapLayer, Scene
from fte_pipeline.scoring import ego_geometry, simulation as sim
from fte_pipeline.scoring.config import ScorerConfig
from fte_pipeline.scoring.context import SceneContext, route_lane_set
from fte_pipeline.scoring.metrics import comfort as fast_comfort
from scipy.signal import savgol_filter
from fte_pipeline.scoring.observation import Observation


# ---------------------------------------------------------------------------------------------- simulation
def _fit(ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    dt, m = sim.DT, len(ref) - 1
    y = np.diff(ref[:, :2], axis=0).reshape(-1)
    a = np.zeros((2 * m, m))
    for i in range(m):
        h = ref[i, 2]
        a[2 * i : 2 * i + 2, 0] = [math.cos(h) * dt, math.sin(h) * dt]
        a[2 * i : 2 * i + 2, 1 : 1 + i] = np.array([[math.cos(h) * dt * dt], [math.sin(h) * dt * dt]])
    # NAVSIM's _make_banded_difference_matrix, literally: the -I block assigned second overwrites the +1 band
    band = np.zeros((m - 2, m - 1))
    band[:, 1:] = np.eye(m - 2)
    band[:, :-1] = -np.eye(m - 2)
    r = np.hstack([np.zeros((m - 2, 1)), band])
    x = np.linalg.pinv(a.T @ a + sim.JERK_PENALTY * r.T @ r) @ a.T @ y
    vel = x[0] + np.r_[0.0, np.cumsum(x[1:]) * dt]
    dpsi = wrap_angle(np.diff(ref[:, 2]))
    b = np.zeros((m, m))
    for i in range(m):
        b[i, 0] = vel[i] * dt
        b[i, 1 : 1 + i] = vel[i] * dt * dt
    q = sim.CURVATURE_RATE_PENALTY * np.eye(m)
    q[0, 0] = sim.INITIAL_CURVATURE_PENALTY
    z = np.linalg.pinv(b.T @ b + q) @ b.T @ dpsi
    return vel, z[0] + np.r_[0.0, np.cumsum(z[1:]) * dt]


def simulate_one(ref: np.ndarray, start: np.ndarray) -> np.ndarray:
    """(41, 11) states tracking one (41, 3) reference from the (11,) start state."""
    dt, n, wb = sim.DT, sim.TRACKING_HORIZON, ego_geometry.WHEEL_BASE
    vel, curv = _fit(ref)
    m = len(vel)
    q = np.diag(sim.Q_LATERAL)
    states = [np.asarray(start, dtype=np.float64).copy()]
    for c in range(m):
        s = states[-1]
        ridx = min(c + n, m - 1)
        v_ref = vel[ridx]
        kap = list(curv[c:ridx]) + [curv[ridx]] * (n - (ridx - c))
        v = s[sim.VX]
        if v_ref <= sim.STOPPING_VELOCITY and v <= sim.STOPPING_VELOCITY:
            accel, u = -sim.STOPPING_GAIN * (v - v_ref), 0.0
        else:
            b_lon = n * dt
            accel = -(b_lon * sim.Q_LONGITUDINAL * (v - v_ref)) / (b_lon * sim.Q_LONGITUDINAL * b_lon + sim.R_LONGITUDINAL)
            xr, yr, hr = ref[c]
            x0 = np.array([
                -(s[sim.X] - xr) * math.sin(hr) + (s[sim.Y] - yr) * math.cos(hr),
                float(wrap_angle(s[sim.HEADING] - hr)),
                s[sim.STEERING],
            ])
            a_tot, b_tot, g_tot = np.eye(3), np.zeros(3), np.zeros(3)
            for k in range(n):
                vk = v + k * accel * dt
                a_k = np.eye(3) + np.array([[0, vk * dt, 0], [0, 0, vk * dt / wb], [0, 0, 0]])
                a_tot = a_k @ a_tot
                b_tot = a_k @ b_tot + np.array([0, 0, dt])
                g_tot = a_k @ g_tot + np.array([0, -vk * kap[k] * dt, 0])
            e = a_tot @ x0 + g_tot
            e[1:] = np.arctan2(np.sin(e[1:]), np.cos(e[1:]))
            u = -float(b_tot @ q @ e) / float(b_tot @ q @ b_tot + sim.R_LATERAL)
        new = np.zeros(11)
        a_new = s[sim.AX] + dt / (dt + sim.ACCEL_TIME_CONSTANT) * (accel - s[sim.AX])
        ideal = s[sim.STEERING] + dt * u
        filt = s[sim.STEERING] + dt / (dt + sim.STEERING_TIME_CONSTANT) * (ideal - s[sim.STEERING])
        rate = (filt - s[sim.STEERING]) / dt
        new[sim.X] = s[sim.X] + v * math.cos(s[sim.HEADING]) * dt
        new[sim.Y] = s[sim.Y] + v * math.sin(s[sim.HEADING]) * dt
        new[sim.HEADING] = float(wrap_angle(s[sim.HEADING] + v * math.tan(s[sim.STEERING]) / wb * dt))
        new[sim.VX] = v + a_new * dt
        new[sim.STEERING] = min(max(s[sim.STEERING] + rate * dt, -sim.MAX_STEERING), sim.MAX_STEERING)
        new[sim.STEERING_RATE] = rate
        new[sim.YAW_RATE] = new[sim.VX] * math.tan(new[sim.STEERING]) / wb
        new[sim.YAW_ACCEL] = (new[sim.YAW_RATE] - s[sim.YAW_RATE]) / dt
        new[sim.AX] = a_new
        states.append(new)
    return np.array(states)


# ---------------------------------------------------------------------------------------------- comfort
def _sg(x: np.ndarray, window: int, poly: int, deriv: int = 0) -> np.ndarray:
    return savgol_filter(x, min(window, len(x)), poly, deriv=deriv, delta=0.1)


def _comfortable_ref(seq: np.ndarray, v1: bool) -> float:
    """v1.1 C (``v1``) or HEAD HC of one (n, 11) state sequence, straight from scipy's savgol_filter."""
    n = len(seq)
    ax, ay = seq[:, sim.AX], seq[:, sim.AY]
    heading = seq[:, sim.HEADING].copy()
    for i in range(1, n):  # nuPlan phase_unwrap: remove whole turns between consecutive samples
        heading[i:] -= 2 * np.pi * np.round((seq[i, sim.HEADING] - seq[i - 1, sim.HEADING]) / (2 * np.pi))
    if v1:
        lon, lat = _sg(ax, n, 2), _sg(ay, n, 2)
        jerk = _sg(_sg(np.hypot(ax, ay), 8, 2), n, 2, 1)
        lon_jerk = _sg(_sg(ax, 8, 2), n, 2, 1)
    else:
        ax_c = ax + ego_geometry.REAR_AXLE_TO_CENTER * (seq[:, sim.YAW_RATE] ** 2 + seq[:, sim.YAW_ACCEL])
        lon, lat = _sg(ax_c, 8, 2), _sg(ay, 8, 2)
        jerk = _sg(_sg(np.hypot(ax, ay), 8, 2), 15, 2, 1)
        lon_jerk = _sg(_sg(ax_c, 8, 2), 15, 2, 1)
    checks = [
        (np.round(lon, 8), fast_comfort.MIN_LON_ACCEL, fast_comfort.MAX_LON_ACCEL),
        (np.abs(np.round(lat, 8)), None, fast_comfort.MAX_ABS_LAT_ACCEL),
        (np.abs(np.round(jerk, 8)), None, fast_comfort.MAX_ABS_MAG_JERK),
        (np.abs(np.round(lon_jerk, 8)), None, fast_comfort.MAX_ABS_LON_JERK),
        (np.abs(np.round(_sg(heading, 5, 3, 2), 8)), None, fast_comfort.MAX_ABS_YAW_ACCEL),
        (np.abs(np.round(_sg(heading, 5, 2, 1), 8)), None, fast_comfort.MAX_ABS_YAW_RATE),
    ]
    ok = all((lo is None or (v > lo).all()) and (v < hi).all() for v, lo, hi in checks)
    return float(ok)


# ---------------------------------------------------------------------------------------------- metrics
def _polygons(scene: Scene, indices) -> list[Polygon]:
    m = scene.map
    out = []
    for i in indices:
        holes = [m.area_holes[j] for j, o in enumerate(m.area_hole_owner) if int(o) == int(i)]
        ring = m.area_polygons[int(i)]
        if len(ring) >= 3:
            out.append(Polygon(ring, holes))
    return out


def _box(corners: np.ndarray) -> Polygon:
    return Polygon(corners)


def _step_polygons(obs: Observation, t: int) -> np.ndarray:
    """(N,) shapely boxes of the objects at step t (None where absent)."""
    return np.array([Polygon(obs.corners[n, t]) if obs.present[n, t] else None for n in range(len(obs.ids))], dtype=object)


def _angle(state: np.ndarray, point) -> float:
    v = np.array([point.x - state[0], point.y - state[1]])
    norm = np.linalg.norm(v)
    if norm == 0:
        return 0.0
    c = (math.cos(state[2]) * v[0] + math.sin(state[2]) * v[1]) / norm
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def _nc(states, coords, multi, nondriv, obs: Observation, config) -> float:
    ignore: set[int] = set()
    score = 1.0
    for t in range(len(states)):
        ego = _box(coords[t, :4])
        polys = _step_polygons(obs, t)
        for n in np.flatnonzero(shapely.intersects(ego, polys)):
            if n in ignore:
                continue
            poly = polys[n]
            st = states[t]
            if math.hypot(st[3], st[4]) <= config.collision_stopped_speed:
                ignore.add(n)
                continue
            if not obs.is_agent[n] or obs.speed[n] <= config.collision_stopped_speed:
                at_fault = True
            elif _angle(st, poly.centroid) > config.behind_angle_deg:
                at_fault = False
            elif LineString([coords[t, 0], coords[t, 3]]).intersects(poly):
                at_fault = True
            else:
                at_fault = bool(multi[t] or nondriv[t])
            if at_fault:
                score = min(score, 0.0 if obs.is_agent[n] else config.static_collision_score)
            else:
                ignore.add(n)
    return score


def _ttc(states, coords, multi, nondriv, rear_int, obs: Observation, last: int, config) -> float:
    ignore: set[int] = set()
    for t in range(last + 1):
        st = states[t]
        speed = math.hypot(st[3], st[4])
        for f in config.ttc_future_steps:
            if t + f >= obs.num_steps:
                continue
            d = speed * f * config.dt
            shifted = coords[t, :4] + d * np.array([math.cos(st[2]), math.sin(st[2])])
            ego = _box(shifted)
            polys = _step_polygons(obs, t + f)
            for n in np.flatnonzero(shapely.intersects(ego, polys)):
                if n in ignore or speed < config.stopped_speed_threshold:
                    continue
                poly = polys[n]
                ang = _angle(st, poly.centroid)
                risky = multi[t] or nondriv[t] or rear_int[t]
                if ang < config.ahead_angle_deg or (risky and not ang > config.behind_angle_deg):
                    return 0.0
                ignore.add(n)
    return 1.0


def reference_raw_metrics(scene: Scene, ctx: SceneContext, states: np.ndarray, config: ScorerConfig,
                          use_history: bool = True) -> dict[str, float]:
    """The ``raw_metrics`` dict (EC excluded) of ONE (41, 11) rollout, computed the slow way."""
    m = scene.map
    drivable = _polygons(scene, m.areas_of(*DRIVABLE_LAYERS))
    inters = _polygons(scene, m.areas_of(MapLayer.INTERSECTION))
    route = route_lane_set(scene)
    lanes = [(Polygon(m.lane_polygons[i]), str(m.lane_ids[i]) in route) for i in range(m.num_lanes)
             if len(m.lane_polygons[i]) >= 3]
    line = LineString(scene.route.centerline[:, :2])
    coords = ego_geometry.ego_coords(states)
    t_n = len(states)
    multi, nondriv, oncoming, c_int, r_int = (np.zeros(t_n, bool) for _ in range(5))
    lane_polys = np.array([poly for poly, _ in lanes], dtype=object)
    lane_route = np.array([on for _, on in lanes], dtype=bool)
    drivable_a, inters_a = np.array(drivable, dtype=object), np.array(inters, dtype=object)
    for t in range(t_n):
        corners = shapely.points(coords[t, :4])
        center = Point(coords[t, 4])
        in_drivable = shapely.within(corners[:, None], drivable_a[None, :]).any(axis=1)
        nondriv[t] = in_drivable.sum() < 4
        per_lane = shapely.within(corners[:, None], lane_polys[None, :]).sum(axis=0) if len(lanes) else np.zeros(0)
        multi[t] = (per_lane > 0).sum() > 1 and not (per_lane == 4).any()
        in_lanes = shapely.within(center, lane_polys) if len(lanes) else np.zeros(0, bool)
        oncoming[t] = not (in_lanes & lane_route).any()
        c_int[t] = bool(shapely.within(center, inters_a).any()) if len(inters) else False
        r_int[t] = bool(shapely.within(Point(states[t, :2]), inters_a).any()) if len(inters) else False
    out: dict[str, float] = {}
    out["dac"] = float(not nondriv.any())
    for name, head in (("ddc", True), ("ddc_v1", False)):
        prog = [0.0] + [float(np.linalg.norm(coords[t, 4] - coords[t - 1, 4])) for t in range(1, t_n)]
        prog = [p if oncoming[t] and not (head and c_int[t]) else 0.0 for t, p in enumerate(prog)]
        worst = max(sum(prog[max(0, t - config.ddc_horizon_steps) : t + 1]) for t in range(t_n))
        out[name] = 1.0 if worst < config.ddc_compliance_threshold else (0.5 if worst < config.ddc_violation_threshold else 0.0)
    out["nc"] = _nc(states, coords, multi, nondriv, ctx.obs_v2, config)
    out["nc_v1"] = _nc(states, coords, multi, nondriv, ctx.obs_v1, config)
    out["ttc"] = _ttc(states, coords, multi, nondriv, r_int, ctx.obs_v2, config.ttc_last_step_v2, config)
    out["ttc_v1"] = _ttc(states, coords, multi, nondriv, r_int, ctx.obs_v1, config.ttc_last_step_v1, config)
    tlc = 1.0
    for ring, active in zip(ctx.red_lights.rings, ctx.red_lights.active):
        for t in range(t_n):
            if active[t] and Polygon(ring).intersects(_box(coords[t, :4])):
                tlc = 0.0
    out["tlc"] = tlc
    counter, lk = 0, 1.0
    for t in range(t_n):
        if c_int[t]:
            continue
        counter = counter + 1 if line.distance(Point(coords[t, 4])) > config.lane_keeping_deviation else 0
        if counter >= config.lane_keeping_steps:
            lk = 0.0
            break
    out["lk"] = lk
    out["progress"] = max(0.0, line.project(Point(coords[-1, 4])) - line.project(Point(coords[0, 4])))
    out["c"] = _comfortable_ref(states, v1=True)
    out["hc"] = 1.0 if not use_history else _comfortable_ref(np.concatenate([ctx.history, states]), v1=False)
    return out


