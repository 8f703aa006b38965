"""Test configuration: offline astropy, no writes outside tmp folders."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")

from astropy.utils import iers

iers.conf.auto_download = False
iers.conf.auto_max_age = None

import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="session")
def _parsed_iers_in_tmp(tmp_path_factory):
    """The parsed Earth-orientation table (apparent.parsed_iers_table) of the suite and of
    the commands it runs goes to a tmp folder, not astropy's cache folder."""
    from zenith_astrometry.apparent import IERS_CACHE_ENV

    old = os.environ.get(IERS_CACHE_ENV)
    os.environ[IERS_CACHE_ENV] = str(tmp_path_factory.mktemp("iers"))
    yield
    if old is None:
        os.environ.pop(IERS_CACHE_ENV, None)
    else:
        os.environ[IERS_CACHE_ENV] = old


def _real_data_dir():
    """The real camera frames: $ZENITH_REAL_DATA, <repo>/../shared/data/real, /work/shared."""
    here = os.path.dirname(os.path.abspath(__file__))
    for cand in (os.environ.get("ZENITH_REAL_DATA"),
                 os.path.join(here, "..", "..", "shared", "data", "real"),
                 "/work/shared/data/real"):
        if cand and os.path.isdir(cand):
            return os.path.abspath(cand)
    return None


SHARED_REAL = _real_data_dir()


@pytest.fixture
def real_data():
    """Folder of the real frames; skips the test with a reason where it is absent."""
    if SHARED_REAL is None:
        pytest.skip("real frames (../shared/data/real) are not available on this machine")
    return SHARED_REAL
