"""The persistent per-scene scorer cache: bit-identical scores from a cached context (real AV2 sample scenes
and a constructed one), stale entries rebuilt, the score stage writing it and the server reading it."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from export_fixtures import write_upstream
from fte_pipeline.runner.executor import run_stage
from fte_pipeline.scene.io import scenes_to_table
from fte_pipeline.scoring import api, scene_cache
from fte_pipeline.scoring.api import SCORE_COLUMNS, ScorerConfig, scene_entry, score_columns
from fte_pipeline.scoring.server import SceneStore, ScoringService, scene_shards
from score_stage_fixtures import candidates_table, road_scene
from scoring_fixtures import straight

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample" / "av2"
CONFIG = ScorerConfig()
A = "e" * 16


@pytest.fixture(scope="module")
def sample_scenes():
    if not SAMPLE.exists():
        pytest.skip("data/sample/av2 not present")
    from fte_pipeline.sources.registry import get_adapter
    from fte_pipeline.sources.windowing import cut_windows

    adapter = get_adapter("av2")
    item = next(iter(adapter.discover(SAMPLE)))
    return cut_windows(adapter.load(item))[0][::4][:3]


def _candidates(scene, k: int = 24, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    gt = np.asarray(scene.ego.future_poses, dtype=np.float64)
    return gt[None] + rng.normal(0.0, [0.8, 0.8, 0.05], size=(k, 8, 3)) * np.linspace(0.2, 1.0, 8)[None, :, None]


def _forget(token: str) -> None:
    """Drops ``token``'s in-memory structures, as a fresh process would not have them."""
    api.forget_scenes([token])


def _assert_same(a: dict, b: dict) -> None:
    for c in SCORE_COLUMNS:
        assert np.array_equal(a[c], b[c], equal_nan=True), c
        assert a[c].tobytes() == b[c].tobytes(), c


def test_cached_context_scores_bit_identical(tmp_path, sample_scenes):
    scenes = [*sample_scenes, road_scene(A)]
    for scene in scenes:
        _forget(scene.token)
        fresh = score_columns(scene, _candidates(scene), config=CONFIG)
        scene_cache.save(tmp_path, *scene_entry(scene, CONFIG), CONFIG)
        _forget(scene.token)
        cached = score_columns(scene.token, _candidates(scene), config=CONFIG, cache_dir=tmp_path)
        _assert_same(fresh, cached)
        loaded, baselines = scene_cache.load(tmp_path, scene.token, CONFIG)
        assert set(baselines) == {"pdm_closed", "pdm_closed_v1", "human"}
        built = scene_entry(scene, CONFIG)[0]
        for f in ("start", "history", "lane_on_route"):
            assert np.array_equal(getattr(loaded, f), getattr(built, f))
        assert loaded.obs_v1.ids.dtype == built.obs_v1.ids.dtype
        assert np.array_equal(loaded.drivable.pair_poly, built.drivable.pair_poly)
        assert len(loaded.red_lights.indices) == len(built.red_lights.indices)


def test_same_entry_same_bytes(tmp_path):
    scene = road_scene(A)
    path = scene_cache.save(tmp_path, *scene_entry(scene, CONFIG), CONFIG)
    first = path.read_bytes()
    scene_cache.save(tmp_path, *scene_entry(scene, CONFIG), CONFIG)
    assert path.read_bytes() == first
    assert first.startswith(scene_cache._MAGIC) and b"pickle" not in first.split(b"]]}", 1)[0]


def test_stale_entry_is_not_used(tmp_path, monkeypatch):
    scene = road_scene(A)
    scene_cache.save(tmp_path, *scene_entry(scene, CONFIG), CONFIG)
    other = dataclasses.replace(CONFIG, progress_distance_threshold=4.0)
    assert scene_cache.is_current(tmp_path, A, CONFIG)
    assert not scene_cache.is_current(tmp_path, A, other)
    assert scene_cache.load(tmp_path, A, other) is None
    assert scene_cache.is_current(tmp_path, A, dataclasses.replace(CONFIG, pdm_cache_size=3))  # sizes only
    monkeypatch.setattr(scene_cache, "CACHE_FORMAT", scene_cache.CACHE_FORMAT + 1)
    assert scene_cache.load(tmp_path, A, CONFIG) is None
    _forget(A)
    with pytest.raises(KeyError):  # a token alone needs a current entry
        score_columns(A, straight(6.0)[None], config=CONFIG, cache_dir=tmp_path)
    scene_cache.cache_path(tmp_path, A).write_bytes(b"not a zip")
    monkeypatch.undo()
    assert scene_cache.load(tmp_path, A, CONFIG) is None


def test_stage_writes_cache_server_reads_it(tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    scene = road_scene(A)
    write_upstream(run_dir, "ingest", {"scenes-00000-of-00001.parquet": scenes_to_table([scene])})
    write_upstream(run_dir, "expand", {"candidates-00000-of-00001.parquet": candidates_table(
        [(A, "straight", "intra", 0.5, 0, straight(6.5, lateral=0.3))])})
    run_stage("score", run_dir, show_progress=False)
    cache_dir = run_dir / "score" / "cache"
    assert scene_cache.is_current(cache_dir, A, CONFIG)
    _forget(A)
    store = SceneStore(scene_shards(run_dir))
    monkeypatch.setattr(store, "get", lambda token: pytest.fail("decoded the scene despite a current cache"))
    service = ScoringService(store, cache_dir=cache_dir)
    body = ('{"token": "%s", "poses": %s}' % (A, straight(6.5, lateral=0.3).tolist())).encode()
    served = json.loads(service.score(body, group=False))
    _forget(A)
    expected = score_columns(scene, straight(6.5, lateral=0.3)[None], config=CONFIG)
    assert served["ego_progress"] == float(expected["ep"][0])
    assert served["pdm_score"] == float(expected["epdms"][0])
    monkeypatch.setattr(scene_cache, "CACHE_FORMAT", scene_cache.CACHE_FORMAT + 1)  # the cache is now stale
    assert not scene_cache.is_current(cache_dir, A, CONFIG)
    run_stage("score", run_dir, show_progress=False, force=True)
    assert scene_cache.is_current(cache_dir, A, CONFIG)  # rebuilt by the stage
