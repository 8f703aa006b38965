"""Apparent places: independent routes (erfa atco13, astropy frames) and each effect's size."""

import warnings

import astropy.units as u
import erfa
import numpy as np
import pytest
from astropy.coordinates import ITRS, Distance, EarthLocation, SkyCoord
from astropy.table import Table
from astropy.time import Time

from zenith_astrometry import apparent
from zenith_astrometry.exceptions import IERSRangeWarning, InputError

MAS = 1.0 / 3.6e6  # deg
AS2R = np.pi / 648000.0

SITE = EarthLocation.from_geodetic(13.4 * u.deg, 52.5 * u.deg, 50 * u.m)  # Berlin-like
SOUTH = EarthLocation.from_geodetic(-70.7 * u.deg, -33.9 * u.deg, 2500 * u.m)
T = Time("2025-03-10T21:30:00", scale="utc")  # within the final (Bulletin B) IERS data


def zenith_field(site, t, n=200, radius=2.0, seed=1):
    """Random stars (fixed seed) within ``radius`` of the site's zenith, Gaia-like motions."""
    ra0, dec0 = apparent.zenith_icrs(site, t)
    rng = np.random.default_rng(seed)
    r = radius * np.sqrt(rng.uniform(0, 1, n))
    pa = rng.uniform(0, 2 * np.pi, n)
    dec = dec0 + r * np.cos(pa)
    ra = ra0 + r * np.sin(pa) / np.cos(np.radians(dec))
    st = Table({
        "id": [str(4000000000000000000 + i) for i in range(n)],
        "ra": ra % 360, "dec": dec,
        "pmra": rng.normal(0, 50, n), "pmdec": rng.normal(0, 50, n),
        "parallax": rng.uniform(0.5, 50, n), "rv": rng.normal(0, 30, n),
        "mag": rng.uniform(6, 10, n),
    })
    st["pmra"][0], st["pmdec"][0], st["parallax"][0], st["rv"][0] = 1500.0, -2500.0, 300.0, 80
    st.meta["epoch"] = 2016.0
    return st


def sep_mas(lon1, lat1, lon2, lat2):
    from zenith_astrometry.catalog.store import angular_distance_deg

    return angular_distance_deg(lon1, lat1, lon2, lat2) / MAS


def enu_to_itrs(az, zd, site):
    """Local (azimuth from north through east, zenith distance) about the geodetic normal
    → ITRS unit vector."""
    g = site.to_geodetic("WGS84")
    lam, phi = g.lon.to_value(u.rad), g.lat.to_value(u.rad)
    up = np.array([np.cos(phi) * np.cos(lam), np.cos(phi) * np.sin(lam), np.sin(phi)])
    east = np.array([-np.sin(lam), np.cos(lam), 0.0])
    north = np.cross(up, east)
    s = np.sin(zd)
    return (np.outer(s * np.sin(az), east) + np.outer(s * np.cos(az), north)
            + np.outer(np.cos(zd), up))


def erfa_route(st, site, t, refraction=None):
    """Independent route: pmsafe to the epoch, then atco13 (ICRS → observed), observed
    az/zd turned into the ITRS through the site's geodetic east-north-up frame."""
    eop = apparent.earth_orientation(t)
    g = site.to_geodetic("WGS84")
    ep1 = Time(2016.0, format="jyear", scale="tcb").tdb  # Gaia's J2016.0 is TCB
    ep1a, ep1b = ep1.jd1, ep1.jd2
    tdb = t.tdb
    ra, dec = np.radians(st["ra"]), np.radians(st["dec"])
    ra2, dec2, _, _, px2, _ = erfa.pmsafe(
        ra, dec, np.asarray(st["pmra"]) * AS2R / 1000 / np.cos(dec),
        np.asarray(st["pmdec"]) * AS2R / 1000, np.asarray(st["parallax"]) / 1000,
        np.asarray(st["rv"]), ep1a, ep1b, tdb.jd1, tdb.jd2)
    r = refraction or {}
    aob, zob, *_ = erfa.atco13(
        ra2, dec2, 0.0, 0.0, px2, 0.0, t.utc.jd1, t.utc.jd2, eop["ut1_utc"],
        g.lon.to_value(u.rad), g.lat.to_value(u.rad), g.height.to_value(u.m),
        eop["xp"] * AS2R, eop["yp"] * AS2R, r.get("pressure", 0.0), r.get("temperature", 0.0),
        r.get("humidity", 0.0), r.get("wavelength", 0.55))
    v = enu_to_itrs(aob, zob, site)
    return (np.degrees(np.arctan2(v[:, 1], v[:, 0])), np.degrees(np.arcsin(v[:, 2])),
            np.degrees(ra2), np.degrees(dec2))


