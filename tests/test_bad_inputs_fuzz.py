"""A short property-based fuzz (hypothesis) of header parsing and star-table reading: any
value of any type in any keyword or cell gives either a checked result or one InputError,
never another exception (docs/reliability.md). Derandomised (the same examples on every run)
and without an example database, so that nothing is written outside tmp folders."""

import math
import shutil
import tempfile
import warnings

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis", reason="hypothesis (test extra) not installed")
from hypothesis.configuration import set_hypothesis_home_dir  # noqa: E402

# hypothesis keeps caches in ./.hypothesis: a temporary folder instead (removed below)
_HOME = tempfile.mkdtemp(prefix="zenith-hypothesis-")
set_hypothesis_home_dir(_HOME)


@pytest.fixture(scope="module", autouse=True)
def _remove_hypothesis_home():
    yield
    shutil.rmtree(_HOME, ignore_errors=True)


from astropy.io import fits  # noqa: E402
from astropy.table import Table  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from zenith_astrometry import validate  # noqa: E402
from zenith_astrometry.commands.fit_stars import read_star_table  # noqa: E402
from zenith_astrometry.exceptions import InputError, ZenithWarning  # noqa: E402
from zenith_astrometry.frames import read_frame  # noqa: E402

FUZZ = settings(max_examples=60, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])

KEYWORDS = ["DATE-OBS", "DATE-AVG", "MJD-OBS", "EXPTIME", "TIMESYS", "OBSGEO-B", "OBSGEO-L",
            "OBSGEO-H", "SITELAT", "SITELONG", "FOCALLEN", "XPIXSZ", "YPIXSZ", "ROTANGLE",
            "TILTX", "TILTY", "PRESSURE", "AMBTEMP", "RELHUM", "GAIN", "SATURATE",
            "OBSGEO-X", "OBSGEO-Y", "OBSGEO-Z"]

BASE = {"DATE-OBS": "2025-07-15T20:00:00", "EXPTIME": 1.0, "OBSGEO-B": 52.4,
        "OBSGEO-L": 9.7, "FOCALLEN": 1000.0, "XPIXSZ": 9.0, "TILTX": 1.0, "TILTY": 2.0}

header_values = st.one_of(
    st.floats(allow_nan=False, allow_infinity=False, width=64),
    st.integers(min_value=-10**15, max_value=10**15),
    st.booleans(),
    st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=126), max_size=24),
    st.sampled_from(["nan", "inf", "-1e400", "12:30:00", "-90:00:01", "2025-13-40T25:61:00",
                     "1e308", "", " ", "T", "1.5e-320"]),
)


def _fits_ok(v):
    """Whether astropy can write the value into a header card (else not a FITS input)."""
    try:
        fits.Card("X", v)
        return True
    except (ValueError, TypeError):
        return False


@FUZZ
@given(changes=st.dictionaries(st.sampled_from(KEYWORDS), header_values, min_size=1,
                               max_size=4))
def test_header_parsing_never_raises_anything_but_input_error(tmp_path, changes):
    changes = {k: v for k, v in changes.items() if _fits_ok(v)}
    hdr = fits.Header()
    for k, v in {**BASE, **changes}.items():
        hdr[k] = v
    path = tmp_path / "f.fits"
    fits.PrimaryHDU(np.ones((8, 8), np.int16), header=hdr).writeto(path, overwrite=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ZenithWarning)  # legal but unusual: allowed
        try:
            fd = read_frame(path)
        except InputError as exc:
            assert "\n" not in str(exc).strip()
            return
    # what was accepted is inside the physical ranges
    for name, value in (("exptime", fd.exptime), ("focal_mm", fd.focal_mm),
                        ("pressure_hpa", fd.pressure_hpa), ("temperature_c", fd.temperature_c),
                        ("tilt_x_arcsec", None), ("gain", fd.gain)):
        if value is not None:
            (lo, hi), _, _ = validate.HEADER_RANGES[name]
            assert math.isfinite(value) and lo <= value <= hi, (name, value)
    if fd.site is not None:
        lat = float(fd.site.lat.deg)
        assert -90 <= lat <= 90
    if fd.time is not None:
        assert 1960 <= fd.time.jyear <= 2100


