"""The paper's error analysis: physical properties of each factor's displacement field."""

import json

import numpy as np
import pytest

from zenith_astrometry import error_analysis as ea
from zenith_astrometry.camera import ARCSEC, CameraModel, FrameState

PAPER = ea.paper_model()
ODD = CameraModel(lon_deg=-70.7, lat_deg=-33.9, parity=-1, sense=-1, theta0_deg=37.0,
                  xc=2040.3, yc=2055.1, focal_mm=600.0, pixel_um=9.0)
MODELS = [PAPER, ODD]
FRAMES = [FrameState(rotation_deg=0.0), FrameState(rotation_deg=135.0),
          FrameState(rotation_deg=270.0, dbeta_arcsec=15.0)]


def _stars(model, frame, n=300, seed=11):
    """Stars on the sensor of ``frame``: a synthetic field clipped to the sensor."""
    field = ea.synthetic_field(model, n=n, seed=seed)
    idx, x, y = ea.stars_on_sensor(model, field, frame)
    return field.lon[idx], field.lat[idx], x, y


def _rho_max(model):
    return np.hypot(model.width, model.height) / 2.0 / model.focal_px


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("frame", FRAMES)
def test_focal_error_is_radial_r_df_over_f(model, frame):
    lon, lat, x, y = _stars(model, frame)
    df = 1.0
    dx1, dy1, dx, dy = ea.displacement(model, lon, lat, frame, ea.Factors(dfocal_mm=df))
    rx, ry = x - model.xc, y - model.yc
    k = df / model.focal_mm
    # Radial about the pivot and |d| = r·Δf/f: exact (x − x_c is linear in F) and first order.
    for ux, uy in ((dx, dy), (dx1, dy1)):
        np.testing.assert_allclose(ux, rx * k, atol=1e-9)
        np.testing.assert_allclose(uy, ry * k, atol=1e-9)
        assert np.max(np.abs(rx * uy - ry * ux)) < 1e-6      # no tangential part
    np.testing.assert_allclose(np.hypot(dx, dy), np.hypot(rx, ry) * k, atol=1e-9)


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("frame", FRAMES)
def test_turntable_error_is_tangential_r_dbeta(model, frame):
    lon, lat, x, y = _stars(model, frame)
    db = 120.0 * ARCSEC
    dx1, dy1, dx, dy = ea.displacement(model, lon, lat, frame, ea.Factors(dbeta_arcsec=120.0))
    rx, ry = x - model.xc, y - model.yc
    r = np.hypot(rx, ry)
    # First order: tangential, d = Δβ·(−(y − y_c), x − x_c), |d| = r·Δβ (whatever the parity).
    np.testing.assert_allclose(dx1, -ry * db, atol=1e-9)
    np.testing.assert_allclose(dy1, rx * db, atol=1e-9)
    assert np.max(np.abs(rx * dx1 + ry * dy1)) < 1e-6
    np.testing.assert_allclose(np.hypot(dx1, dy1), r * db, atol=1e-9)
    # Exact: a rotation by Δβ about the pivot, |d| = 2 r sin(Δβ / 2).
    np.testing.assert_allclose(dx, (np.cos(db) - 1) * rx - np.sin(db) * ry, atol=1e-8)
    np.testing.assert_allclose(dy, np.sin(db) * rx + (np.cos(db) - 1) * ry, atol=1e-8)
    rem = np.hypot(dx - dx1, dy - dy1)
    assert np.all(rem <= r * db**2 / 2 * (1 + 1e-6) + 1e-9)
    assert np.max(rem) > 0.5 * np.max(r) * db**2 / 2          # the remainder is really there


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("frame", FRAMES)
@pytest.mark.parametrize("factors", [ea.Factors(dlon_arcsec=60.0, dlat_arcsec=60.0),
                                     ea.Factors(dlon_arcsec=30.0, dlat_arcsec=-45.0),
                                     ea.Factors(dlat_arcsec=60.0)])