@pytest.mark.parametrize("site", [SITE, SOUTH], ids=["north-east", "south-west"])
def test_erfa_atco13_route_agrees(site):
    st = zenith_field(site, T)
    ap = apparent.apparent_places(st, site, T)
    lon, lat, ra2, dec2 = erfa_route(st, site, T)
    assert np.max(sep_mas(ap["lon"], ap["lat"], lon, lat)) < 1.0
    assert np.max(sep_mas(ap["ra"], ap["dec"], ra2, dec2)) < 0.01
    assert np.all((ap["lon"] > -180) & (ap["lon"] <= 180))
    assert np.max(ap["zd"]) < 2.2


@pytest.mark.parametrize("site", [SITE, SOUTH], ids=["north-east", "south-west"])
def test_astropy_frames_route_agrees(site):
    st = zenith_field(site, T)
    ap = apparent.apparent_places(st, site, T)
    c = SkyCoord(ra=np.asarray(st["ra"]) * u.deg, dec=np.asarray(st["dec"]) * u.deg,
                 pm_ra_cosdec=np.asarray(st["pmra"]) * u.mas / u.yr,
                 pm_dec=np.asarray(st["pmdec"]) * u.mas / u.yr,
                 distance=Distance(parallax=np.asarray(st["parallax"]) * u.mas),
                 radial_velocity=np.asarray(st["rv"]) * u.km / u.s,
                 obstime=Time(2016.0, format="jyear", scale="tcb"))
    c2 = c.apply_space_motion(new_obstime=T)
    itrs = c2.transform_to(ITRS(obstime=T, location=site))
    v = itrs.cartesian.xyz.value.T
    lon = np.degrees(np.arctan2(v[:, 1], v[:, 0]))
    lat = np.degrees(np.arctan2(v[:, 2], np.hypot(v[:, 0], v[:, 1])))
    assert np.max(sep_mas(ap["lon"], ap["lat"], lon, lat)) < 1.0
    assert np.max(sep_mas(ap["ra"], ap["dec"], c2.ra.deg, c2.dec.deg)) < 0.01


def _shift(st, site, **kw):
    a = apparent.apparent_places(st, site, T)
    b = apparent.apparent_places(st, site, T, **kw)
    dlon = ((b["lon"] - a["lon"] + 180) % 360 - 180) * 3600  # arcsec of L
    dlat = (b["lat"] - a["lat"]) * 3600
    return a, dlon, dlat


@pytest.mark.parametrize("site", [SITE, SOUTH], ids=["north-east", "south-west"])
def test_diurnal_aberration_size_and_sign(site):
    st = zenith_field(site, T, n=20, radius=0.5)
    a, dlon, dlat = _shift(st, site, effects={"diurnal_aberration": False})
    phi = site.to_geodetic().lat.to_value(u.rad)
    # on minus off: k = ω·ρ·cos φ'/c ≈ 0.320″·cos φ, toward the east point
    on_minus_off_east = -dlon * np.cos(np.radians(a["lat"]))
    assert np.allclose(on_minus_off_east, 0.3200 * np.cos(phi), rtol=0.01)
    assert np.allclose(-dlon, 0.320, rtol=0.02)  # in L near the zenith
    assert np.max(np.abs(dlat)) < 0.01


def test_ut1_utc_shift_moves_longitude():
    st = zenith_field(SITE, T, n=10, radius=0.5)
    base = apparent.earth_orientation(T)
    a = apparent.apparent_places(st, SITE, T)
    b = apparent.apparent_places(st, SITE, T, eop={"ut1_utc": base["ut1_utc"] + 0.1})
    dlon = ((b["lon"] - a["lon"] + 180) % 360 - 180) * 3600
    # the Earth turns 15.041″ per second of UT1: L = α − ERA decreases by 1.504″
    assert np.allclose(dlon, -0.1 * 15.04107, atol=0.002)
    assert np.max(np.abs(b["lat"] - a["lat"]) * 3600) < 0.001
    assert b.meta["iers"]["status"] == "given by the caller"


@pytest.mark.parametrize("site", [SITE, SOUTH], ids=["north-east", "south-west"])
def test_polar_motion_size_and_sign(site):
    st = zenith_field(site, T, n=10, radius=0.3)
    a, dlon, dlat = _shift(st, site, effects={"polar_motion": False})
    xp, yp = a.meta["iers"]["xp"], a.meta["iers"]["yp"]
    assert 0.05 < np.hypot(xp, yp) < 0.6
    g = site.to_geodetic()
    lam, phi = g.lon.to_value(u.rad), g.lat.to_value(u.rad)
    # ITRS minus TIRS of a direction near the zenith (first order in xp, yp; the CIP lies
    # at (xp, −yp) in the ITRS): ΔB = −(xp cos λ − yp sin λ), ΔL = −(xp sin λ + yp cos λ) tan φ
    exp_dlat = -(xp * np.cos(lam) - yp * np.sin(lam))
    exp_dlon = -(xp * np.sin(lam) + yp * np.cos(lam)) * np.tan(phi)
    assert np.allclose(-dlat, exp_dlat, atol=0.003)
    assert np.allclose(-dlon, exp_dlon, atol=0.01)
    assert np.max(np.hypot(dlat, dlon * np.cos(phi))) > 0.05  # tenths of an arcsecond


