"""PDM-Closed reference planner (NAVSIM metric caching) for EP normalisation, one per NAVSIM version.

Follows NAVSIM's ``PDMClosedPlanner`` (``PDMGenerator``, ``BatchIDMPolicy``, ``PDMObservation``; the
generator is identical in v1.1 and HEAD): 15 proposals = 3 paths (the route centerline, then shifted by
``pdm_lateral_offsets``) x 5 IDM policies (``pdm_speed_fractions`` x the starting lane's speed limit,
``SceneContext.speed_limit`` from the map's ``lane_speed_limits``; NAVSIM's fallback 15 m/s where unknown). Per path, from the exact projection of the rear axle onto it, IDM is
unrolled in 0.1 s Euler steps behind the lead object, which is searched every second step (NAVSIM's
``leading_agent_update_rate`` 2; step 1 reuses the zero-initialised lead record, a NAVSIM quirk that
brakes the first step) among the objects of the constant-velocity forecast (``observation.build_forecast``)
and the red route lanes at t0 that intersect the path corridor (path from the start progress to
+ max target speed x 5 s, buffered by half the ego width with square caps) and lie ahead: gap = polygon
distance from the ego box, lead speed = |v| projected on the ego heading. Proposals are LQR-simulated
and scored on the forecast with the version's own rules: v1.1 NC*DAC*(5 EP + 5 TTC + 2 C)/12 (DDC weight
0), HEAD NC*DAC*DDC*TLC*(5 EP + 5 TTC + 2 LK + 2 HC)/14 (no history: HC 1), EP normalised over the 15
proposals. The reference is the best proposal's (unsimulated) path poses, first pose = the projected
start, as NAVSIM's metric cache stores it; the scorer simulates it like a candidate.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import shapely
import shapely.ops

from fte_pipeline.geometry.se2 import wrap_angle
from fte_pipeline.scoring import aggregate, ego_geometry, fused
from fte_pipeline.scoring.config import ScorerConfig
from fte_pipeline.scoring.context import RedLights, SceneContext
from fte_pipeline.scoring.simulation import DT, NUM_STEPS, VX

IDM_EXPONENT = 10.0
LEAD_UPDATE_STEPS = 2  # NAVSIM leading_agent_update_rate
TRAJECTORY_STEPS = 50  # PDM-Closed trajectory sampling (5 s): sets the corridor length
EGO_LENGTH = 2.0 * ego_geometry.HALF_LENGTH
VERSIONS = ("v1", "head")


@dataclasses.dataclass
class _Path:
    """One proposal path: vertices (C, 2), unwrapped vertex headings (C,), arc length (C,), shapely line."""

    points: np.ndarray
    heading: np.ndarray
    progress: np.ndarray
    line: shapely.LineString

    @classmethod
    def build(cls, points: np.ndarray, heading: np.ndarray) -> "_Path":
        progress = np.r_[0.0, np.cumsum(np.hypot(*np.diff(points, axis=0).T))]
        return cls(points, np.unwrap(heading), progress, shapely.linestrings(points))

    @property
    def length(self) -> float:
        return float(self.progress[-1])

    def interpolate(self, s: np.ndarray) -> np.ndarray:
        """(..., 3) poses at arc lengths ``s``, clipped to [1e-5, length] (NAVSIM ``PDMPath.interpolate``)."""
        s = np.clip(s, 1e-5, self.length)
        x = np.interp(s, self.progress, self.points[:, 0])
        y = np.interp(s, self.progress, self.points[:, 1])
        return np.stack([x, y, wrap_angle(np.interp(s, self.progress, self.heading))], axis=-1)

    def corridor(self, start: float, length: float) -> shapely.Polygon:
        """The driving corridor: vertices with progress in [start, start + length] (NAVSIM's ``substring``
        fast path, else the exact substring), buffered by half the ego width with square caps."""
        lo, hi = np.clip([start, start + length], 0.0, self.length)
        inside = (self.progress >= lo) & (self.progress <= hi)
        if inside.sum() > 1:
            line = shapely.linestrings(self.points[inside])
        else:
            line = shapely.ops.substring(self.line, lo, hi)
        return line.buffer(ego_geometry.HALF_WIDTH, cap_style="square")


def proposal_paths(ctx: SceneContext, config: ScorerConfig) -> list[_Path]:
    """The route centerline shifted by each lateral offset (NAVSIM ``parallel_discrete_path``: along each
    vertex's normal, heading kept); vertex headings are the centerline's segment directions."""
    base = ctx.centerline.points
    d = np.diff(base, axis=0)
    seg_h = np.arctan2(d[:, 1], d[:, 0])
    heading = np.r_[seg_h, seg_h[-1:]]
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
    return [_Path.build(base + off * normal, heading) for off in config.pdm_lateral_offsets]


#: Steps at which the lead object is searched (NAVSIM updates it every second step; step 1 keeps the zeros).
UPDATE_STEPS = np.arange(LEAD_UPDATE_STEPS, NUM_STEPS + 1, LEAD_UPDATE_STEPS)


def _objects(ctx: SceneContext) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Lead candidates at the UPDATE_STEPS: (U, N + J) shapely polygons (forecast objects, then red lights),
    their centroids (U, N + J, 2), t0 headings (N + J,) and speeds (N + J,) (0 for static objects and red
    lights). Red lanes the t0 ego box lies within are dropped (NAVSIM's collided red lights)."""
    obs, heading = ctx.forecast, ctx.forecast_heading
    n_u = len(UPDATE_STEPS)
    polys = shapely.polygons(obs.corners[:, UPDATE_STEPS]).T if len(obs.ids) else np.empty((n_u, 0), dtype=object)
    red = ctx.red_lights
    ego0 = shapely.polygons(ego_geometry.ego_coords(np.zeros(3))[:4])
    lights = [shapely.Polygon(r) for j, r in enumerate(red.rings) if red.active[j, 0]]
    lights = [p for p in lights if not ego0.within(p)]
    light_c = np.array([[p.centroid.x, p.centroid.y] for p in lights]).reshape(-1, 2)
    all_polys = np.concatenate([polys.reshape(n_u, -1), np.tile(np.array(lights, dtype=object), (n_u, 1))], 1)
    centroids = np.concatenate(
        [obs.centroids[:, UPDATE_STEPS].transpose(1, 0, 2), np.broadcast_to(light_c, (n_u,) + light_c.shape)], 1
    )
    speeds = np.r_[np.where(obs.is_agent, obs.speed, 0.0), np.zeros(len(lights))]
    return all_polys, centroids, np.r_[heading, np.zeros(len(lights))], speeds


def _unroll(path: _Path, ctx: SceneContext, targets: np.ndarray, objects: tuple, config: ScorerConfig) -> np.ndarray:
    """(P, 41, 3) path poses of P IDM policies (target speeds (P,)) on one path (NAVSIM ``PDMGenerator``)."""
    polys, centroids, obj_heading, obj_speed = objects
    n_p = len(targets)
    s = np.empty((n_p, NUM_STEPS + 1))
    v = np.empty((n_p, NUM_STEPS + 1))
    s[:, 0] = shapely.line_locate_point(path.line, shapely.points(0.0, 0.0))
    v[:, 0] = ctx.start[VX]
    # objects in the corridor at each update step and their progress along the path (all steps at once)
    hits = np.zeros(polys.shape, dtype=bool)
    obj_s = np.full(polys.shape, np.nan)
    if polys.shape[1]:
        corridor = path.corridor(s[0, 0], abs(float(targets.max())) * TRAJECTORY_STEPS * DT)
        shapely.prepare(corridor)
        hits = shapely.intersects(corridor, polys)
        ui, oi = np.nonzero(hits)
        obj_s[ui, oi] = shapely.line_locate_point(path.line, shapely.points(centroids[ui, oi]))
    lead = np.zeros((n_p, 3))  # progress, speed, rear length: zero until the first update (NAVSIM)
    root = 2.0 * np.sqrt(config.pdm_accel_max * config.pdm_decel_max)
    for t in range(1, NUM_STEPS + 1):
        if t % LEAD_UPDATE_STEPS == 0:
            u = t // LEAD_UPDATE_STEPS - 1
            hit = np.flatnonzero(hits[u])
            ahead = obj_s[u, hit][None, :] > s[:, t - 1][:, None]  # (P, M)
            lead[:] = (path.length, 0.0, EGO_LENGTH / 2)  # free driving: the path end is a standing obstacle
            rows = np.flatnonzero(ahead.any(axis=1))
            if len(rows):
                pose = path.interpolate(s[rows, t - 1])  # the ego's path pose at the previous step
                ego = shapely.polygons(ego_geometry.ego_coords(pose)[:, :4])
                gaps = np.where(ahead[rows], shapely.distance(ego[:, None], polys[u, hit][None, :]), np.inf)
                j = np.argmin(gaps, axis=1)
                nearest = hit[j]
                rel = wrap_angle(obj_heading[nearest] - pose[:, 2])
                lead[rows, 0] = s[rows, t - 1] + gaps[np.arange(len(rows)), j]
                lead[rows, 1] = obj_speed[nearest] * np.cos(rel)
                lead[rows, 2] = 0.0
        s_star = config.pdm_min_gap + v[:, t - 1] * config.pdm_headway + v[:, t - 1] * (v[:, t - 1] - lead[:, 1]) / root
        s_alpha = np.maximum(lead[:, 0] - s[:, t - 1] - lead[:, 2], config.pdm_min_gap)
        accel = config.pdm_accel_max * (1.0 - (v[:, t - 1] / targets) ** IDM_EXPONENT - (s_star / s_alpha) ** 2)
        accel = np.clip(accel, -config.pdm_decel_max, config.pdm_accel_max)
        s[:, t] = s[:, t - 1] + DT * v[:, t - 1]
        v[:, t] = v[:, t - 1] + DT * accel
    return path.interpolate(s)


def pdm_closed_proposals(ctx: SceneContext, config: ScorerConfig) -> np.ndarray:
    """(15, 41, 3) proposal path poses (path major in ``pdm_lateral_offsets`` order, speed fraction minor)."""
    limit = ctx.speed_limit if np.isfinite(ctx.speed_limit) else config.pdm_fallback_target_speed
    targets = limit * np.asarray(config.pdm_speed_fractions, dtype=np.float64)
    objects = _objects(ctx)
    return np.concatenate([_unroll(path, ctx, targets, objects, config) for path in proposal_paths(ctx, config)])


def _forecast_context(ctx: SceneContext) -> SceneContext:
    """``ctx`` with the forecast as observation and the red lights held at their t0 state."""
    red = ctx.red_lights
    held = RedLights(red.rings, red.indices, red.bbox, np.repeat(red.active[:, :1], red.active.shape[1], axis=1))
    return dataclasses.replace(ctx, obs_v1=ctx.forecast, obs_v2=ctx.forecast, red_lights=held)


def proposal_scores(m: dict[str, np.ndarray], config: ScorerConfig, version: str) -> np.ndarray:
    """(P,) PDM-Closed's own score of P proposals from their forecast ``raw_metrics`` (with v1.1 columns),
    ``version`` "v1" or "head"."""
    if version == "v1":
        mult = m["nc_v1"] * m["dac"]
        z = float(np.max(m["progress"] * mult))
        ep = aggregate.ego_progress_v1(m["progress"], mult, z, 1.0, config)
        return aggregate.pdms_v1(m["nc_v1"], m["dac"], ep, m["ttc_v1"], m["c"], config)
    mult = m["nc"] * m["dac"] * m["ddc"] * m["tlc"]
    cols = {k: m[k] for k in ("nc", "dac", "ddc", "tlc", "ttc", "lk", "hc")}
    cols["ep"] = aggregate.ego_progress_v2(m["progress"], mult, float(np.max(m["progress"] * mult)), 1.0, config)
    cols["ec"] = np.full(len(mult), np.nan)
    return aggregate.epdms(cols, config)


def pdm_closed_paths(ctx: SceneContext, config: ScorerConfig) -> dict[str, np.ndarray]:
    """{"v1": (41, 3), "head": (41, 3)}: the EP reference poses of each NAVSIM version (best proposal's path)."""
    proposals = pdm_closed_proposals(ctx, config)
    m = fused.raw_dict(fused.raw_of_references(_forecast_context(ctx), proposals, config, use_history=False)[1])
    return {ver: proposals[int(np.argmax(proposal_scores(m, config, ver)))].copy() for ver in VERSIONS}


def pdm_closed_path(ctx: SceneContext, config: ScorerConfig, version: str = "head") -> np.ndarray:
    """(41, 3) EP reference poses of one NAVSIM version ("v1" or "head")."""
    return pdm_closed_paths(ctx, config)[version]