def test_tilt_is_a_near_uniform_shift(model, frame, factors):
    lon, lat, x, y = _stars(model, frame)
    _, _, dx, dy = ea.displacement(model, lon, lat, frame, factors)
    # The shift of the pivot (the zenith star) ...
    _, _, d0x, d0y = ea.displacement(model, model.lon_deg, model.lat_deg, frame, factors)
    phi = np.radians(model.lat_deg)
    dlon, dlat = factors.dlon_arcsec * ARCSEC, factors.dlat_arcsec * ARCSEC
    shift = model.focal_px * np.hypot(dlon * np.cos(phi), dlat)
    assert abs(np.hypot(d0x, d0y) - shift) < 1e-3 * shift
    # ... and the spread about it, measured against the computed first-order bound.
    spread = np.hypot(dx - d0x, dy - d0y)
    rho = np.hypot(x - model.xc, y - model.yc) / model.focal_px
    bound = ea.shift_spread_bound(model, factors, np.max(rho))
    q = np.hypot(*ea.second_order(model, lon, lat, frame, factors))
    assert np.max(spread) <= bound + 2 * np.max(q) + 1e-9
    assert np.max(spread) < 0.03 * shift                       # near-uniform: ≤ 3 % of it
    # What is not uniform is, to first order, a rotation by ΔΛ·sin Φ about the pivot.
    rx, ry = x - model.xc, y - model.yc
    rot = np.sum(rx * (dy - d0y) - ry * (dx - d0x)) / np.sum(rx**2 + ry**2)
    assert abs(abs(rot) - abs(dlon * np.sin(phi))) < 0.01 * shift / model.focal_px


@pytest.mark.parametrize("model", MODELS)
def test_principal_point_is_a_uniform_shift(model):
    frame = FRAMES[1]
    lon, lat, _, _ = _stars(model, frame)
    dx1, dy1, dx, dy = ea.displacement(model, lon, lat, frame, ea.Factors(dxc_px=5.0,
                                                                          dyc_px=3.0))
    for ux, uy in ((dx, dy), (dx1, dy1)):
        assert np.max(np.abs(ux - 5.0)) < 1e-9 and np.max(np.abs(uy - 3.0)) < 1e-9


@pytest.mark.parametrize("model", MODELS)
def test_physical_optical_axis_offset_is_second_order(model):
    frame = FRAMES[2]
    factors = ea.Factors(axis_x_arcsec=60.0, axis_y_arcsec=-40.0)
    lon, lat, x, y = _stars(model, frame)
    _, _, dx, dy = ea.displacement(model, lon, lat, frame, factors)
    _, _, d0x, d0y = ea.displacement(model, model.lon_deg, model.lat_deg, frame, factors)
    assert abs(d0x) < 1e-9 and abs(d0y) < 1e-9                # the pivot stays put
    rho = np.hypot(x - model.xc, y - model.yc) / model.focal_px
    eps = np.hypot(60.0, 40.0) * ARCSEC
    d = np.hypot(dx, dy)
    q = np.hypot(*ea.second_order(model, lon, lat, frame, factors))   # O(ε²) terms
    # |d| ≤ F·ε·ρ² star by star (the design note's ε·r²), and it reaches most of it.
    assert np.all(d <= model.focal_px * eps * rho**2 * (1 + 1e-3) + q + 1e-9)
    assert np.max(d) > 0.5 * model.focal_px * eps * np.max(rho) ** 2


