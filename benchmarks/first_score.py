"""First score of a real scene in a fresh process, right after `make install`: imports, loading the cached numba
kernels and building the scene's structures included (the scene's own loading excluded).

``python benchmarks/first_score.py`` (from the repository root) loads the first window of the first bundled AV2 log
and times ``score_columns`` on 3 speed-scaled copies of its logged future; prints ``first_score_s=<float> pdms=[...]``.
"""
import time
from pathlib import Path

import numpy as np

from fte_pipeline.sources.registry import get_adapter
from fte_pipeline.sources.windowing import cut_windows

root = Path("data/sample/av2")
adapter = get_adapter("av2")
scene = cut_windows(adapter.load(next(iter(adapter.discover(root)))))[0][0]
t0 = time.perf_counter()
from fte_pipeline.scoring.api import score_columns  # noqa: E402

cols = score_columns(scene, np.stack([scene.ego.future_poses * [f, 1.0, 1.0] for f in (0.8, 1.0, 1.2)]))
t1 = time.perf_counter()
print(f"first_score_s={t1 - t0:.2f} pdms={np.round(cols['pdms'], 4).tolist()}")
