"""The pre-parsed Earth-orientation table (apparent.parsed_iers_table): the table astropy
reads, column for column, and what every look-up gives; switched off by the variable."""

import os

import numpy as np
import pytest
from astropy.time import Time
from astropy.utils import iers

from zenith_astrometry import apparent


@pytest.fixture
def fresh(monkeypatch, tmp_path):
    """No IERS_Auto table read yet in this process; the cache in ``tmp_path``."""
    monkeypatch.setattr(iers.IERS_Auto, "iers_table", None)
    monkeypatch.setenv(apparent.IERS_CACHE_ENV, str(tmp_path))
    return tmp_path


def test_the_parsed_copy_is_the_table_astropy_reads(fresh):
    reference = iers.IERS_Auto.read()          # astropy's own reader, not the cache
    first = apparent.parsed_iers_table()        # parses and writes the copy
    files = os.listdir(fresh)
    assert len(files) == 1 and files[0].endswith(".npz")
    iers.IERS_Auto.iers_table = None
    copy = apparent.parsed_iers_table()         # from the copy
    assert copy is not first and isinstance(copy, iers.IERS_Auto)
    assert copy.colnames == reference.colnames and dict(copy.meta) == dict(reference.meta)
    for c in reference.colnames:
        a, b = reference[c], copy[c]
        assert getattr(a, "unit", None) == getattr(b, "unit", None), c
        assert a.dtype == b.dtype, c
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=c)
    t = Time(np.linspace(42000.0, 61500.0, 997), format="mjd", scale="utc")
    for name in ("ut1_utc", "pm_xy"):
        got = getattr(copy, name)(t, return_status=True)
        want = getattr(reference, name)(t, return_status=True)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_array_equal(np.asarray(g), np.asarray(w))
    # astropy's own look-ups take it: Time.ut1 through the default table
    assert iers.earth_orientation_table.get() is copy
    assert apparent.iers_version(copy) == apparent.iers_version(reference)


def test_a_damaged_copy_is_parsed_again(fresh):
    apparent.parsed_iers_table()
    (name,) = os.listdir(fresh)
    (fresh / name).write_bytes(b"not a table")
    iers.IERS_Auto.iers_table = None
    table = apparent.parsed_iers_table()
    assert len(table) > 1000
    assert (fresh / name).stat().st_size > 1000      # written again


def test_off_writes_nothing(monkeypatch, tmp_path):
    monkeypatch.setattr(iers.IERS_Auto, "iers_table", None)
    monkeypatch.setenv(apparent.IERS_CACHE_ENV, "off")
    monkeypatch.chdir(tmp_path)
    assert apparent._iers_cache_path() is None
    assert len(apparent.parsed_iers_table()) > 1000
    assert os.listdir(tmp_path) == []
