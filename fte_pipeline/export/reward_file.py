"""The ``reward.py`` shipped in every export: verl and EasyR1 reward entry points bound to that export's stats.

The file is a thin, generated wrapper around :mod:`fte_pipeline.rl.reward_functions` (which needs
``fte_pipeline`` installed in the trainer's environment). It pins the ``stats.json`` beside it and its
fingerprint, so a reward run against this export de-normalizes answers exactly as they were normalized.
"""

from __future__ import annotations

REWARD_FILE = "reward.py"

_TEMPLATE = '''"""Reward functions for this FTE export (written by fte_pipeline's export stage; do not edit).

verl:   custom_reward_function.path=<this folder>/reward.py custom_reward_function.name=compute_score
EasyR1: worker.reward.reward_function=<this folder>/reward.py:compute_score_easyr1

Answers are de-normalized with the stats.json beside this file (fingerprint below; FTE_STATS_PATH or a
stats_path keyword overrides it, and a file with another fingerprint is refused) and scored by scene token,
in-process from scene shards (FTE_SCENES / scenes=...) or by a scoring server (FTE_SCORER_URL / scorer_url=...,
default http://127.0.0.1:8901, e.g. `fte serve-scorer --run <run>`). Needs fte_pipeline installed.
"""

from pathlib import Path

from fte_pipeline.rl import reward_functions as _fte

STATS_PATH = Path(__file__).resolve().with_name("stats.json")
STATS_FINGERPRINT = "{fingerprint}"
REWARD_NAME = "fte_navsim_sdr"
REWARD_TYPE = "batch"


def compute_score(data_source, solution_str, ground_truth, extra_info=None, **kwargs):
    """verl: {{"score": SDR, "pdms": released raw PDMS, "parsed": 1.0 / 0.0}} for one response."""
    kwargs.setdefault("default_stats_path", STATS_PATH)
    kwargs.setdefault("expected_fingerprint", STATS_FINGERPRINT)
    return _fte.verl_compute_score(data_source, solution_str, ground_truth, extra_info, **kwargs)


def compute_score_easyr1(reward_inputs, **kwargs):
    """EasyR1 (REWARD_TYPE batch): one {{"overall", "format", "accuracy", "pdms"}} per reward input."""
    kwargs.setdefault("default_stats_path", STATS_PATH)
    kwargs.setdefault("expected_fingerprint", STATS_FINGERPRINT)
    return _fte.easyr1_compute_score(reward_inputs, **kwargs)
'''


def reward_module_source(fingerprint: str) -> str:
    """The text of ``reward.py`` for an export normalized with statistics of ``fingerprint``."""
    return _TEMPLATE.format(fingerprint=fingerprint)
