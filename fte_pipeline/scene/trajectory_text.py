"""The released Curious-VLA trajectory text: step-wise normalization, ``"[PT, (x, y, h), ...]"``, parsing.

A trajectory is (8, 3) x, y, heading at 0.5 ... 4.0 s in the NAVSIM ego rear-axle frame at t0 (x forward,
y left; metres, radians). Text trajectories hold **per-step z-scores**
``z[t, d] = (v[t, d] - mean[t][d]) / std[t][d]`` (curious-vla-formats §2); de-normalization is
``v = z * std + mean``. Numbers are written with a sign and 2 decimals (``+1.02``, ``-0.47``) and zero as
``0.00`` without a sign, the style of the released answer example (§1.5).

The parser follows the released RL reward parser (``parse_trajectory_string_after_tag``, §2.1): take the text
after the LAST literal ``"future_trajectory"`` (with the double quotes), then the first non-greedy ``[...]``,
then the first 8 ``(num, num, num)`` tuples, numbers matching ``[+-]?\\d+\\.?\\d*`` (no exponents, no leading
dots); fewer than 8 tuples means no trajectory. :func:`find_numeric_triples` applies the released eval parser's
rule (every 3-number tuple in ``()`` or ``[]`` anywhere in the text), used to check that nothing but the
trajectory looks like one.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

NUM_STEPS = 8
#: Placeholder token the released text puts before the tuples.
PT_TOKEN = "PT"
#: The JSON key the reward parser splits on (quotes included).
TRAJECTORY_KEY = '"future_trajectory"'

_NUM = r"[+-]?\d+\.?\d*"
_TUPLE_RE = re.compile(rf"\(\s*({_NUM})\s*,\s*({_NUM})\s*,\s*({_NUM})\s*\)")
_LIST_RE = re.compile(r"\[(.*?)\]")
_ANY_TRIPLE_RE = re.compile(rf"[\(\[]\s*({_NUM})\s*,\s*({_NUM})\s*,\s*({_NUM})\s*[\)\]]")

#: The released navtrain statistics (``stats/trajectory_stats_train.json``, 103,288 human GT futures).
NAVTRAIN_MEAN = (
    (2.31000988527021, 0.013662558248390844, 0.011640506720386358),
    (4.606891981066388, 0.058003489302162814, 0.023355265772208485),
    (6.886518807491007, 0.13266977158454044, 0.03485367681035272),
    (9.14315288589981, 0.2360182307484342, 0.04579801649935848),
    (11.36963933818203, 0.36530378628307997, 0.05593551856649858),
    (13.558712476455257, 0.5171814004385925, 0.06514203534367734),
    (15.704015897751797, 0.6882382267309959, 0.0734515658824195),
    (17.800932056511083, 0.8750201330375723, 0.08096411683777281),
)
NAVTRAIN_STD = (
    (1.5374898762751932, 0.07133818635027929, 0.058588732475928704),
    (3.025315414414952, 0.2894509843748429, 0.11593699886723137),
    (4.462777492979585, 0.6525738115432842, 0.17163369834446818),
    (5.85337468230413, 1.15190427278414, 0.22559214583737658),
    (7.207833350844001, 1.7763941286752147, 0.27758490133453184),
    (8.542386874300647, 2.513753350878372, 0.32713564203988915),
    (9.873612487638493, 3.3511656112196557, 0.37358010840102607),
    (11.215543072126291, 4.27579579389259, 0.41629580495346663),
)
NAVTRAIN_NUM_POINTS = 103288


@dataclass(frozen=True)
class TrajectoryStats:
    """Per-step normalization statistics in the released ``{"mean", "std", "num_points"}`` schema.

    Attributes:
        mean: (8, 3) per-step mean of x, y (metres), heading (radians).
        std: (8, 3) per-step standard deviation, same units; every entry > 0.
        num_points: number of trajectories the statistics were computed over.
    """

    mean: np.ndarray
    std: np.ndarray
    num_points: int

    def __post_init__(self) -> None:
        mean = np.asarray(self.mean, dtype=np.float64)
        std = np.asarray(self.std, dtype=np.float64)
        if mean.shape != (NUM_STEPS, 3) or std.shape != (NUM_STEPS, 3):
            raise ValueError(f"stats: mean and std must be (8, 3), got {mean.shape} and {std.shape}")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std > 0)):
            raise ValueError("stats: mean must be finite and std finite and > 0")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "std", std)
        object.__setattr__(self, "num_points", int(self.num_points))

    def to_json_dict(self) -> dict:
        """The released schema: ``{"mean": [[x, y, h] x 8], "std": [[x, y, h] x 8], "num_points": int}``."""
        return {"mean": self.mean.tolist(), "std": self.std.tolist(), "num_points": self.num_points}

    def to_json(self) -> str:
        return json.dumps(self.to_json_dict(), indent=2) + "\n"

    def fingerprint(self) -> str:
        """``"sha256:<hex>"`` of the values (mean, std, num_points; canonical JSON, float repr), independent of
        the file's layout: the same statistics always give the same fingerprint, any changed value another."""
        canonical = json.dumps(self.to_json_dict(), sort_keys=True, separators=(",", ":"))
        return "sha256:" + hashlib.sha256(canonical.encode()).hexdigest()

    @classmethod
    def from_json_dict(cls, data: dict, where: str = "stats") -> "TrajectoryStats":
        missing = [k for k in ("mean", "std", "num_points") if k not in data]
        if missing:
            raise ValueError(f"{where}: missing keys {missing}")
        try:
            return cls(mean=np.asarray(data["mean"]), std=np.asarray(data["std"]), num_points=data["num_points"])
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from exc

    @classmethod
    def load(cls, path: str | Path) -> "TrajectoryStats":
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc})") from exc
        return cls.from_json_dict(data, where=str(path))


