"""Fixtures shared by several test modules."""

from __future__ import annotations

import atexit
import functools
import shutil
import tempfile
from pathlib import Path

import pytest

from navsim_fixtures import NavsimFixture, build_navsim_fixture
from pipeline_fixtures import run_pipeline


@pytest.fixture(autouse=True, scope="module")
def _fresh_scorer_memory():
    """Each test module starts with an empty in-memory scorer cache: it is keyed by token (a token names one scene),
    and the fixtures of different modules reuse tokens such as ``"a" * 16`` for different synthetic scenes."""
    from fte_pipeline.scoring.api import forget_scenes

    forget_scenes()
    yield


@pytest.fixture(scope="session")
def navsim_fixture(tmp_path_factory) -> NavsimFixture:
    """The NAVSIM / OpenScene fixture tree built once from the bundled nuScenes scenes (tests/navsim_fixtures.py)."""
    return build_navsim_fixture(tmp_path_factory.mktemp("navsim"))


@pytest.fixture
def kill_ingest_task(monkeypatch):
    """``undo = kill_ingest_task(i)``: ingest task ``i`` raises, as if its worker were killed, until ``undo()``."""
    from fte_pipeline.sources.stage import IngestStage

    original = IngestStage.run_shard

    def kill(index: int):
        def dies(self, task, config, ctx):
            if task.index == index:
                raise RuntimeError(f"simulated kill of ingest task {index}")
            return original(self, task, config, ctx)

        monkeypatch.setattr(IngestStage, "run_shard", dies)
        return lambda: monkeypatch.setattr(IngestStage, "run_shard", original)

    return kill


@pytest.fixture(scope="session")
def demo_run(tmp_path_factory):
    """The whole pipeline run locally on the bundled sample (FAST options): (run folder, manifests by stage).

    Shared by the end-to-end tests and the object-store / Ray runs that must reproduce its bytes.
    """
    run = tmp_path_factory.mktemp("e2e") / "demo"
    return run, run_pipeline(run)


@pytest.fixture(scope="session")
def moto_s3():
    """A real S3 API on loopback (moto server mode), started and stopped here; os.environ points AWS clients at it."""
    import os

    pytest.importorskip("moto.server", reason="moto[server] is in the test extra")
    from pipeline_fixtures import MotoS3

    s3 = MotoS3().start()
    saved = {k: os.environ.get(k) for k in s3.env}
    os.environ.update(s3.env)
    yield s3
    for key, value in saved.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value
    s3.stop()


@functools.lru_cache(maxsize=1)
def _shared_tiny() -> tuple[Path, object]:
    """One tiny Qwen2.5-VL checkpoint (in a temporary folder removed at exit) and its transformers backend for
    every test module (``tiny_checkpoint`` / ``tiny_backend``)."""
    from fte_pipeline.vlm.base import get_backend
    from fte_pipeline.vlm.tiny import build_tiny_qwen2_5_vl

    folder = Path(tempfile.mkdtemp(prefix="tiny-qwen2.5-vl-"))
    atexit.register(shutil.rmtree, folder, True)
    path = build_tiny_qwen2_5_vl(folder)
    return path, get_backend("transformers", model=str(path), device="cpu", batch_size=4)


@pytest.fixture
def tiny_checkpoint() -> Path:
    return _shared_tiny()[0]


@pytest.fixture
def tiny_backend(tiny_checkpoint):
    return _shared_tiny()[1]
