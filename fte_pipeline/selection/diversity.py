"""Greedy geometric diversity among the safe candidates of one scene.

Trajectories are (8, 3) x, y, heading in the ego rear-axle frame at t0 (metres, radians); distances use the
x, y positions only and are in metres. Two trajectories are "within the margin" when their distance is
``<= margin``. The greedy pass drops every candidate within the margin of the human GT, then walks the rest in
the given order, retaining a candidate if it is still alive and pruning every alive candidate within the margin
of it, so no two retained trajectories (nor a retained one and the GT) are within the margin.
"""

from __future__ import annotations

import numpy as np

from fte_pipeline.geometry.distance import pairwise_distance

NEAR_HUMAN = "near_human"
NEAR_SELECTED = "near_selected:"
CAP = "cap"


def greedy_diverse(
    poses: np.ndarray,
    candidate_ids: list[str],
    human: np.ndarray | None,
    margin: float,
    metric: str = "ade",
    max_selected: int = 0,
) -> np.ndarray:
    """Drop reasons for candidates of one scene given in greedy order ("" = retained).

    Args:
        poses: (K, 8, 3) safe candidates, already in the greedy order (e.g. best score first).
        candidate_ids: (K,) their ids, used in ``near_selected:<candidate_id>``.
        human: (8, 3) the human GT, or None to skip the ``near_human`` check.
        margin: metres; candidates at distance ``<= margin`` are within the margin.
        metric: "ade", "fde" or "max" (see :func:`pairwise_distance`).
        max_selected: retain at most this many (0 = no cap); later survivors get ``cap``.

    Returns:
        (K,) object array of "", ``near_human``, ``near_selected:<id>`` or ``cap``.
    """
    poses = np.asarray(poses, dtype=np.float64)
    k = len(poses)
    reasons = np.full(k, "", dtype=object)
    if k == 0:
        return reasons
    alive = np.ones(k, dtype=bool)
    if human is not None:
        near = pairwise_distance(poses, np.asarray(human)[None], metric)[:, 0] <= margin
        reasons[near] = NEAR_HUMAN
        alive &= ~near
    dist = pairwise_distance(poses, poses, metric)
    retained = 0
    for i in range(k):
        if not alive[i]:
            continue
        if max_selected and retained >= max_selected:
            reasons[alive] = CAP
            break
        retained += 1
        alive[i] = False
        pruned = alive & (dist[i] <= margin)
        reasons[pruned] = NEAR_SELECTED + candidate_ids[i]
        alive &= ~pruned
    return reasons