@pytest.mark.parametrize("model", MODELS)
def test_exact_and_first_order_agree_within_second_order(model):
    """For every paper case: exact − first order = ½ΔpᵀHΔp up to third-order terms."""
    frame = FRAMES[1]
    lon, lat, _, _ = _stars(model, frame)
    for case in ea.paper_cases():
        dx1, dy1, dx, dy = ea.displacement(model, lon, lat, frame, case.factors)
        qx, qy = ea.second_order(model, lon, lat, frame, case.factors)
        rem = np.hypot(dx - dx1, dy - dy1)
        qmax = np.max(np.hypot(qx, qy))
        assert np.max(rem) <= 1.01 * qmax + 1e-8, case.name
        assert np.max(np.hypot(dx - dx1 - qx, dy - dy1 - qy)) <= 0.01 * qmax + 1e-8, case.name


@pytest.mark.parametrize("model", MODELS)
def test_composite_is_the_sum_of_its_factors(model):
    frame = FRAMES[0]
    lon, lat, _, _ = _stars(model, frame)
    cases = {c.name: c for c in ea.paper_cases()}
    for comp in ("composite_small", "composite_large"):
        c = cases[comp]
        cx1, cy1, cx, cy = ea.displacement(model, lon, lat, frame, c.factors)
        sx = np.zeros_like(cx)
        sy = np.zeros_like(cy)
        s1x = np.zeros_like(cx)
        s1y = np.zeros_like(cy)
        rem_parts = 0.0
        q_parts_x = np.zeros_like(cx)
        q_parts_y = np.zeros_like(cy)
        for name in c.parts:
            px1, py1, px, py = ea.displacement(model, lon, lat, frame, cases[name].factors)
            sx, sy, s1x, s1y = sx + px, sy + py, s1x + px1, s1y + py1
            rem_parts += np.max(np.hypot(px - px1, py - py1))
            qx, qy = ea.second_order(model, lon, lat, frame, cases[name].factors)
            q_parts_x, q_parts_y = q_parts_x + qx, q_parts_y + qy
        np.testing.assert_allclose(cx1, s1x, atol=1e-9)          # first order adds exactly
        np.testing.assert_allclose(cy1, s1y, atol=1e-9)
        diff = np.hypot(cx - sx, cy - sy)
        rem_comp = np.max(np.hypot(cx - cx1, cy - cy1))
        # The exact composite is the sum of the exact factors within the measured remainders
        assert np.max(diff) <= rem_comp + rem_parts
        # ... and that difference is the cross terms of the (independent) Hessian estimate.
        qcx, qcy = ea.second_order(model, lon, lat, frame, c.factors)
        cross_x, cross_y = qcx - q_parts_x, qcy - q_parts_y
        tol = 0.02 * np.max(np.hypot(cross_x, cross_y)) + 1e-7
        assert np.max(np.hypot(cx - sx - cross_x, cy - sy - cross_y)) <= tol
        assert np.max(diff) > 1e-4                              # cross terms are real


def test_paper_scenario_against_the_bounds_of_its_geometry():
    model = ea.paper_model()
    field = ea.synthetic_field(model)
    counts = [len(ea.stars_on_sensor(model, field, FrameState(rotation_deg=b))[0])
              for b in ea.PAPER_POSITIONS_DEG]
    assert 150 <= np.mean(counts) <= 190                       # the paper camera's ~170
    cases = [c for c in ea.paper_cases() if c.name in ("focal_1mm", "turntable_2arcmin")]
    res = {r.case.name: r.stats() for r in ea.analyse(model, field, cases)}
    b = ea.per_axis_bounds(model, ea.Factors(dfocal_mm=1.0, dbeta_arcsec=120.0))
    assert abs(b["focal_per_axis_px"] - 3.413) < 1e-3
    assert abs(b["turntable_per_axis_px"] - 1.191) < 1e-3
    for name, key in (("focal_1mm", "focal_per_axis_px"),
                      ("turntable_2arcmin", "turntable_per_axis_px")):
        for ax in ("max_abs_dx", "max_abs_dy"):
            assert 0.97 * b[key] < res[name][ax] <= b[key] * (1 + 1e-6)


