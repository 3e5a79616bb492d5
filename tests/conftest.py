"""Test-wide settings."""

import os

import pytest

if os.environ.get("PYTEST_XDIST_WORKER"):
    # Two test workers on two cores: one math thread each, or torch and OpenCV in both
    # oversubscribe the cores (a 9 s training test took 73 s beside a simulation, measured).
    # Set before any test module imports torch; spawned helper processes inherit it.
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, "1")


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
