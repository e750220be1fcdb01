"""Fixtures shared by several test modules."""

from __future__ import annotations

import pytest

from navsim_fixtures import NavsimFixture, build_navsim_fixture


@pytest.fixture(scope="session")
def navsim_fixture(tmp_path_factory) -> NavsimFixture:
    """The NAVSIM / OpenScene fixture tree built once from the bundled nuScenes scenes (tests/navsim_fixtures.py)."""
    return build_navsim_fixture(tmp_path_factory.mktemp("navsim"))