def test_cli_json_and_plots(tmp_path, capsys):
    from zenith_astrometry.cli import main

    out = tmp_path / "plots"
    rc = main(["errors", "--scenario", "paper", "--stars", "synthetic", "--n-synthetic", "40",
               "--out", str(out), "--json", "--cases",
               "turntable_2arcmin,tilt_1arcmin,principal_point_5_3px"])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    names = [c["name"] for c in doc["cases"]]
    assert names == ["turntable_2arcmin", "tilt_1arcmin", "principal_point_5_3px"]
    assert doc["star_field"]["source"] == "synthetic"
    for c in doc["cases"]:
        assert {"name", "parameters", "stars", "max_abs_dx", "max_abs_dy", "fluct_dx",
                "fluct_dy"} <= set(c)
        st = c["stars"]
        assert st and {"id", "position", "x", "y", "dx", "dy", "dx_exact", "dy_exact"} <= set(
            st[0])
        dx = np.array([s["dx"] for s in st])
        assert abs(c["max_abs_dx"] - np.max(np.abs(dx))) < 1e-12
        assert abs(c["fluct_dx"] - np.max(np.abs(dx - dx.mean()))) < 1e-12
        assert all(isinstance(s["id"], str) for s in st)
        assert {s["position"] for s in st} <= set(range(8))
    for path in doc["plots"]:
        with open(path, "rb") as fh:
            assert fh.read(8) == b"\x89PNG\r\n\x1a\n"
    assert len(doc["plots"]) == len(doc["cases"])
    assert json.loads((out / "errors.json").read_text())["cases"][0]["name"] == names[0]


def test_cli_text_tables(capsys):
    from zenith_astrometry.cli import main

    assert main(["errors", "--stars", "synthetic", "--n-synthetic", "30", "--rows", "2"]) == 0
    text = capsys.readouterr().out
    assert "largest |dx|, |dy|" in text and "largest fluctuation about the mean" in text
    assert "== focal_1mm" in text


def test_cli_bad_input(capsys):
    from zenith_astrometry.cli import main

    with pytest.raises(SystemExit) as exc:  # refused by the option's type (argparse)
        main(["errors", "--stars", "synthetic", "--rows", "-1"])
    assert exc.value.code == 2
    assert "error:" in capsys.readouterr().err
    assert main(["errors", "--stars", "synthetic", "--cases", "focal_2mm"]) == 2
    err = capsys.readouterr().err
    assert "focal_2mm" in err and "focal_1mm" in err and len(err.strip().splitlines()) == 1


def test_catalog_field_with_a_given_star_table():
    """Real-catalogue path: apparent places of a star table around the zenith (offline)."""
    from astropy import units as u
    from astropy.coordinates import AltAz, EarthLocation, SkyCoord
    from astropy.table import Table
    from astropy.time import Time

    model = ea.paper_model()
    t = Time("2017-07-15T15:00:00", scale="utc")
    site = EarthLocation.from_geodetic(108 * u.deg, 33 * u.deg, 0 * u.m)
    zen = SkyCoord(alt=90 * u.deg, az=0 * u.deg,
                   frame=AltAz(obstime=t, location=site, pressure=0 * u.hPa)).icrs
    rng = np.random.default_rng(5)
    n = 200
    stars = Table({"id": [str(1000 + i) for i in range(n)],
                   "ra": zen.ra.deg + rng.uniform(-2.5, 2.5, n) / np.cos(zen.dec.rad),
                   "dec": zen.dec.deg + rng.uniform(-2.5, 2.5, n),
                   "pmra": np.zeros(n), "pmdec": np.zeros(n), "parallax": np.zeros(n),
                   "rv": np.zeros(n), "mag": rng.uniform(5, 10, n)},
                  meta={"epoch": 2016.0, "source": "test", "release": "test"})
    field = ea.catalog_field(model, time=t, stars=stars)
    assert field.source == "catalog" and field.ids[0] == "1000"
    # The apparent places of the stars lie around the station's zenith (within the field).
    x, y = model.project(field.lon, field.lat)
    assert np.sum((np.abs(x - model.xc) < 2048) & (np.abs(y - model.yc) < 2048)) > 50
    res = ea.analyse(model, field, [c for c in ea.paper_cases() if c.name == "focal_1mm"])
    st = res[0].stats()
    assert st["max_abs_dx"] <= 3.4134 and st["n_stars"] > 8 * 50


