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


def bumped_finals(path, dut=0.1, mjd=(60300, 60450)):
    """A copy of the bundled finals2000A.all with UT1−UTC raised by ``dut`` seconds (Bulletin A
    and B columns) for the MJDs in ``mjd``: a user's IERS file for the ``--eop`` tests."""
    import astropy_iers_data

    with open(astropy_iers_data.IERS_A_FILE) as fh:
        lines = fh.read().splitlines()

    def bump(ln):
        if not (mjd[0] <= float(ln[7:15]) <= mjd[1]):
            return ln
        ln = ln[:58] + f"{float(ln[58:68]) + dut:10.7f}" + ln[68:]          # Bulletin A
        if ln[154:165].strip():
            ln = ln[:154] + f"{float(ln[154:165]) + dut:11.7f}" + ln[165:]  # Bulletin B
        return ln

    path.write_text("\n".join(bump(ln) for ln in lines) + "\n")
    return path