def test_annual_aberration_and_deflection_sizes():
    st = zenith_field(SITE, T, n=50)
    a, dlon, dlat = _shift(st, SITE, effects={"annual_aberration": False})
    tot = np.hypot(dlon * np.cos(np.radians(a["lat"])), dlat)
    # |Δ| = (v/c)·sin(angle to the apex), v/c ≈ 1e-4 → at most ≈ 20.5″
    astrom, _ = erfa.apci13(T.tdb.jd1, T.tdb.jd2)
    v = astrom["v"]
    vhat = v / np.linalg.norm(v)
    ra, dec = np.radians(a["ra"]), np.radians(a["dec"])
    p = np.stack([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)], 1)
    expect = np.linalg.norm(v) * np.sqrt(1 - (p @ vhat) ** 2) / AS2R
    assert np.allclose(tot, expect, rtol=0.002)
    assert np.all(tot < 20.6)
    # deflection: 4.07 mas·(1 + cos E)/sin E, E the elongation from the Sun
    a, dlon, dlat = _shift(st, SITE, effects={"deflection": False})
    tot = np.hypot(dlon * np.cos(np.radians(a["lat"])), dlat) * 1000
    e = -astrom["eh"]  # direction to the Sun
    cos_e = p @ e
    expect = 4.07 * (1 + cos_e) / np.sqrt(1 - cos_e**2)
    assert np.allclose(tot, expect, rtol=0.02)
    assert np.all(tot < 10)  # milliarcseconds at night


def test_space_motion_and_parallax_switches():
    st = zenith_field(SITE, T, n=10)
    a, dlon, dlat = _shift(st, SITE, effects={"space_motion": False})
    years = (T.tdb.jyear - 2016.0)
    # the fast star: |μ| ≈ 2.9″/yr over ~9.2 yr
    assert np.hypot(dlon[0] * np.cos(np.radians(a["lat"][0])), dlat[0]) == pytest.approx(
        np.hypot(1.5, 2.5) * years, rel=0.01)
    a, dlon, dlat = _shift(st, SITE, effects={"parallax": False})
    tot = np.hypot(dlon * np.cos(np.radians(a["lat"])), dlat)
    assert np.all(tot <= st["parallax"] / 1000 * 1.02)  # at most the parallax
    assert tot[0] > 0.05


def test_precession_nutation_is_arcminutes():
    st = zenith_field(SITE, T, n=5)
    a, dlon, dlat = _shift(st, SITE, effects={"precession_nutation": False})
    tot = np.hypot(dlon * np.cos(np.radians(a["lat"])), dlat) / 60
    assert np.all((tot > 5) & (tot < 20))  # ≈ 50″/yr × 25 yr ≈ 7′ since J2000


def test_refraction_matches_erfa_and_size():
    st = zenith_field(SITE, T, n=100)
    refr = {"pressure": 1000.0, "temperature": 5.0, "humidity": 0.6, "wavelength": 0.6}
    ap = apparent.apparent_places(st, SITE, T, refraction=refr)
    lon, lat, *_ = erfa_route(st, SITE, T, refraction=refr)
    assert np.max(sep_mas(ap["lon"], ap["lat"], lon, lat)) < 1.0
    ap0 = apparent.apparent_places(st, SITE, T)
    dz = (ap0["zd"] - ap["zd"]) * 3600
    refa = ap.meta["refraction"]["refa"] / AS2R
    assert np.allclose(dz, refa * np.tan(np.radians(ap0["zd"])), rtol=0.01, atol=0.001)
    i = np.argmax(ap0["zd"])
    assert 1.0 < dz[i] < 2.5  # ≈ 58″·tan z at z ≈ 2°
    assert "refracted" in ap.meta["frame"]


def test_gast_frame_differs_by_polar_motion_and_diurnal_aberration():
    st = zenith_field(SITE, T, n=30)
    g = apparent.apparent_places(st, SITE, T, frame="gast")
    i = apparent.apparent_places(st, SITE, T,
                                 effects={"polar_motion": False, "diurnal_aberration": False})
    assert np.max(sep_mas(g["lon"], g["lat"], i["lon"], i["lat"])) < 0.05
    full = apparent.apparent_places(st, SITE, T)
    d = sep_mas(g["lon"], g["lat"], full["lon"], full["lat"])
    # polar motion (0.34″ here) and diurnal aberration (0.19″) partly cancel at this instant
    assert np.all((d > 50) & (d < 1000))
    assert "GAST" in g.meta["frame"]


