"""Fixtures shared by the test files that fly the real autopilots (tests/autopilots.py)."""

from __future__ import annotations

import pytest

from tests import autopilots as aps


@pytest.fixture(scope="module")
def px4_dir(tmp_path_factory):
    """The real PX4 SITL, extracted once per test file; skips with the reason where absent."""
    found = aps.px4_sitl(tmp_path_factory.mktemp("px4sitl"))
    if isinstance(found, str):
        pytest.skip(found)
    return found