def test_analyse_spread_of_tilt_type_cases_within_bound():
    model = ea.paper_model()
    field = ea.synthetic_field(model, n=120, seed=4)
    cases = [c for c in ea.paper_cases()
             if c.name.startswith(("tilt", "optical_axis", "principal"))]
    for r in ea.analyse(model, field, cases):
        st = r.stats()
        assert st["spread_bound_px"] is not None
        assert st["spread_about_pivot_px"] <= st["spread_bound_px"], r.case.name
        if r.case.name.startswith("tilt"):
            # near-uniform: the spread is a small fraction of the per-frame shift
            shift = np.max(np.hypot(r.d0x, r.d0y))
            assert st["spread_about_pivot_px"] < 0.03 * shift


def test_catalog_field_from_the_store_against_astropy_altaz():
    """The default store's stars at the paper's instant: ≈ 170 per position, and each star's
    distance from the pivot is F·tan z with z from astropy's AltAz (an independent route)."""
    from astropy import units as u
    from astropy.coordinates import AltAz, EarthLocation, SkyCoord
    from astropy.time import Time

    from zenith_astrometry import catalog
    from zenith_astrometry.exceptions import CatalogError

    model = ea.paper_model()
    try:
        field = ea.catalog_field(model)
        stars = catalog.cone(0.0, 90.0, 1.0)  # the store is readable
    except CatalogError as exc:
        pytest.skip(f"no catalogue store: {exc}")
    del stars
    counts = [len(ea.stars_on_sensor(model, field, FrameState(rotation_deg=b))[0])
              for b in ea.PAPER_POSITIONS_DEG]
    assert min(counts) > 20
    t = Time("2017-07-15T15:00:00", scale="utc")
    site = EarthLocation.from_geodetic(108 * u.deg, 33 * u.deg, 0 * u.m)
    idx, x, y = ea.stars_on_sensor(model, field, FrameState())
    full = catalog.cone(*_zenith_radec(t, site), 2.6)
    by_id = {str(i): k for k, i in enumerate(full["id"])}
    rows = [by_id[i] for i in field.ids[idx]]
    def col(name):
        return np.asarray(full[name], dtype=float)[rows]

    c = SkyCoord(col("ra") * u.deg, col("dec") * u.deg,
                 pm_ra_cosdec=col("pmra") * u.mas / u.yr, pm_dec=col("pmdec") * u.mas / u.yr,
                 distance=(1000.0 / np.maximum(col("parallax"), 1e-3)) * u.pc,
                 radial_velocity=col("rv") * u.km / u.s,
                 obstime=Time(2016.0, format="jyear", scale="tdb"))
    aa = c.apply_space_motion(new_obstime=t).transform_to(
        AltAz(obstime=t, location=site, pressure=0 * u.hPa))
    r_model = np.hypot(x - model.xc, y - model.yc)
    r_astropy = model.focal_px * np.tan(np.radians(90.0 - aa.alt.deg))
    # 0.01 px = 0.03″ (measured: 3·10⁻⁷ px), far below the displacements studied here.
    assert np.max(np.abs(r_model - r_astropy)) < 0.01


def _zenith_radec(t, site):
    from astropy import units as u
    from astropy.coordinates import AltAz, SkyCoord

    z = SkyCoord(alt=90 * u.deg, az=0 * u.deg,
                 frame=AltAz(obstime=t, location=site, pressure=0 * u.hPa)).icrs
    return float(z.ra.deg), float(z.dec.deg)