def navtrain_stats() -> TrajectoryStats:
    """The released navtrain statistics, for compatibility with released checkpoints."""
    return TrajectoryStats(np.array(NAVTRAIN_MEAN), np.array(NAVTRAIN_STD), NAVTRAIN_NUM_POINTS)


def normalize(poses: np.ndarray, stats: TrajectoryStats) -> np.ndarray:
    """(..., 8, 3) metres/radians -> (..., 8, 3) per-step z-scores."""
    return (np.asarray(poses, dtype=np.float64) - stats.mean) / stats.std


def denormalize(z: np.ndarray, stats: TrajectoryStats) -> np.ndarray:
    """(..., 8, 3) z-scores -> (..., 8, 3) metres/radians (``z * std + mean``)."""
    return np.asarray(z, dtype=np.float64) * stats.std + stats.mean


def format_value(value: float) -> str:
    """A sign and 2 decimals (``+1.02``, ``-0.47``); a value that rounds to zero is ``0.00``."""
    text = f"{float(value):+.2f}"
    return "0.00" if text in ("+0.00", "-0.00") else text


def format_trajectory(z: np.ndarray) -> str:
    """(8, 3) values (already normalized) -> ``"[PT, (+1.02, +1.35, +0.31), ...]"``."""
    z = np.asarray(z, dtype=np.float64)
    if z.shape != (NUM_STEPS, 3):
        raise ValueError(f"trajectory must be (8, 3), got {z.shape}")
    if not np.all(np.isfinite(z)):
        raise ValueError("trajectory has non-finite values")
    tuples = ", ".join("(" + ", ".join(format_value(v) for v in row) + ")" for row in z)
    return f"[{PT_TOKEN}, {tuples}]"


def trajectory_to_text(poses: np.ndarray, stats: TrajectoryStats) -> str:
    """(8, 3) poses in metres/radians -> the normalized trajectory string."""
    return format_trajectory(normalize(poses, stats))


def parse_trajectory(text: str) -> np.ndarray | None:
    """The released reward parser's rules: (8, 3) values found after the last ``"future_trajectory"``, or None."""
    if TRAJECTORY_KEY not in text:
        return None
    tail = text.split(TRAJECTORY_KEY)[-1]
    found = _LIST_RE.search(tail)
    if found is None:
        return None
    tuples = _TUPLE_RE.findall(found.group(1))
    if len(tuples) < NUM_STEPS:
        return None
    return np.array(tuples[:NUM_STEPS], dtype=np.float64)


def text_to_trajectory(text: str, stats: TrajectoryStats) -> np.ndarray | None:
    """Parses a response (reward-parser rules) and de-normalizes: (8, 3) metres/radians, or None."""
    z = parse_trajectory(text)
    return None if z is None else denormalize(z, stats)


def find_numeric_triples(text: str) -> list[tuple[str, str, str]]:
    """Every 3-number tuple in ``()`` or ``[]`` in ``text`` (the released eval parser scans for these)."""
    return _ANY_TRIPLE_RE.findall(text)


def rounding_tolerance(stats: TrajectoryStats) -> np.ndarray:
    """(8, 3) largest de-normalization error caused by 2-decimal rounding: ``0.005 * std`` (+ float slack)."""
    return 0.005 * stats.std + 1e-9
