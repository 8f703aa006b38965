"""A user's IERS file (--eop FILE): apparent.use_eop_file / load_eop_file, offline.

The user's file is the bundled finals2000A.all with UT1−UTC raised by 0.1 s over a range
of dates: inside the context the Earth rotation angle is then 0.1 s later, so apparent
Earth-fixed longitudes are smaller by 0.1 s × 15.0411″/s (the ERA rate, 1.00273781 × 360°
per day), checked against erfa's ERA directly; outside it nothing changed.
"""

import erfa
import numpy as np
import pytest
from astropy import units as u
from astropy.coordinates import EarthLocation
from astropy.time import Time
from helpers import bumped_finals as _bumped_finals

from zenith_astrometry import apparent
from zenith_astrometry.exceptions import InputError

T = Time("2024-03-01T20:00:00", scale="utc")
SITE = EarthLocation.from_geodetic(108 * u.deg, 33 * u.deg, 400 * u.m)


def test_user_file_moves_ut1_and_longitudes(tmp_path):
    f = _bumped_finals(tmp_path / "finals2000A.all")
    e0 = apparent.earth_orientation(T)
    ra, dec = np.array([10.0, 200.0]), np.array([33.0, 30.0])
    l0, b0 = apparent.icrs_to_earth_fixed(ra, dec, SITE, T)
    with apparent.use_eop_file(f) as table:
        assert table is not None
        e1 = apparent.earth_orientation(T)
        l1, b1 = apparent.icrs_to_earth_fixed(ra, dec, SITE, T)
        ver = apparent.iers_version()
        # astropy's own UT1 follows too
        ut1_in = Time(T.isot, scale="utc").ut1.jd2
    assert e1["ut1_utc"] - e0["ut1_utc"] == pytest.approx(0.1, abs=1e-7)
    # polar motion untouched (to the µas differences of astropy's merged default table)
    assert e1["xp"] == pytest.approx(e0["xp"], abs=1e-4)
    assert e1["yp"] == pytest.approx(e0["yp"], abs=1e-4)
    # the ERA advances by era00(UT1 + 0.1 s) − era00(UT1): longitudes decrease by that
    utc = T.utc
    u0 = erfa.utcut1(utc.jd1, utc.jd2, e0["ut1_utc"])
    u1 = erfa.utcut1(utc.jd1, utc.jd2, e1["ut1_utc"])
    dera = np.degrees(erfa.era00(*u1) - erfa.era00(*u0)) * 3600
    assert dera == pytest.approx(0.1 * 15.0411, abs=1e-3)
    np.testing.assert_allclose((l1 - l0) * 3600, -dera, atol=1e-3)
    np.testing.assert_allclose((b1 - b0) * 3600, 0.0, atol=1e-3)
    assert "user file" in ver["package"] and str(f) in ver["package"]
    # restored on exit
    assert apparent.earth_orientation(T)["ut1_utc"] == pytest.approx(e0["ut1_utc"])
    ut1_out = Time(T.isot, scale="utc").ut1.jd2
    assert (ut1_in - ut1_out) * 86400 == pytest.approx(0.1, abs=1e-6)
    assert "user file" not in apparent.iers_version()["package"]


def test_none_changes_nothing_and_bad_files_are_input_errors(tmp_path):
    e0 = apparent.earth_orientation(T)
    with apparent.use_eop_file(None) as table:
        assert table is None
        assert apparent.earth_orientation(T)["ut1_utc"] == e0["ut1_utc"]
    with pytest.raises(InputError, match="no such"):
        apparent.use_eop_file(tmp_path / "missing.all")
    bad = tmp_path / "bad.all"
    bad.write_text("this is not an IERS table\n")
    with pytest.raises(InputError, match="finals2000A"):
        apparent.use_eop_file(bad)


def test_bulletin_b_file(tmp_path):
    """An EOP C04 (Bulletin B) file is read too (the bundled eopc04 copied by hand)."""
    import shutil

    import astropy_iers_data

    f = tmp_path / "eopc04.txt"
    shutil.copy(astropy_iers_data.IERS_B_FILE, f)
    with apparent.use_eop_file(f) as table:
        e = apparent.earth_orientation(Time("2020-06-01T00:00:00", scale="utc"))
    assert type(table).__name__ == "IERS_B"
    assert abs(e["ut1_utc"]) < 0.9 and e["status"].startswith("final")