def test_roundtrip_icrs_earth_fixed():
    rng = np.random.default_rng(3)
    ra0, dec0 = apparent.zenith_icrs(SOUTH, T)
    ra = ra0 + rng.uniform(-3, 3, 50)
    dec = dec0 + rng.uniform(-3, 3, 50)
    lon, lat = apparent.icrs_to_earth_fixed(ra, dec, SOUTH, T)
    ra2, dec2 = apparent.earth_fixed_to_icrs(lon, lat, SOUTH, T)
    assert np.max(sep_mas(ra, dec, ra2, dec2)) < 0.1
    st = Table({"ra": ra, "dec": dec})
    st.meta["epoch"] = 2016.0
    ap = apparent.apparent_places(st, SOUTH, T)
    assert np.max(sep_mas(ap["lon"], ap["lat"], lon, lat)) < 0.01
    zl, zb = apparent.geodetic_zenith(SOUTH)
    assert zl == pytest.approx(-70.7) and zb == pytest.approx(-33.9)
    zlon, zlat = apparent.icrs_to_earth_fixed(ra0, dec0, SOUTH, T)
    assert sep_mas(zlon, zlat, zl, zb) < 0.1


def test_beyond_iers_tables_warns():
    st = zenith_field(SITE, T, n=3)
    t = Time("2028-06-01T00:00:00", scale="utc")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", erfa.ErfaWarning)  # "dubious year" of erfa's UTC
        with pytest.warns(IERSRangeWarning, match="beyond the IERS tables"):
            ap = apparent.apparent_places(st, SITE, t)
    assert ap.meta["iers"]["status"] == "beyond tables"
    assert ap.meta["warnings"] and "not extrapolated" in ap.meta["warnings"][0]
    assert "astropy-iers-data" in ap.meta["iers"]["package"]


def test_bad_input():
    st = zenith_field(SITE, T, n=3)
    with pytest.raises(InputError):
        apparent.apparent_places(st, SITE, T, effects={"nutation": False})
    with pytest.raises(InputError):
        apparent.apparent_places(st, SITE, T, frame="fk5")
    with pytest.raises(InputError):
        apparent.apparent_places(st, (1, 2, 3), T)
    with pytest.raises(InputError):
        apparent.apparent_places(st, SITE, Time(["2025-01-01", "2025-01-02"]))
    with pytest.raises(InputError, match="unknown refraction keys"):
        apparent.apparent_places(st, SITE, T, refraction={"pressure_hpa": 1000})
    with pytest.raises(InputError, match="humidity"):
        apparent.apparent_places(st, SITE, T, refraction={"humidity": 60})
    a = apparent.apparent_places(st, SITE, T, refraction=True)
    assert a.meta["refraction"]["pressure"] == 1013.25


def test_empty_star_list():
    st = zenith_field(SITE, T, n=3)[:0]
    for kw in ({}, {"frame": "gast"}, {"refraction": True}):
        ap = apparent.apparent_places(st, SITE, T, **kw)
        assert len(ap) == 0 and "lon" in ap.colnames


def test_ten_thousand_stars_vectorised():
    st = zenith_field(SITE, T, n=10000, radius=5.0)
    ap = apparent.apparent_places(st, SITE, T)
    assert len(ap) == 10000 and np.all(np.isfinite(ap["lon"]))


def test_iers_lookup_never_downloads(monkeypatch):
    """Even with astropy's auto_download switched on (the library default outside the
    tests), the Earth-orientation look-up stays offline."""
    from astropy.utils import data, iers

    def no_network(*args, **kwargs):
        raise AssertionError("tried to download an IERS table")

    monkeypatch.setattr(data, "download_file", no_network)
    monkeypatch.setattr(iers.conf, "auto_download", True)
    monkeypatch.setattr(iers.conf, "auto_max_age", 10.0)  # predictions older than that
    with pytest.warns(IERSRangeWarning):
        eop = apparent.earth_orientation(Time("2028-03-01T00:00:00", scale="utc"))
    assert eop["status"] == "beyond tables"
    assert eop["table"].endswith("(finals2000A.all)")
    # an instant covered by predictions made long before: usable, with a warning
    pred = Time(apparent.iers_version()["predictions_from"], scale="utc")
    with pytest.warns(IERSRangeWarning, match="predictions made"):
        eop = apparent.earth_orientation(pred + 200 * u.day)
    assert eop["status"] == "prediction (Bulletin A)"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert apparent.earth_orientation(pred + 3 * u.day)["warning"] is None
