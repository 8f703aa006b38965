"""Small helpers shared by the tests (``from helpers import need_catalogue``)."""

import pytest


def need_catalogue():
    """Skip the calling test (with the reason) where the catalogue store is not built."""
    from zenith_astrometry import catalog
    from zenith_astrometry.exceptions import CatalogError

    try:
        catalog.open_store()
    except CatalogError as exc:
        pytest.skip(f"the catalogue store is not built here ({exc})")