cells = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.integers(min_value=-10**6, max_value=10**6),
    st.sampled_from(["", "abc", "1,5", "True", "nan", "--", "1e999", '"', "#"]),
)


@FUZZ
@given(rows=st.lists(st.lists(cells, min_size=4, max_size=4), min_size=1, max_size=6))
def test_csv_star_table_reading_never_raises_anything_but_input_error(tmp_path, rows):
    text = "x,y,lon,lat\n" + "".join(",".join(str(c) for c in r) + "\n" for r in rows)
    path = tmp_path / "s.csv"
    path.write_text(text)
    try:
        t = read_star_table(str(path))
    except InputError as exc:
        assert "\n" not in str(exc).strip()
        return
    for c in ("x", "y", "lon", "lat"):
        assert np.all(np.isfinite(np.asarray(t[c], dtype=float)))


UNITS = [None, "deg", "rad", "arcsec", "mas", "m", "s", "pix", "km/s", "hourangle"]


@FUZZ
@given(units=st.lists(st.sampled_from(UNITS), min_size=4, max_size=4),
       values=st.lists(st.floats(min_value=-10, max_value=10), min_size=8, max_size=8))
def test_star_table_units_converted_or_refused(units, values):
    t = Table({c: np.array(values[2 * i:2 * i + 2]) for i, c in enumerate("x y lon lat".split())})
    for c, u in zip(("x", "y", "lon", "lat"), units, strict=True):
        if u is not None:
            t[c].unit = u
    try:
        out = validate.star_table(t, "fuzz")
    except InputError:
        angle_ok = all(u in (None, "deg", "rad", "arcsec", "mas", "hourangle") for u in units[2:])
        pixel_ok = all(u in (None, "pix") for u in units[:2])
        dup = len({(a, b) for a, b in zip(t["x"], t["y"], strict=True)}) < 2
        assert dup or not (angle_ok and pixel_ok)
        return
    import astropy.units as u

    for c, unit in zip(("lon", "lat"), units[2:], strict=True):
        expect = np.asarray(t[c]) if unit is None else (np.asarray(t[c]) * u.Unit(unit)).to_value(
            u.deg)
        assert np.allclose(np.asarray(out[c]), expect, rtol=1e-12, atol=0)


SEX_HEAD = ("#   1 NUMBER                 Running object number\n"
            "#   2 X_IMAGE                Object position along x                    [pixel]\n"
            "#   3 Y_IMAGE                Object position along y                    [pixel]\n"
            "#   4 FLUX_AUTO              Flux within a Kron-like elliptical aperture [count]\n")


@FUZZ
@given(rows=st.lists(st.lists(cells, min_size=3, max_size=3), min_size=1, max_size=6))
def test_sextractor_source_list_reading_never_raises_anything_but_input_error(tmp_path, rows):
    """Other tools' source lists through interop: a detections table with finite 0-based
    positions, or one InputError line; never another exception."""
    from zenith_astrometry.interop import read_sources

    text = SEX_HEAD + "".join(f"{i + 1} " + " ".join(str(c) for c in r) + "\n"
                              for i, r in enumerate(rows))
    path = tmp_path / "s.cat"
    path.write_text(text)
    try:
        det = read_sources(str(path))
    except InputError as exc:
        assert "\n" not in str(exc).strip()
        return
    assert len(det) == len(rows)
    assert np.all(np.isfinite(det["x"])) and np.all(np.isfinite(det["y"]))


@FUZZ
@given(x=st.lists(cells, min_size=1, max_size=5), flags=st.lists(cells, min_size=5,
                                                                  max_size=5))
def test_in_memory_source_tables_never_raise_anything_but_input_error(x, flags):
    from zenith_astrometry.interop import detections_from_table

    n = len(x)
    t = Table({"x": np.array(x, dtype=object), "y": np.arange(n, dtype=float),
               "flux": np.ones(n), "flag": np.array(flags[:n], dtype=object)})
    try:
        det = detections_from_table(t, one_based=True)
    except InputError as exc:
        assert "\n" not in str(exc).strip()
        return
    assert np.all(np.isfinite(det["x"]))
