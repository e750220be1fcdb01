"""Route-anchored truncated diffusion with the scorer in the loop (``fte expand --sampler search``).

Per (scene, intent) group:

* anchors: PDM-Closed's own 15 proposals on the intent's route
  (:func:`~fte_pipeline.planner.anchors.pdm_closed_anchors`) first, then the map anchors of
  :func:`~fte_pipeline.planner.anchors.build_anchors` (speed targets from the route's speed limit);
* round 0: ``round_sizes[0]`` samples: every PDM-Closed anchor once, the remaining slots spread evenly over
  the map anchors (:func:`_round0_anchor_index`), each noised to DDIM step index ``start_steps[0]`` with
  ``noise_scales[0]`` and denoised by the planner over the remaining steps (DiffusionDrive's truncated
  diffusion);
* every sample is scored in process (PDMS v1.1 under the intent's route, whose PDM-Closed is the EP
  reference); a sample *passes* at the select stage's bar: PDMS > ``pass_bar`` and >= the human's PDMS;
* round r > 0 (Diffusion-ES, feasibility-preserving): ``round_sizes[r]`` parents are drawn only from the
  passing samples so far, by systematic resampling with weights ``exp((PDMS - max) / temperature)``,
  re-noised to the later ``start_steps[r]`` with the shrinking ``noise_scales[r]`` and denoised again. A
  group with no passing sample stops (its later rounds are not sampled nor scored: ``GroupResult.stopped``).
  Parents are never copied into the result: every row is a fresh denoised sample.

Every round's samples are returned with their round and parent (the anchor name for round 0, the
parent's candidate id after). Sample i of round r uses generator seed :func:`search_seed` of (run seed,
token, intent, r, i), the resampling uniform index -1, so results are deterministic.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from fte_pipeline.geometry.intent import GEOMETRIC_INTENTS, agrees
from fte_pipeline.planner.anchors import Anchors, build_anchors, pdm_closed_anchors
from fte_pipeline.scene.datatypes import Scene
from fte_pipeline.scoring.api import score_trajectories
from fte_pipeline.scoring.config import ScorerConfig
from fte_pipeline.sources.intent_route import intent_routes, scene_with_route


@dataclass(frozen=True)
class SearchSettings:
    """Per-round sample counts, noise scales and DDIM start indices (equal lengths), the resampling temperature
    and the PDMS bar a sample must pass (above it and >= the human's) to be resampled."""

    round_sizes: tuple[int, ...] = (32, 16, 16)
    noise_scales: tuple[float, ...] = (1.2, 1.2, 1.0)
    start_steps: tuple[int, ...] = (4, 4, 4)
    temperature: float = 0.05
    pass_bar: float = 0.95

    def __post_init__(self) -> None:
        n = len(self.round_sizes)
        if n < 1 or len(self.noise_scales) != n or len(self.start_steps) != n:
            raise ValueError("search: round sizes, noise scales and start steps need one value per round (>= 1 round)")
        if any(k < 1 for k in self.round_sizes) or any(s < 0 for s in self.noise_scales) or self.temperature <= 0:
            raise ValueError("search: round sizes must be >= 1, noise scales >= 0 and the temperature > 0")

    @property
    def budget(self) -> int:
        """Most scorer calls per (scene, intent) group (a stopped group uses fewer)."""
        return sum(self.round_sizes)


@dataclass
class Group:
    """One (scene, intent) to search: ``scored`` is the scene carrying the intent's route; ``human_pdms`` the
    human GT's PDMS under the scene's own route; ``anchors_first`` how many leading anchors (PDM-Closed's)
    round 0 always samples."""

    scene: Scene
    intent: str
    kind: str
    scored: Scene
    anchors: Anchors
    human_pdms: float
    anchors_first: int = 0


@dataclass
class GroupResult:
    """All rounds' samples of a group: (N, 8, 3) ``poses`` and per sample round, index, parent, seed, noise scale,
    PDMS; ``stopped`` the first round not run because no sample passed (-1: all rounds ran)."""

    poses: np.ndarray
    rounds: np.ndarray
    indices: np.ndarray
    parents: list[str]
    seeds: np.ndarray
    scales: np.ndarray
    pdms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    stopped: int = -1


def search_seed(run_seed: int, token: str, intent: str, round_: int, index: int) -> int:
    """A non-negative int64 seed from sha256 of (run seed, token, intent, round, index)."""
    key = f"{int(run_seed)}|{token}|{intent}|search-r{int(round_)}|{int(index)}".encode()
    return int.from_bytes(hashlib.sha256(key).digest()[:8], "little") >> 1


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


def _resample(fitness: np.ndarray, k: int, temperature: float, u0: float) -> np.ndarray:
    """(k,) indices drawn by systematic resampling with softmax(fitness / temperature) weights."""
    w = np.exp((fitness - fitness.max()) / temperature)
    cdf = np.cumsum(w / w.sum())
    cdf[-1] = 1.0
    return np.searchsorted(cdf, (u0 + np.arange(k)) / k, side="right").clip(0, len(fitness) - 1)


def search(planner, groups: list[Group], settings: SearchSettings, run_seed: int, scorer_config: ScorerConfig) -> list[GroupResult]:
    """Runs every round for a batch of groups (one planner call per round over the groups still searching);
    see the module docstring.

    ``planner`` needs ``features(scenes, intents)`` and ``refine_features(feats, anchors, start, noise_scale, seeds)``
    (:class:`~fte_pipeline.planner.interface.DiffusionPlanner`). Raises what the planner or scorer raises.
    """
    feats = planner.features([g.scene for g in groups], [g.intent for g in groups])
    results = [GroupResult(np.zeros((0, 8, 3)), np.zeros(0, np.int32), np.zeros(0, np.int32), [], np.zeros(0, np.int64),
                           np.zeros(0)) for _ in groups]
    for r, (k, scale, start) in enumerate(zip(settings.round_sizes, settings.noise_scales, settings.start_steps)):
        active, parents_x, parent_names = [], [], []
        for b, (g, res) in enumerate(zip(groups, results)):
            if res.stopped >= 0:
                continue
            if r == 0:
                idx = _round0_anchor_index(len(g.anchors.names), k, g.anchors_first)
                parents_x.append(g.anchors.poses[idx])
                parent_names.append([f"anchor:{g.anchors.names[j]}" for j in idx])
            else:
                passing = np.flatnonzero((res.pdms > settings.pass_bar) & (res.pdms >= g.human_pdms))
                if len(passing) == 0:
                    res.stopped = r
                    continue
                u0 = np.random.default_rng(search_seed(run_seed, g.scene.token, g.intent, r, -1)).random()
                idx = passing[_resample(res.pdms[passing], k, settings.temperature, u0)]
                parents_x.append(res.poses[idx])
                parent_names.append([candidate_id(g.scene.token, g.intent, int(res.rounds[j]), int(res.indices[j])) for j in idx])
            active.append(b)
        if not active:
            break
        sub = {key: v[active] for key, v in feats.items()} if len(active) < len(groups) else feats
        seeds = np.array([[search_seed(run_seed, groups[b].scene.token, groups[b].intent, r, i) for i in range(k)] for b in active], dtype=np.int64)
        out = planner.refine_features(sub, np.stack(parents_x), start, scale, seeds)
        for j, b in enumerate(active):
            g, res = groups[b], results[b]
            pdms = score_trajectories(g.scored, out[j], config=scorer_config)["pdms"].to_numpy(np.float64)
            res.poses = np.concatenate([res.poses, out[j]])
            res.rounds = np.concatenate([res.rounds, np.full(k, r, np.int32)])
            res.indices = np.concatenate([res.indices, np.arange(k, dtype=np.int32)])
            res.parents += parent_names[j]
            res.seeds = np.concatenate([res.seeds, seeds[j]])
            res.scales = np.concatenate([res.scales, np.full(k, float(scale))])
            res.pdms = np.concatenate([res.pdms, pdms])
    return results


@dataclass(frozen=True)
class AnchorSettings:
    """Anchor options (:func:`~fte_pipeline.planner.anchors.build_anchors`)."""

    offsets: tuple[float, ...] = (-0.5, 0.0, 0.5)
    speed_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
    human_scales: tuple[float, ...] = (0.8, 1.0, 1.2)


def build_groups(
    scenes: list[Scene], challenging: set[str], intra: bool, inter_intents: list[str], anchors: AnchorSettings,
    scorer_config: ScorerConfig,
) -> tuple[list[Group], list[tuple[str, str, str]], list[tuple[str, str]]]:
    """The search groups of a shard: the scene's own command for every scene (``intra``) and each of
    ``inter_intents`` but the own one for challenging scenes, each with its intent's route
    (:func:`~fte_pipeline.sources.intent_route.intent_routes`; "unknown" keeps the scene's route).

    Every group of left / straight / right (intra and inter) keeps only the anchors whose 4 s geometry shows
    its intent (:func:`~fte_pipeline.geometry.intent.agrees`), so its samples start where the label holds.

    Returns:
        groups, infeasible (token, intent, reason) and failed (token, error) for scenes that cannot be scored.
    """
    groups: list[Group] = []
    infeasible: list[tuple[str, str, str]] = []
    failed: list[tuple[str, str]] = []
    for scene in scenes:
        own = scene.ego.command_name
        wanted = ([(own, "intra")] if intra else []) + (
            [(i, "inter") for i in inter_intents if i != own] if scene.token in challenging else [])
        if not wanted:
            continue
        try:
            human = float(score_trajectories(scene, np.asarray(scene.ego.future_poses)[None], config=scorer_config)["pdms"].iloc[0])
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
            own_anchors = build_anchors(scene, route, list(anchors.offsets), list(anchors.speed_fractions), list(anchors.human_scales), limit)
            a = Anchors(np.concatenate([pdm.poses, own_anchors.poses]), pdm.names + own_anchors.names)
            first = len(pdm.names)
            if intent in GEOMETRIC_INTENTS:
                ok = agrees(np.full(len(a.names), intent, dtype=object), a.poses[:, -1])
                first = int(ok[:first].sum())
                keep = np.flatnonzero(ok)
                a = Anchors(a.poses[keep], [a.names[j] for j in keep])
            if not a.names:
                infeasible.append((scene.token, intent, f"no anchor along its route shows {intent} geometry at 4 s"))
                continue
            groups.append(Group(scene, intent, kind, scored, a, human, first))
    return groups, infeasible, failed
