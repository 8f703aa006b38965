"""Test configuration: offline astropy, no writes outside tmp folders."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")

from astropy.utils import iers  # noqa: E402

iers.conf.auto_download = False
iers.conf.auto_max_age = None

SHARED_REAL = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "real")
