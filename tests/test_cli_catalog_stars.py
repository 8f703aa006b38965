"""The `catalog` and `stars` commands on a small store built in tmp_path."""

import json

import astropy.units as u
import numpy as np
import pytest
from astropy.coordinates import ITRS, EarthLocation, SkyCoord
from astropy.time import Time

from zenith_astrometry import apparent, cli
from zenith_astrometry.catalog import store as st

TIME = "2026-03-01T03:00:00"
SITE = (-33.9, -70.7, 2500.0)


@pytest.fixture
def zenith_store(tmp_path):
    loc = EarthLocation.from_geodetic(SITE[1] * u.deg, SITE[0] * u.deg, SITE[2] * u.m)
    ra0, dec0 = apparent.zenith_icrs(loc, Time(TIME, scale="utc"))
    rng = np.random.default_rng(11)
    n = 400
    rows = np.zeros(n, dtype=st.STORE_DTYPE)
    rows["source_id"] = 5627158403382471424 + np.arange(n)  # > 2**53
    r = 2.0 * np.sqrt(rng.uniform(0, 1, n))
    pa = rng.uniform(0, 2 * np.pi, n)
    rows["dec"] = dec0 + r * np.cos(pa)
    rows["ra"] = (ra0 + r * np.sin(pa) / np.cos(np.radians(rows["dec"]))) % 360
    rows["mag"] = rng.uniform(5, 10.5, n)
    rows["parallax"] = 2.0
    rows["gmag"] = rows["b_v"] = np.nan
    root = tmp_path / "store"
    with st.write_lock(root):
        st.write_store(root, rows, {"source": "test", "release": "Gaia DR3", "epoch": 2016.0,
                                    "mag_limit": 10.5, "mag_band": "V"}, [{"kind": "test"}])
    return root, rows, loc


def run_json(capsys, argv):
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    return json.loads(out)


def test_stars_json_southern_western_site(capsys, zenith_store):
    root, rows, loc = zenith_store
    doc = run_json(capsys, ["stars", "--site=-33.9,-70.7,2500", "--time", TIME,
                            "--radius", "1.0", "--json", "--store", str(root)])
    assert set(doc["stars"][0]) == {"id", "ra_deg", "dec_deg", "mag", "lon_deg", "lat_deg"}
    assert all(isinstance(s["id"], str) for s in doc["stars"])
    assert doc["site"]["lat_deg"] == pytest.approx(-33.9)
    assert doc["site"]["lon_deg"] == pytest.approx(-70.7)
    lon = np.array([s["lon_deg"] for s in doc["stars"]])
    assert np.all((lon > -180) & (lon <= 180)) and np.all(lon < -69)
    # independent selection: astropy topocentric ITRS, angle from the ellipsoid normal
    t = Time(TIME, scale="utc")
    c = SkyCoord(rows["ra"] * u.deg, rows["dec"] * u.deg, obstime=t)
    v = c.transform_to(ITRS(obstime=t, location=loc)).cartesian.xyz.value.T
    v /= np.linalg.norm(v, axis=1)[:, None]
    lam, phi = np.radians(-70.7), np.radians(-33.9)
    n = np.array([np.cos(phi) * np.cos(lam), np.cos(phi) * np.sin(lam), np.sin(phi)])
    zd = np.degrees(np.arccos(v @ n))
    # parallax 2 mas and zero motion: differences of < 1 mas, far from the radius edge
    expect = {str(s) for s, z in zip(rows["source_id"], zd) if z <= 1.0}
    assert {s["id"] for s in doc["stars"]} == expect
    assert doc["count"] == len(expect) > 30
    assert doc["catalog"]["release"] == "Gaia DR3" and doc["catalog"]["epoch"] == 2016.0
    assert "ITRS" in doc["frame"] and doc["iers"]["status"]


def test_stars_mag_limit_and_gast(capsys, zenith_store):
    root, *_ = zenith_store
    doc = run_json(capsys, ["stars", "--site=-33.9,-70.7,2500", "--time", TIME, "--radius",
                            "1.5", "--mag-limit", "8", "--frame", "gast", "--json",
                            "--store", str(root)])
    assert doc["stars"] and all(s["mag"] <= 8 for s in doc["stars"])
    assert "GAST" in doc["frame"]


def test_stars_bad_site(capsys, zenith_store):
    root, *_ = zenith_store
    assert cli.main(["stars", "--site=91,0,0", "--time", TIME, "--radius", "1",
                     "--store", str(root)]) == 2
    assert "latitude" in capsys.readouterr().err


def test_catalog_info_and_cone(capsys, zenith_store):
    root, rows, _ = zenith_store
    doc = run_json(capsys, ["catalog", "info", "--store", str(root), "--verify", "--json"])
    assert doc["counts"]["stars"] == len(rows) and doc["verified"] is True
    assert doc["path"] == str(root) and doc["location_reason"] == "--store option"
    ra, dec = float(np.median(rows["ra"])), float(np.median(rows["dec"]))
    doc = run_json(capsys, ["catalog", "cone", str(ra), str(dec), "0.5", "--store", str(root),
                            "--json"])
    assert doc["count"] == len(doc["stars"]) > 0
    assert all(isinstance(s["id"], str) for s in doc["stars"])
    assert cli.main(["catalog", "info", "--store", str(root)]) == 0
    assert "stars:" in capsys.readouterr().out


def test_catalog_missing_store_is_exit_2(capsys, tmp_path):
    assert cli.main(["catalog", "info", "--store", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err
    assert "no catalogue store" in err and "catalog build --default" in err


def test_catalog_build_gaia_replay(capsys, tmp_path):
    from pathlib import Path

    resp = Path(__file__).parent / "data" / "gaia_dr3_cone_response.vot"
    root = tmp_path / "s"
    doc = run_json(capsys, ["catalog", "build", "--gaia-cone", "150", "30", "0.25",
                            "--gmag-limit", "14", "--gaia-response", str(resp),
                            "--store", str(root), "--json"])
    assert doc["counts"]["stars"] == 37
    assert doc["provenance"][0]["kind"] == "gaia-dr3-tap"
    assert cli.main(["catalog", "build", "--default", "--gaia-response", str(resp),
                     "--store", str(root)]) == 2


def test_stars_plot(capsys, zenith_store, tmp_path):
    root, *_ = zenith_store
    png = tmp_path / "chart.png"
    doc = run_json(capsys, ["stars", "--site=-33.9,-70.7,2500", "--time", TIME, "--radius",
                            "1.0", "--plot", str(png), "--json", "--store", str(root)])
    assert doc["plot"] == str(png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(tmp_path.glob("*.tmp"))
