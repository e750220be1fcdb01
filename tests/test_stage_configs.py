"""Every registered stage loads, documents its options, and its YAML defaults equal its dataclass defaults."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import pytest
import yaml

from fte_pipeline.runner.config import build_config, stage_defaults_file
from fte_pipeline.runner.registry import STAGES, load_stage


@pytest.mark.parametrize("name", list(STAGES))
def test_stage_yaml_matches_dataclass_defaults(name):
    stage_cls = load_stage(name)
    assert stage_cls.name == name
    path = stage_defaults_file(name)
    assert path.exists(), f"missing {path}"
    from_yaml = yaml.safe_load(path.read_text()) or {}
    fields = {f.name: f for f in dataclasses.fields(stage_cls.config_cls)}
    assert set(from_yaml) == set(fields), f"{path}: keys differ from {stage_cls.config_cls.__name__}"
    defaults = stage_cls.config_cls()
    loaded = build_config(stage_cls.config_cls, name)
    assert dataclasses.asdict(loaded) == dataclasses.asdict(defaults), f"{path} disagrees with the dataclass defaults"
    undocumented = [n for n, f in fields.items() if not f.metadata.get("help")]
    assert not undocumented, f"{name}: options without help text: {undocumented}"


@pytest.mark.parametrize("name", list(STAGES))
def test_stage_help_lists_every_option(name):
    out = subprocess.run([sys.executable, "-m", "fte_pipeline.cli", name, "--help"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    for f in dataclasses.fields(load_stage(name).config_cls):
        assert "--" + f.name.replace("_", "-") in out.stdout
    assert "--force" in out.stdout and "--executor" in out.stdout


def test_main_help_and_unknown_command():
    ok = subprocess.run([sys.executable, "-m", "fte_pipeline.cli", "--help"], capture_output=True, text=True)
    assert ok.returncode == 0 and all(name in ok.stdout for name in STAGES)
    bad = subprocess.run([sys.executable, "-m", "fte_pipeline.cli", "nope"], capture_output=True, text=True)
    assert bad.returncode == 2 and "unknown command 'nope'" in bad.stderr
