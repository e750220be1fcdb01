"""One writer per stage, and downstream stages refuse upstream files their manifest does not vouch for.

Before: two ``fte score`` on one run with different configs interleaved their shards under a manifest naming
one config, and ``select`` read them. After: the second writer is refused with a one-line message naming the
holder (pid, host, since), a lock left by a killed writer is taken over, and every stage checks each input's
sha256 and each upstream shard's config key against the upstream manifest before reading.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest

from fte_pipeline.cli import main
from fte_pipeline.runner.executor import run_stage
from fte_pipeline.runner.lock import StageLockedError, lock_path, stage_lock
from fte_pipeline.runner.manifest import UpstreamMismatchError, manifest_path

TOY, COPY = "runner_toy_stage:ToyStage", "runner_toy_stage:CopyStage"
HOLDER = """
import sys, time
from pathlib import Path
from fte_pipeline.runner.lock import stage_lock
with stage_lock(Path(sys.argv[1]), "fte toy (the first writer)"):
    print("locked", flush=True)
    time.sleep(120)
"""


def _cli(tmp_path, *args) -> list[str]:
    return [TOY, "--runs-root", str(tmp_path), "--run", "r", "--no-progress", *args]


def test_second_writer_is_refused_and_a_dead_writers_lock_is_taken_over(tmp_path, capsys):
    stage_dir = tmp_path / "r" / "toy"
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(stage_dir)], stdout=subprocess.PIPE, text=True,
                              env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert main(_cli(tmp_path, "--rows-per-shard", "7")) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"fte {TOY}: error: ") and "\n" not in err
        assert f"being written by another run: pid {holder.pid} on host" in err and str(lock_path(stage_dir)) in err
        assert not manifest_path(stage_dir).exists()  # the refused writer wrote nothing
    finally:
        holder.kill()  # SIGKILL: the lock file stays behind, stale
        holder.wait()
    assert json.loads(lock_path(stage_dir).read_text())["pid"] == holder.pid
    assert main(_cli(tmp_path)) == 0
    assert json.loads(manifest_path(stage_dir).read_text())["status"] == "complete"
    assert not lock_path(stage_dir).exists()


def test_lock_is_held_during_a_run_and_refuses_the_same_process_too(tmp_path):
    with stage_lock(tmp_path / "r" / "toy", "outer"):
        with pytest.raises(StageLockedError, match="being written by another run"):
            run_stage(TOY, tmp_path / "r", show_progress=False)
        # a downstream stage does not read an upstream stage that is being written
        with pytest.raises(StageLockedError, match="'toy' .* is being written right now"):
            (tmp_path / "r" / "toy" / "_manifest.json").write_text(json.dumps({"status": "complete", "shards": {}}))
            run_stage(COPY, tmp_path / "r", show_progress=False)


def test_downstream_refuses_shards_mixed_in_by_another_writer(tmp_path):
    run_stage(TOY, tmp_path / "a", {"rows_per_shard": 5}, show_progress=False)
    run_stage(TOY, tmp_path / "b", {"rows_per_shard": 6}, show_progress=False)
    assert run_stage(COPY, tmp_path / "a", show_progress=False)["status"] == "complete"
    # the other writer's shard lands under run a's manifest (what two concurrent writers used to leave)
    mixed = tmp_path / "a" / "toy" / "toy-00001-of-00004.parquet"
    shutil.copyfile(tmp_path / "b" / "toy" / mixed.name, mixed)
    with pytest.raises(UpstreamMismatchError, match=f"{mixed}: content differs from what the 'toy' manifest records"):
        run_stage(COPY, tmp_path / "a", show_progress=False)
    assert main([COPY, "--runs-root", str(tmp_path), "--run", "a", "--no-progress"]) == 2


def test_downstream_refuses_shards_recorded_under_another_config(tmp_path):
    run_stage(TOY, tmp_path / "a", show_progress=False)
    path = manifest_path(tmp_path / "a" / "toy")
    manifest = json.loads(path.read_text())
    manifest["config_hash"] = "0" * 16  # the manifest names a config its shards were not made with
    path.write_text(json.dumps(manifest))
    with pytest.raises(UpstreamMismatchError, match="was not produced with the config the manifest names"):
        run_stage(COPY, tmp_path / "a", show_progress=False)
