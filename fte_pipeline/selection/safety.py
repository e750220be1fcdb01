"""Safety filter: keep a candidate only if its score beats a threshold and is not below the human GT's.

Scores are on the PDM scorer's 0-1 scale (the paper's "PDMS > 95" is ``pdms > 0.95``).
"""

from __future__ import annotations

import numpy as np

UNSAFE = "unsafe_pdms"
BELOW_HUMAN = "below_human"


def safety_reasons(
    scores: np.ndarray,
    human_scores: np.ndarray,
    min_score: float = 0.95,
    human_tolerance: float | None = 0.0,
) -> np.ndarray:
    """Why each candidate fails the safety filter ("" if it passes).

    Args:
        scores: (K,) candidate scores (finite; invalid rows are handled by the caller).
        human_scores: (K,) the human GT's score in each candidate's scene (NaN: not computable, no check).
        min_score: a candidate needs ``score > min_score``.
        human_tolerance: a candidate needs ``score >= human_score - human_tolerance``; None disables the check.

    Returns:
        (K,) object array of "", ``UNSAFE`` or ``BELOW_HUMAN`` (the first failed check).
    """
    scores = np.asarray(scores, dtype=np.float64)
    human_scores = np.asarray(human_scores, dtype=np.float64)
    reasons = np.full(scores.shape, "", dtype=object)
    if human_tolerance is not None:
        below = np.isfinite(human_scores) & (scores < human_scores - human_tolerance)
        reasons[below] = BELOW_HUMAN
    reasons[~(scores > min_score)] = UNSAFE
    return reasons
