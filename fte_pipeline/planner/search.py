"""Route-anchored truncated diffusion with the scorer in the loop (``fte expand --sampler search``).

Per (scene, intent) group:

* anchors: PDM-Closed's own 15 proposals on the intent's route
  (:func:`~fte_pipeline.planner.anchors.pdm_closed_anchors`) first, then the map anchors of
  :func:`~fte_pipeline.planner.anchors.build_anchors` (speed targets from the route's speed limit; with
  ``AnchorSettings.human_path`` also along the human's own path, and the ego's offset from each path faded
  out over ``AnchorSettings.blend_s`` seconds); only
  those that can reach the ego-progress bar are kept (``AnchorSettings.min_travel``: an anchor travelling in
  4 s less than that fraction of what PDM-Closed's EP reference travels,
  :func:`~fte_pipeline.planner.anchors.reference_travel`, cannot pass; skipped where the reference is under
  EP's 5 m floor or no anchor would remain) and, with ``AnchorSettings.max_lateral_acc``, only those within
  that peak lateral acceleration (where any is);
* budget: at most ``scene_budget`` scored samples per scene, split evenly over its groups
  (:func:`group_budget`); a group's rounds are ``round_sizes`` truncated to its share (:func:`round_plan`);
* round 0: every PDM-Closed anchor once, the remaining slots spread evenly over the map anchors
  (:func:`_round0_anchor_index`; a group with fewer anchors than round 0's size samples each once and
  hands the rest of round 0 to round 1, :func:`_anchor_capped`), each noised to DDIM step index ``start_steps[0]`` with ``noise_scales[0]``
  and denoised by the planner over the remaining steps (DiffusionDrive's truncated diffusion); the noise is
  smooth in time (``smooth_basis`` polynomials, :func:`~fte_pipeline.planner.interface.smooth_projection`;
  0: white per waypoint);
* smooth planner step (``smooth_residual``): of the planner's change to each anchor / parent only its
  projection onto the same ``smooth_basis`` polynomials of time (zero at t0,
  :func:`~fte_pipeline.planner.interface.polynomial_projection`) is kept, so the step cannot add
  per-waypoint jitter, scaled by ``residual_scale`` (1: the whole smooth step);
* path-kept samples (``along_path``: anchor path kinds, :func:`anchor_path_kind`): a sample rooted at an
  anchor of such a kind (the anchor in round 0, every descendant after; ``GroupResult.along``) takes the
  planner step only along its parent's path: it is placed on that path at the arc lengths the planner's
  output travels (:func:`~fte_pipeline.planner.anchors.along_path`), so it keeps the path's lateral
  geometry (the human's own line, PDM-Closed's proposal, the route centerline offsets) instead of the
  planner's lateral bending, the largest source of the kept samples' lateral acceleration; with
  ``keep_speed`` its progress is then its parent's too, so the planner step leaves it unchanged and its
  diversity comes from the perturbations of rounds > 0 (speed along the path, the bounded lateral shift);
* speed kept (``keep_speed``): every denoised sample is then moved along its own path so that it has
  travelled, by every waypoint, what its anchor / perturbed parent travelled
  (:func:`~fte_pipeline.planner.anchors.retime`): the planner step shapes the path but no longer slows the
  sample (it shortened the median child by 2.7 %, and three quarters of the failing children failed on ego
  progress);
* kinematic projection (``project``): every sample is replaced by the scorer's own LQR tracker +
  kinematic bicycle rollout of it from the ego's start state
  (:func:`~fte_pipeline.scoring.api.simulate_candidates`, NAVSIM's ``PDMSimulator``), taken at 0.5 ... 4.0 s,
  so a sample is a trajectory the vehicle model can drive;
* every sample is scored in process (PDMS v1.1 under the intent's route, whose PDM-Closed is the EP
  reference; :func:`~fte_pipeline.scoring.api.score_columns`, no DataFrame); a sample *passes* at the select
  stage's bar: PDMS > ``pass_bar`` and >= the human's PDMS, and for a left / straight / right group its 4 s
  end pose shows the intent (:func:`~fte_pipeline.geometry.intent.agrees`), and its peak lateral acceleration
  over the 8 waypoint steps is within ``max_lateral_acc`` (the select stage's comfort bar);
* round r > 0 of a group with passing samples (Diffusion-ES, feasibility- and diversity-preserving): its
  parents are the passing samples so far in farthest-point order (:func:`farthest_point_order`: the best
  PDMS first, then always the one farthest, by ADE, from those already taken; cycled when fewer pass than
  the round needs), each moved to a nearby mode by :func:`~fte_pipeline.planner.anchors.perturb`: a speed
  scale uniform in ``speed_range``, capped where it would take the parent's peak lateral acceleration over
  ``lateral_acc`` (:func:`~fte_pipeline.planner.anchors.comfortable_speed_scale`; 0: no cap), and a lateral
  shift uniform in +- ``perturb_lateral`` m at 4 s, eased in with zero lateral speed and acceleration at t0
  and a peak lateral acceleration of :data:`~fte_pipeline.planner.anchors.LATERAL_PEAK_ACC` x shift / 16
  m/s^2 (a shift that would take the parent's end pose out of the group's intent, or within
  :data:`GEOMETRY_MARGIN_M` of leaving it, is dropped, keeping the speed change); both ranges shrink with
  the round (their distance from no change x ``perturb_shrink`` ** (r - 1), Diffusion-ES's shrinking
  mutation scale: children of children drift less, so fewer fail on comfort, drivable area and TTC),
  then re-noised to ``start_steps[r]`` with ``noise_scales[r]`` and denoised again;
* a group with no passing sample after round 0 gets one *widening* round instead: the anchors round 0 did
  not sample first, then all, each perturbed with wider ranges (:func:`_perturbations`); if still nothing
  passes it stops (its
  later rounds are neither sampled nor scored: ``GroupResult.stopped``).
  Parents are never copied into the result: every row is a fresh denoised sample.

Every round's samples are returned with their round and parent (the anchor name for rounds from anchors,
the parent's candidate id after). Sample i of round r uses generator seed :func:`search_seed` of (run seed,
token, intent, r, i), the perturbations of round r index -2, so results are deterministic.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field

import numpy as np

from fte_pipeline.geometry.distance import pairwise_distance
from fte_pipeline.geometry.intent import GEOMETRIC_INTENTS, agrees
from fte_pipeline.geometry.kinematics import peak_lateral_acceleration
from fte_pipeline.planner.anchors import (
    BLEND_S, Anchors, along_path, arc_lengths, build_anchors, comfortable_speed_scale, pdm_closed_anchors, perturb, reference_travel, retime,
)
from fte_pipeline.planner.interface import polynomial_projection
from fte_pipeline.scene.datatypes import Scene
from fte_pipeline.scoring.api import score_columns, simulate_candidates
from fte_pipeline.scoring.config import ScorerConfig
from fte_pipeline.scoring.metrics.comfort import MAX_ABS_LAT_ACCEL
from fte_pipeline.sources.intent_route import intent_routes, scene_with_route


#: the anchor path kinds (:func:`anchor_path_kind`): PDM-Closed's proposals, the route centerline offsets, the
#: human's own path and the adjacent lanes.
PATH_KINDS = ("pdm", "route", "human", "left-lane", "right-lane")


@dataclass(frozen=True)
class SearchSettings:
    """Per-round sample counts, noise scales and DDIM start indices (equal lengths), the scorer budget per
    scene, the smooth-noise basis size, the perturbation ranges (speed scale, lateral shift m), whether samples
    are projected through the scorer's tracker, the PDMS bar a sample must pass (above it and >= the human's)
    to become a parent, whether denoised samples keep their anchor's / parent's distance travelled by every
    waypoint, whether only the smooth part of the planner step is kept, the per-round shrink factor of the
    perturbation ranges, the lateral acceleration (m/s^2, 0: none) that caps a parent's speed scale, the
    fraction of the planner step kept, the anchor path kinds (:func:`anchor_path_kind`) whose samples and
    descendants keep their path and the peak lateral acceleration a parent may have (m/s^2, 0: any; see the
    module docstring)."""

    round_sizes: tuple[int, ...] = (32, 32, 48, 48, 48, 48)
    noise_scales: tuple[float, ...] = (1.2, 1.2, 1.0, 1.0, 1.0, 1.0)
    start_steps: tuple[int, ...] = (4, 4, 4, 4, 4, 4)
    scene_budget: int = 256
    smooth_basis: int = 3
    speed_range: tuple[float, float] = (0.9, 1.3)
    perturb_lateral: float = 1.5
    project: bool = True
    pass_bar: float = 0.95
    keep_speed: bool = True
    smooth_residual: bool = True
    perturb_shrink: float = 0.8
    lateral_acc: float = 2.5
    residual_scale: float = 1.0
    along_path: tuple[str, ...] = ()
    max_lateral_acc: float = MAX_ABS_LAT_ACCEL

    def __post_init__(self) -> None:
        n = len(self.round_sizes)
        if n < 1 or len(self.noise_scales) != n or len(self.start_steps) != n:
            raise ValueError("search: round sizes, noise scales and start steps need one value per round (>= 1 round)")
        if any(k < 1 for k in self.round_sizes) or any(s < 0 for s in self.noise_scales):
            raise ValueError("search: round sizes must be >= 1 and noise scales >= 0")
        lo, hi = self.speed_range
        if self.scene_budget < 1 or not 0 <= self.smooth_basis <= 8 or not 0.5 <= lo <= hi <= 2.0 or self.perturb_lateral < 0:
            raise ValueError("search: scene budget must be >= 1, smooth basis 0..8, speed range lo <= hi within [0.5, 2], lateral >= 0")
        if (not 0.0 < self.perturb_shrink <= 1.0 or self.lateral_acc < 0 or not 0.0 <= self.residual_scale <= 1.0
                or self.max_lateral_acc < 0):
            raise ValueError("search: perturb_shrink must be in (0, 1], lateral_acc and max_lateral_acc >= 0 and "
                             "residual_scale in [0, 1]")
        unknown = set(self.along_path) - set(PATH_KINDS)
        if unknown:
            raise ValueError(f"search: along_path kinds must be among {PATH_KINDS}, got {sorted(unknown)}")


def group_budget(settings: SearchSettings, groups_in_scene: int) -> int:
    """Most scorer calls of one of a scene's ``groups_in_scene`` groups: an even share of the scene budget,
    at most the sum of the round sizes."""
    return min(sum(settings.round_sizes), settings.scene_budget // max(groups_in_scene, 1))


def round_plan(settings: SearchSettings, budget: int) -> list[int]:
    """Samples of each round for a group with ``budget`` calls: the round sizes, truncated so their sum is
    at most ``budget`` (trailing rounds may get 0)."""
    cum = np.minimum(np.cumsum(settings.round_sizes), budget)
    return np.diff(np.concatenate([[0], cum])).astype(int).tolist()


def _anchor_capped(plan: list[int], num_anchors: int) -> list[int]:
    """``plan`` with round 0 cut to ``num_anchors`` (each anchor once: a second copy would differ only by the
    tiny truncated-diffusion noise) and the cut samples added to round 1 (where there is one)."""
    surplus = max(plan[0] - num_anchors, 0)
    if not surplus or len(plan) < 2:
        return plan
    return [plan[0] - surplus, plan[1] + surplus] + plan[2:]


@dataclass
class Group:
    """One (scene, intent) to search: ``scored`` is the scene carrying the intent's route; ``human_pdms`` the
    human GT's PDMS under the scene's own route; ``anchors_first`` how many leading anchors (PDM-Closed's)
    round 0 always samples; ``budget`` its most scorer calls (:func:`group_budget`; 0: the sum of the round sizes)."""

    scene: Scene
    intent: str
    kind: str
    scored: Scene
    anchors: Anchors
    human_pdms: float
    anchors_first: int = 0
    budget: int = 0


@dataclass
class GroupResult:
    """All rounds' samples of a group: (N, 8, 3) ``poses`` and per sample round, index, parent, seed, noise scale,
    PDMS, whether it is path-kept (``along``: rooted at an ``along_path`` anchor kind); ``stopped`` the first round not run because no sample passed (-1: all rounds ran); ``widened`` whether
    round 1 was a widening round."""

    poses: np.ndarray
    rounds: np.ndarray
    indices: np.ndarray
    parents: list[str]
    seeds: np.ndarray
    scales: np.ndarray
    pdms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    along: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    stopped: int = -1
    widened: bool = False


def search_seed(run_seed: int, token: str, intent: str, round_: int, index: int) -> int:
    """A non-negative int64 seed from sha256 of (run seed, token, intent, round, index)."""
    key = f"{int(run_seed)}|{token}|{intent}|search-r{int(round_)}|{int(index)}".encode()
    return int.from_bytes(hashlib.sha256(key).digest()[:8], "little") >> 1


def anchor_path_kind(name: str) -> str:
    """The path kind of an anchor name "<path>|<profile>": the path without its signed offset ("pdm+0.5|f0.8" ->
    "pdm", "route-0.5|v0.6" -> "route", "human|h1.2" -> "human", "left-lane|v1" -> "left-lane")."""
    return re.sub(r"[+-][0-9.]+$", "", name.split("|", 1)[0])


def candidate_id(token: str, intent: str, round_: int, index: int) -> str:
    return f"{token}:{intent}:r{round_}:{index}"


def _round0_anchor_index(num_anchors: int, k: int, first: int = 0) -> np.ndarray:
    """(k,) anchor indices of round 0: anchors 0 .. ``first`` - 1 once each (as many as fit), the remaining
    slots spread evenly over the other anchors; cycles through all anchors when there are at most k."""
    if num_anchors <= k:
        return np.arange(k) % num_anchors
    head = np.arange(min(first, k))
    rest = k - len(head)
    return np.concatenate([head, len(head) + (np.arange(rest) * (num_anchors - len(head))) // max(rest, 1)])


def farthest_point_order(poses: np.ndarray, fitness: np.ndarray) -> np.ndarray:
    """(n,) order of (n, 8, 3) trajectories: the fittest first (lowest index on ties), then repeatedly the one
    whose ADE to the nearest already taken is largest (lowest index on ties)."""
    n = len(poses)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    d = pairwise_distance(poses, poses, "ade")
    order = [int(np.argmax(fitness))]
    nearest = d[order[0]].copy()
    nearest[order[0]] = -np.inf
    for _ in range(n - 1):
        j = int(np.argmax(nearest))
        order.append(j)
        nearest = np.minimum(nearest, d[j])
        nearest[order] = -np.inf
    return np.asarray(order, dtype=np.int64)


def passes(g: Group, res: GroupResult, settings: SearchSettings) -> np.ndarray:
    """(N,) bool: the group's samples so far that pass (see the module docstring)."""
    ok = (res.pdms > settings.pass_bar) & (res.pdms >= g.human_pdms)
    if g.intent in GEOMETRIC_INTENTS:
        ok &= agrees(np.full(len(ok), g.intent, dtype=object), res.poses[:, -1])
    if settings.max_lateral_acc > 0:
        ok &= peak_lateral_acceleration(res.poses) <= settings.max_lateral_acc
    return ok


def _perturbations(settings: SearchSettings, seed: int, k: int, widen: bool, r: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(k,) speed scales and (k,) lateral shifts (m) of one group's round r >= 1: uniform in ``speed_range`` and
    +- ``perturb_lateral``, both ranges' distance from no change x ``perturb_shrink`` ** (r - 1); ``widen``:
    speed scales in [min(lo, 2 - hi), 2 hi - lo] and twice the lateral range."""
    u = np.random.default_rng(seed).random((2, k))
    lo, hi = settings.speed_range
    if widen:
        lo, hi = min(lo, 2.0 - hi), 2.0 * hi - lo
    f = settings.perturb_shrink ** max(r - 1, 0)
    lo, hi = 1.0 + f * (lo - 1.0), 1.0 + f * (hi - 1.0)
    return lo + (hi - lo) * u[0], f * (1.0 + widen) * settings.perturb_lateral * (2.0 * u[1] - 1.0)


#: a lateral shift is kept only if its end pose shifted this much further still shows the group's intent, m.
GEOMETRY_MARGIN_M = 0.75


def _perturbed(g: Group, settings: SearchSettings, poses: np.ndarray, speed: np.ndarray, lateral: np.ndarray) -> np.ndarray:
    """:func:`~fte_pipeline.planner.anchors.perturb` of (k, 8, 3) ``poses``; where the end pose shifted
    :data:`GEOMETRY_MARGIN_M` beyond ``lateral`` would not show the group's (left / straight / right) intent,
    the shift is dropped and only the speed changes (the planner step and the tracker move samples a little)."""
    speed = comfortable_speed_scale(poses, speed, settings.lateral_acc)
    out = perturb(poses, speed, lateral)
    if g.intent in GEOMETRIC_INTENTS:
        beyond = perturb(poses, speed, lateral + GEOMETRY_MARGIN_M * np.sign(lateral))
        off = ~agrees(np.full(len(out), g.intent, dtype=object), beyond[:, -1])
        if off.any():
            out[off] = perturb(poses[off], speed[off], np.zeros(int(off.sum())))
    return out


def _along(g: Group, settings: SearchSettings, idx: np.ndarray) -> np.ndarray:
    """(k,) bool: the anchors ``idx`` of ``g`` whose path kind is one of ``settings.along_path``."""
    return np.array([anchor_path_kind(g.anchors.names[j]) in settings.along_path for j in idx], dtype=bool)


def _parents(g: Group, res: GroupResult, settings: SearchSettings, r: int, k: int,
             run_seed: int) -> tuple[np.ndarray | None, list[str], np.ndarray, bool]:
    """(k, 8, 3) parent poses of round r > 0, their names, whether each keeps its path and whether it is a
    widening round; None: stop."""
    passing = np.flatnonzero(passes(g, res, settings))
    seed = search_seed(run_seed, g.scene.token, g.intent, r, -2)
    if len(passing):
        idx = passing[farthest_point_order(res.poses[passing], res.pdms[passing])][np.arange(k) % len(passing)]
        speed, lateral = _perturbations(settings, seed, k, False, r)
        names = [candidate_id(g.scene.token, g.intent, int(res.rounds[j]), int(res.indices[j])) for j in idx]
        along = res.along[idx]
        return _perturbed(g, settings, res.poses[idx], speed, lateral), names, along, False
    if r > 1 or res.widened:
        return None, [], np.zeros(0, dtype=bool), False
    used = set(_round0_anchor_index(len(g.anchors.names), int((res.rounds == 0).sum()), g.anchors_first).tolist())
    pool = np.array([j for j in range(len(g.anchors.names)) if j not in used] + sorted(used), dtype=np.int64)
    idx = pool[np.arange(k) % len(pool)]
    speed, lateral = _perturbations(settings, seed, k, True, r)
    along = _along(g, settings, idx)
    return _perturbed(g, settings, g.anchors.poses[idx], speed, lateral), [f"anchor:{g.anchors.names[j]}" for j in idx], along, True


def search(planner, groups: list[Group], settings: SearchSettings, run_seed: int, scorer_config: ScorerConfig) -> list[GroupResult]:
    """Runs every round for a batch of groups (one planner call per round over the groups still searching,
    padded to the round's largest sample count); see the module docstring.

    ``planner`` needs ``features(scenes, intents)`` and
    ``refine_features(feats, anchors, start, noise_scale, seeds, smooth_basis)``
    (:class:`~fte_pipeline.planner.interface.DiffusionPlanner`). Raises what the planner or scorer raises.
    """
    feats = planner.features([g.scene for g in groups], [g.intent for g in groups])
    results = [GroupResult(np.zeros((0, 8, 3)), np.zeros(0, np.int32), np.zeros(0, np.int32), [], np.zeros(0, np.int64),
                           np.zeros(0)) for _ in groups]
    plans = [_anchor_capped(round_plan(settings, g.budget or sum(settings.round_sizes)), len(g.anchors.names)) for g in groups]
    for r, (scale, start) in enumerate(zip(settings.noise_scales, settings.start_steps)):
        active, parents_x, parent_names, alongs = [], [], [], []
        for b, (g, res) in enumerate(zip(groups, results)):
            k = plans[b][r]
            if res.stopped >= 0 or k == 0:
                continue
            if r == 0:
                idx = _round0_anchor_index(len(g.anchors.names), k, g.anchors_first)
                x, names = g.anchors.poses[idx], [f"anchor:{g.anchors.names[j]}" for j in idx]
                along = _along(g, settings, idx)
            else:
                x, names, along, widened = _parents(g, res, settings, r, k, run_seed)
                if x is None:
                    res.stopped = r
                    continue
                res.widened |= widened
            active.append(b)
            parents_x.append(x)
            parent_names.append(names)
            alongs.append(along)
        if not active:
            continue
        width = max(len(x) for x in parents_x)
        sub = {key: v[active] for key, v in feats.items()} if len(active) < len(groups) else feats
        seeds = np.zeros((len(active), width), dtype=np.int64)
        padded = np.zeros((len(active), width, 8, 3))
        locked = np.zeros((len(active), width), dtype=bool)
        for j, (b, x) in enumerate(zip(active, parents_x)):
            locked[j, : len(x)] = alongs[j]
            seeds[j, : len(x)] = [search_seed(run_seed, groups[b].scene.token, groups[b].intent, r, i) for i in range(len(x))]
            padded[j, : len(x)], padded[j, len(x) :] = x, x[:1]
        out = planner.refine_features(sub, padded, start, scale, seeds, settings.smooth_basis)
        if settings.smooth_residual and settings.smooth_basis:
            out = padded + settings.residual_scale * np.einsum("ij,bkjc->bkic", polynomial_projection(settings.smooth_basis), out - padded)
        elif settings.residual_scale != 1.0:
            out = padded + settings.residual_scale * (out - padded)
        if locked.any():  # path-kept samples: only the planner step's progress along the parent's path
            out[locked] = along_path(padded[locked], arc_lengths(out[locked]))
        if settings.keep_speed:
            out = retime(out.reshape(-1, 8, 3), padded.reshape(-1, 8, 3)).reshape(out.shape)
        for j, b in enumerate(active):
            g, res, k = groups[b], results[b], len(parents_x[j])
            poses = simulate_candidates(g.scored, out[j, :k], scorer_config)[:, 5::5, :3] if settings.project else out[j, :k]
            pdms = np.asarray(score_columns(g.scored, poses, config=scorer_config)["pdms"], dtype=np.float64)
            res.poses = np.concatenate([res.poses, poses])
            res.rounds = np.concatenate([res.rounds, np.full(k, r, np.int32)])
            res.indices = np.concatenate([res.indices, np.arange(k, dtype=np.int32)])
            res.parents += parent_names[j]
            res.seeds = np.concatenate([res.seeds, seeds[j, :k]])
            res.scales = np.concatenate([res.scales, np.full(k, float(scale))])
            res.pdms = np.concatenate([res.pdms, pdms])
            res.along = np.concatenate([res.along, alongs[j]])
    return results


@dataclass(frozen=True)
class AnchorSettings:
    """Anchor options (:func:`~fte_pipeline.planner.anchors.build_anchors`: offsets, speed profiles, the human
    path and the blend time of the ego's offset, s), and the filters of
    :func:`build_groups`: ``min_travel`` (fraction of PDM-Closed's EP reference travel, 0: off) and
    ``max_lateral_acc`` (m/s^2, 0: off)."""

    offsets: tuple[float, ...] = (-0.5, 0.0, 0.5)
    speed_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
    human_scales: tuple[float, ...] = (0.8, 1.0, 1.2)
    min_travel: float = 0.9
    max_lateral_acc: float = 0.0
    human_path: bool = True
    blend_s: float = BLEND_S

    def __post_init__(self) -> None:
        if not self.blend_s > 0:
            raise ValueError(f"search: anchor blend_s must be > 0 seconds, got {self.blend_s}")


def build_groups(
    scenes: list[Scene], challenging: set[str], intra: bool, inter_intents: list[str], anchors: AnchorSettings,
    scorer_config: ScorerConfig, settings: SearchSettings | None = None,
) -> tuple[list[Group], list[tuple[str, str, str]], list[tuple[str, str]]]:
    """The search groups of a shard: the scene's own command for every scene (``intra``) and each of
    ``inter_intents`` but the own one for challenging scenes, each with its intent's route
    (:func:`~fte_pipeline.sources.intent_route.intent_routes`; "unknown" keeps the scene's route).

    Every group of left / straight / right (intra and inter) keeps only the anchors whose 4 s geometry shows
    its intent (:func:`~fte_pipeline.geometry.intent.agrees`), so its samples start where the label holds;
    of those, only the ones that travel ``anchors.min_travel`` x PDM-Closed's EP reference travel and stay
    within ``anchors.max_lateral_acc`` (each where it is on, leaves some and, for the first, the reference
    travels over EP's 5 m floor). With ``settings``, each group's ``budget`` is its share of the scene budget (:func:`group_budget`) over
    the scene's feasible groups.

    Returns:
        groups, infeasible (token, intent, reason) and failed (token, error) for scenes that cannot be scored.
    """
    groups: list[Group] = []
    infeasible: list[tuple[str, str, str]] = []
    failed: list[tuple[str, str]] = []
    for scene in scenes:
        first_group = len(groups)
        own = scene.ego.command_name
        wanted = ([(own, "intra")] if intra else []) + (
            [(i, "inter") for i in inter_intents if i != own] if scene.token in challenging else [])
        if not wanted:
            continue
        try:
            human = float(score_columns(scene, np.asarray(scene.ego.future_poses)[None], config=scorer_config)["pdms"][0])
            routes = intent_routes(scene)
        except Exception as exc:
            failed.append((scene.token, f"{type(exc).__name__}: {exc}"))
            continue
        for intent, kind in wanted:
            ir = routes.get(intent)
            if ir is not None and ir.route is None:
                infeasible.append((scene.token, intent, ir.reason))
                continue
            route = scene.route if ir is None else ir.route
            scored = scene if ir is None else scene_with_route(scene, ir)
            try:
                pdm, limit = pdm_closed_anchors(scored, scorer_config)
            except Exception as exc:
                failed.append((scene.token, f"{type(exc).__name__}: {exc}"))
                continue
            own_anchors = build_anchors(scene, route, list(anchors.offsets), list(anchors.speed_fractions), list(anchors.human_scales), limit,
                                        anchors.human_path, anchors.blend_s)
            a = Anchors(np.concatenate([pdm.poses, own_anchors.poses]), pdm.names + own_anchors.names)
            first = len(pdm.names)
            ok = np.ones(len(a.names), dtype=bool)
            if intent in GEOMETRIC_INTENTS:
                ok &= agrees(np.full(len(a.names), intent, dtype=object), a.poses[:, -1])
            if anchors.min_travel > 0 and ok.any():
                ref = reference_travel(scored, scorer_config)
                far = arc_lengths(a.poses)[:, -1] >= anchors.min_travel * ref
                if ref > scorer_config.progress_distance_threshold and (ok & far).any():
                    ok &= far
            if anchors.max_lateral_acc > 0:
                calm = peak_lateral_acceleration(a.poses) <= anchors.max_lateral_acc
                if (ok & calm).any():
                    ok &= calm
            first = int(ok[:first].sum())
            keep = np.flatnonzero(ok)
            a = Anchors(a.poses[keep], [a.names[j] for j in keep])
            if not a.names:
                infeasible.append((scene.token, intent, f"no anchor along its route shows {intent} geometry at 4 s"))
                continue
            groups.append(Group(scene, intent, kind, scored, a, human, first))
        if settings is not None:
            for g in groups[first_group:]:
                g.budget = group_budget(settings, len(groups) - first_group)
    return groups, infeasible, failed
