"""Test-wide settings."""

import os

import pytest


@pytest.fixture(autouse=True, scope="session")
def _own_cache_dir(tmp_path_factory):
    """Stored references go to a folder of this test run, never the user's ~/.cache: a test
    must neither reuse a reference from another run nor leave one behind."""
    old = os.environ.get("FUNNELS_CACHE_DIR")
    os.environ["FUNNELS_CACHE_DIR"] = str(tmp_path_factory.mktemp("funnels_cache"))
    yield
    if old is None:
        os.environ.pop("FUNNELS_CACHE_DIR", None)
    else:
        os.environ["FUNNELS_CACHE_DIR"] = old
