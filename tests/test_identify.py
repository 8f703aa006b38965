"""Identification: the stated ranges (rotation, parity, scale ±3 %, pointing off by a quarter
of the field, half the detections spurious), the three starts, TAN-SIP fits, real frames."""

import math

import numpy as np
import pytest
from astropy.table import Table
from astropy.wcs import WCS

from zenith_astrometry.exceptions import SolveError
from zenith_astrometry.identify import (
    fit_sky,
    gnomonic,
    identify_frame,
    inverse_gnomonic,
    wcs_summary,
)

SHAPE = (768, 1024)  # (h, w)


def sky_catalog(ra0, dec0, radius, n, rng):
    """Uniform stars on a spherical cap, magnitudes with a realistic (≈ 10^0.45 m) count law."""
    cosr = math.cos(math.radians(radius))
    z = rng.uniform(cosr, 1.0, n)
    phi = rng.uniform(0, 2 * math.pi, n)
    v = np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], 1)
    # rotate the cap from the pole to (ra0, dec0)
    a, d = math.radians(ra0), math.radians(dec0)
    ry = np.array([[math.sin(d), 0, math.cos(d)], [0, 1, 0], [-math.cos(d), 0, math.sin(d)]])
    rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    v = v @ (rz @ ry).T
    ra = np.degrees(np.arctan2(v[:, 1], v[:, 0])) % 360
    dec = np.degrees(np.arcsin(v[:, 2]))
    mag = 10.5 - np.log10(rng.uniform(0, 1, n) ** -1) / 0.45 * 0.9
    t = Table({"id": [f"S{i}" for i in range(n)], "ra": ra, "dec": dec,
               "pmra": np.zeros(n), "pmdec": np.zeros(n), "parallax": np.zeros(n),
               "rv": np.zeros(n), "mag": mag}, meta={"epoch": 2016.0})
    t.sort("mag")
    return t


def true_wcs(ra0, dec0, scale_arcsec, rot_deg, parity):
    w = WCS(naxis=2)
    w.wcs.ctype = ["RA---TAN", "DEC--TAN"]
    w.wcs.crval = [ra0, dec0]
    w.wcs.crpix = [(SHAPE[1] - 1) / 2 + 1, (SHAPE[0] - 1) / 2 + 1]
    s = scale_arcsec / 3600.0
    c, sn = math.cos(math.radians(rot_deg)), math.sin(math.radians(rot_deg))
    # pixel → (ξ east, η north): R(rot)·diag(−1, 1) for the sky as seen, parity flips y
    w.wcs.cd = s * np.array([[-c, sn * parity], [sn, c * parity]])
    w.wcs.set()
    w.pixel_shape = (SHAPE[1], SHAPE[0])
    return w


def synthetic_frame(rng, rot, parity, scale=20.0, n_real=60, spurious=0.5, noise=0.15):
    ra0, dec0 = rng.uniform(0, 360), rng.uniform(-70, 70)
    cat = sky_catalog(ra0, dec0, 9.0, 5000, rng)
    w = true_wcs(ra0, dec0, scale, rot, parity)
    x, y = w.wcs_world2pix(cat["ra"], cat["dec"], 0)
    on = (x > 2) & (x < SHAPE[1] - 3) & (y > 2) & (y < SHAPE[0] - 3)
    idx = np.flatnonzero(on)[:n_real]            # the brightest stars are detected
    n_sp = round(n_real * spurious / (1 - spurious))
    flux_real = 10 ** (-0.4 * (np.asarray(cat["mag"][idx]) - 12.0))
    # spurious detections anywhere, as bright as the real ones (hot pixels, cosmics, …)
    det = Table({
        "x": np.concatenate([x[idx] + rng.normal(0, noise, len(idx)),
                             rng.uniform(0, SHAPE[1] - 1, n_sp)]),
        "y": np.concatenate([y[idx] + rng.normal(0, noise, len(idx)),
                             rng.uniform(0, SHAPE[0] - 1, n_sp)]),
        "flux": np.concatenate([flux_real, rng.choice(flux_real, n_sp)]),
        "sigma_x": np.full(len(idx) + n_sp, noise), "sigma_y": np.full(len(idx) + n_sp, noise),
        "truth": np.concatenate([np.asarray(cat["id"][idx]), np.full(n_sp, "")]),
    })
    return det, cat, w, (ra0, dec0)


def _offset_centre(ra0, dec0, fraction, angle_deg, scale):
    """A point ``fraction`` of the field width away from (ra0, dec0)."""
    r = math.radians(fraction * SHAPE[1] * scale / 3600.0)
    xi, eta = r * math.sin(math.radians(angle_deg)), r * math.cos(math.radians(angle_deg))
    return (float(v) for v in inverse_gnomonic(xi, eta, ra0, dec0))


def _check(res, det, w_true):
    truth = np.asarray(det["truth"])
    got = np.array(["" if c is None else c for c in res.stars["catalog_id"]])
    # rows are reordered (brightest first): compare through the x positions
    order = {round(float(x), 9): i for i, x in enumerate(det["x"])}
    rows = [order[round(float(x), 9)] for x in res.stars["x"]]
    truth = truth[rows]
    matched = got != ""
    false = matched & (got != truth)
    assert false.sum() == 0, "false identifications"
    n_real = (truth != "").sum()
    assert matched.sum() >= 0.9 * n_real
    cra, cdec = (float(v) for v in res.wcs.all_pix2world((SHAPE[1] - 1) / 2,
                                                         (SHAPE[0] - 1) / 2, 0))
    tra, tdec = (float(v) for v in w_true.all_pix2world((SHAPE[1] - 1) / 2,
                                                        (SHAPE[0] - 1) / 2, 0))
    xi, eta = gnomonic(cra, cdec, tra, tdec)
    assert math.degrees(math.hypot(xi, eta)) * 3600 < 3.0  # arcsec (0.15 px)


@pytest.mark.parametrize("rot, parity, scale_err, off_angle", [
    (0.0, 1, 0.97, 0.0),
    (73.0, -1, 1.03, 120.0),
    (190.0, 1, 1.03, 250.0),
    (301.0, -1, 0.97, 45.0),
])
def test_survives_the_stated_ranges(rot, parity, scale_err, off_angle):
    """Any rotation, either parity, scale ±3 %, pointing off by a quarter of the field,
    half the detections spurious: all identified, none falsely."""
    rng = np.random.default_rng(int(rot) + 7)
    det, cat, w, (ra0, dec0) = synthetic_frame(rng, rot, parity)
    hra, hdec = _offset_centre(ra0, dec0, 0.25, off_angle, 20.0)
    res = identify_frame(det, SHAPE, radec=(hra, hdec), scale_arcsec=20.0 * scale_err,
                         catalog=cat)
    _check(res, det, w)
    s = wcs_summary(res.wcs)
    assert s["parity"] == parity
    assert abs(s["scale_arcsec"] / 20.0 - 1) < 1e-3
    assert res.n_detected == len(det)
    assert res.n_matched + res.n_unmatched + res.n_ambiguous == res.n_detected
    # catalog_row points at the catalogue row of the identified star
    m = res.stars[res.stars["catalog_row"] >= 0]
    assert np.all(np.asarray(res.catalog["id"][m["catalog_row"]]) == np.asarray(
        m["catalog_id"]).astype(str))


def test_parity_and_rotation_recovered():
    rng = np.random.default_rng(3)
    for rot, parity in ((40.0, 1), (40.0, -1)):
        det, cat, w, (ra0, dec0) = synthetic_frame(rng, rot, parity, spurious=0.2)
        res = identify_frame(det, SHAPE, radec=(ra0, dec0), scale_arcsec=20.0, catalog=cat)
        st, sr = wcs_summary(w), wcs_summary(res.wcs)
        assert st["parity"] == sr["parity"]
        assert abs((st["rotation_deg"] - sr["rotation_deg"] + 180) % 360 - 180) < 0.05


def test_wcs_hint_start():
    rng = np.random.default_rng(4)
    det, cat, w, (ra0, dec0) = synthetic_frame(rng, 15.0, 1)
    hint = true_wcs(ra0 + 0.3, dec0 - 0.2, 20.0 * 1.02, 18.0, 1)
    res = identify_frame(det, SHAPE, wcs_hint=hint, catalog=cat)
    assert res.start == "wcs"
    _check(res, det, w)


def test_wrong_field_is_a_solve_error():
    rng = np.random.default_rng(5)
    det, cat, _w, (ra0, dec0) = synthetic_frame(rng, 0.0, 1)
    other = sky_catalog(ra0 + 40, dec0 * 0.5, 9.0, 5000, rng)
    with pytest.raises(SolveError, match=r"no identification|no consistent|no star triangle"):
        identify_frame(det, SHAPE, radec=(ra0 + 40, dec0 * 0.5), scale_arcsec=20.0,
                       catalog=other)
    with pytest.raises(SolveError):
        identify_frame(det[:2], SHAPE, radec=(ra0, dec0), scale_arcsec=20.0, catalog=cat)


def test_fit_sky_recovers_a_sip_wcs():
    """Stars generated through a TAN-SIP WCS are fitted back to 1e-3 px (the sky fit of
    identification, through zenith_astrometry.wcsfit)."""
    rng = np.random.default_rng(6)
    w = true_wcs(150.0, 30.0, 20.0, 25.0, -1)
    from astropy.wcs import Sip

    a = np.zeros((3, 3))
    b = np.zeros((3, 3))
    a[2, 0], a[0, 2], b[1, 1] = 2e-6, -1e-6, 1.5e-6
    w.sip = Sip(a, b, None, None, w.wcs.crpix)
    w.wcs.ctype = ["RA---TAN-SIP", "DEC--TAN-SIP"]
    x = rng.uniform(0, SHAPE[1] - 1, 80)
    y = rng.uniform(0, SHAPE[0] - 1, 80)
    ra, dec = w.all_pix2world(x, y, 0)
    fit, resid, order, _noise, n_rej = fit_sky(x, y, ra, dec, SHAPE, np.full(80, 0.1),
                                               order=2)
    assert order == 2 and n_rej == 0
    assert np.abs(resid).max() < 1e-3
    gx, gy = np.meshgrid(np.linspace(0, SHAPE[1] - 1, 9), np.linspace(0, SHAPE[0] - 1, 9))
    r2, d2 = fit.all_pix2world(gx.ravel(), gy.ravel(), 0)
    qx, qy = w.all_world2pix(r2, d2, 0)
    assert np.hypot(qx - gx.ravel(), qy - gy.ravel()).max() < 2e-3
    # the inverse SIP (AP/BP) is consistent with the forward one
    px, py = fit.sip_foc2pix(*np.array(fit.sip_pix2foc(gx.ravel() + 1, gy.ravel() + 1, 1)), 1)
    assert np.hypot(px - gx.ravel() - 1, py - gy.ravel() - 1).max() < 0.01


def test_site_time_camera_start():
    """The zenith-camera start: predicted pixels from apparent places and the camera model;
    the nominal rotation is off by 100°, the focal length by 2 %."""
    import astropy.units as u
    from astropy.coordinates import EarthLocation
    from astropy.time import Time

    from zenith_astrometry.apparent import apparent_places, zenith_icrs
    from zenith_astrometry.camera import CameraModel

    site = EarthLocation.from_geodetic(9.7 * u.deg, 52.4 * u.deg, 100 * u.m)
    time = Time("2024-03-01T22:10:00", scale="utc")
    zra, zdec = zenith_icrs(site, time)
    rng = np.random.default_rng(8)
    cat = sky_catalog(zra, zdec, 4.0, 2500, rng)
    truth = CameraModel(lon_deg=9.7, lat_deg=52.4, focal_mm=200.0, pixel_um=20.0,
                        width=SHAPE[1], height=SHAPE[0], theta0_deg=30.0, parity=-1)
    app = apparent_places(cat, site, time)
    x, y = truth.project(np.asarray(app["lon"]), np.asarray(app["lat"]))
    on = np.flatnonzero((x > 2) & (x < SHAPE[1] - 3) & (y > 2) & (y < SHAPE[0] - 3))[:50]
    det = Table({"x": x[on] + rng.normal(0, 0.1, len(on)),
                 "y": y[on] + rng.normal(0, 0.1, len(on)),
                 "flux": 10 ** (-0.4 * (np.asarray(cat["mag"][on]) - 12)),
                 "sigma_x": np.full(len(on), 0.1), "sigma_y": np.full(len(on), 0.1),
                 "truth": np.asarray(cat["id"][on])})
    nominal = truth.replace(theta0_deg=130.0, parity=1, focal_mm=204.0)
    res = identify_frame(det, SHAPE, site=site, time=time, camera=nominal, catalog=cat)
    assert res.start == "site"
    got = np.array(["" if c is None else c for c in res.stars["catalog_id"]])
    order = {round(float(v), 9): i for i, v in enumerate(det["x"])}
    rows = [order[round(float(v), 9)] for v in res.stars["x"]]
    ok = got != ""
    assert np.all(got[ok] == np.asarray(det["truth"])[rows][ok])
    assert ok.sum() >= 45


# the real frames: tests/test_identify_real.py


def test_wide_start_tiles_the_search_and_scale_range():
    """A hint 0.55 field diagonals off (beyond one tile) and the scale 8 % off with a ±10 %
    range, 14 stars: the tiled search finds the field, no false identification, and the
    threshold counts every tile's hypotheses."""
    rng = np.random.default_rng(31)
    ra0, dec0 = 200.0, 35.0
    cat = sky_catalog(ra0, dec0, 12.0, 9000, rng)
    w = true_wcs(ra0, dec0, 20.0, 57.0, -1)
    x, y = w.wcs_world2pix(cat["ra"], cat["dec"], 0)
    on = np.flatnonzero((x > 2) & (x < SHAPE[1] - 3) & (y > 2) & (y < SHAPE[0] - 3))[:14]
    det = Table({"x": x[on] + rng.normal(0, 0.15, len(on)),
                 "y": y[on] + rng.normal(0, 0.15, len(on)),
                 "flux": 10 ** (-0.4 * (np.asarray(cat["mag"][on]) - 12)),
                 "sigma_x": np.full(len(on), 0.15), "sigma_y": np.full(len(on), 0.15),
                 "truth": np.asarray(cat["id"][on])})
    diag_deg = math.hypot(*SHAPE) * 20.0 / 3600.0
    hra, hdec = _offset_centre(ra0, dec0, 0.55 * diag_deg * 3600 / 20.0 / SHAPE[1], 200.0,
                               20.0)
    res = identify_frame(det, SHAPE, radec=(hra, hdec), scale_arcsec=20.0 * 1.08,
                         catalog=cat, search_radius_deg=0.6 * diag_deg,
                         scale_range=(0.9, 1.1))
    _check(res, det, w)
    assert res.decision["n_planes"] > 1
    assert res.decision["threshold"] == pytest.approx(
        math.log(1e9) + math.log(res.decision["trials"]) + math.log(res.decision["n_stages"]))
    # without the wider start the field is not found (and nothing false is accepted)
    with pytest.raises(SolveError):
        identify_frame(det, SHAPE, radec=(hra, hdec), scale_arcsec=20.0 * 1.08, catalog=cat)


def _frame_at(rng, ra0, dec0, n_real=40, rot=20.0, parity=1):
    """Detections (with shape columns) of a synthetic field at (ra0, dec0), 20″/px."""
    cat = sky_catalog(ra0, dec0, 9.0, 5000, rng)
    w = true_wcs(ra0, dec0, 20.0, rot, parity)
    x, y = w.wcs_world2pix(cat["ra"], cat["dec"], 0)
    on = np.flatnonzero((x > 5) & (x < SHAPE[1] - 6) & (y > 5) & (y < SHAPE[0] - 6))
    idx = on[:n_real]
    n = len(idx)
    det = Table({"x": x[idx] + rng.normal(0, 0.1, n), "y": y[idx] + rng.normal(0, 0.1, n),
                 "flux": 10 ** (-0.4 * (np.asarray(cat["mag"][idx]) - 12.0)),
                 "sigma_x": np.full(n, 0.1), "sigma_y": np.full(n, 0.1),
                 "snr": np.full(n, 50.0), "fwhm": rng.normal(2.5, 0.1, n),
                 "elongation": rng.normal(1.1, 0.03, n), "flags": np.zeros(n, np.int32),
                 "truth": np.asarray(cat["id"][idx])})
    return det, cat, w, x, y, on


def _add(det, x, y, flux, **cols):
    row = {c: det[c][0] for c in det.colnames}
    row.update(x=x, y=y, flux=flux, truth="", **cols)
    det.add_row([row[c] for c in det.colnames])


def test_trails_hot_pixels_and_doubles_are_never_paired():
    rng = np.random.default_rng(41)
    det, cat, w, x, y, on = _frame_at(rng, 150.0, 20.0)
    spare = on[60:63]  # catalogue stars on the frame that were not detected
    # a satellite trail and a hot pixel right on two of them
    _add(det, x[spare[0]] + 0.2, y[spare[0]], 500.0, elongation=25.0)
    _add(det, x[spare[1]] - 0.1, y[spare[1]], 500.0, fwhm=0.8)
    # an unresolved double: a catalogue neighbour 1.2 px from a detected star, 0.3 mag fainter
    k = 5
    r2, d2 = w.wcs_pix2world(x[on[k]] + 1.2, y[on[k]], 0)
    cat.add_row({"id": "DBL", "ra": float(r2), "dec": float(d2), "pmra": 0.0, "pmdec": 0.0,
                 "parallax": 0.0, "rv": 0.0, "mag": float(cat["mag"][on[k]]) + 0.3})
    cat.sort("mag")
    res = identify_frame(det, SHAPE, radec=(150.0, 20.0), scale_arcsec=20.0, catalog=cat)
    st = res.stars
    why = dict(zip(np.round(np.asarray(st["x"], float), 6), np.asarray(st["rejected_as"])))
    cid = dict(zip(np.round(np.asarray(st["x"], float), 6), st["catalog_id"]))
    for xx, what in ((x[spare[0]] + 0.2, "trail"), (x[spare[1]] - 0.1, "hot_pixel")):
        key = round(float(xx), 6)
        assert why[key] == what and cid[key] is None
    kx = round(float(det["x"][k]), 6)
    assert why[kx] == "double" and cid[kx] is None
    # everything else as before: all identified, none falsely
    got = np.array(["" if c is None else c for c in st["catalog_id"]])
    truth = {round(float(a), 6): t for a, t in zip(det["x"], det["truth"])}
    tr = np.array([truth[round(float(a), 6)] for a in st["x"]])
    assert np.all(got[got != ""] == tr[got != ""])
    assert (got != "").sum() >= 0.9 * (len(det) - 3) - 1


def test_a_planet_is_not_paired_with_a_catalogue_star():
    """Jupiter on the frame (astropy get_body at the frame time: its direction from the
    station in ICRS axes), a catalogue star 1 px from it: the bright detection at Jupiter is
    rejected as a planet, not identified."""
    import astropy.units as u
    from astropy.coordinates import ICRS, EarthLocation, UnitSphericalRepresentation, get_body
    from astropy.time import Time

    t = Time("2024-03-01T20:00:00", scale="utc")
    site = EarthLocation.from_geodetic(9.7 * u.deg, 52.4 * u.deg, 100 * u.m)
    jup = get_body("jupiter", t, location=site)
    jup = jup.frame.realize_frame(jup.frame.data.represent_as(
        UnitSphericalRepresentation)).transform_to(ICRS())
    ra0, dec0 = float(jup.ra.deg) + 0.8, float(jup.dec.deg) - 0.5
    rng = np.random.default_rng(43)
    det, cat, w, _x, _y, _on = _frame_at(rng, ra0, dec0)
    jx, jy = (float(v) for v in w.wcs_world2pix(jup.ra.deg, jup.dec.deg, 0))
    assert 10 < jx < SHAPE[1] - 10 and 10 < jy < SHAPE[0] - 10
    r2, d2 = w.wcs_pix2world(jx + 1.0, jy, 0)
    cat.add_row({"id": "NEAR_JUPITER", "ra": float(r2), "dec": float(d2), "pmra": 0.0,
                 "pmdec": 0.0, "parallax": 0.0, "rv": 0.0, "mag": 9.0})
    cat.sort("mag")
    _add(det, jx, jy, 1e4)
    res = identify_frame(det, SHAPE, radec=(ra0, dec0), scale_arcsec=20.0, catalog=cat,
                         time=t, site=site, epoch=2016.0)
    st = res.stars
    j = int(np.argmin(np.hypot(np.asarray(st["x"]) - jx, np.asarray(st["y"]) - jy)))
    assert st["rejected_as"][j] == "planet" and st["catalog_id"][j] is None
    assert "NEAR_JUPITER" not in [c for c in st["catalog_id"] if c is not None]
    assert res.n_matched >= 30


def test_prediction_path_uses_the_same_decision_and_refinement():
    """The identification-by-prediction path (site + time + nominal optics → predicted
    pixels): verify_match with the identity transform and the prediction's σ, no
    hypothesis stars; accepted for the right prediction (3 px and 0.3° off), refused for a
    wrong field; refine_match then pairs the stars, none falsely."""
    from zenith_astrometry.identify import ODDS_TO_ACCEPT, refine_match, verify_match
    from zenith_astrometry.matching import Transform

    rng = np.random.default_rng(51)
    det, cat, _w, x, y, _on = _frame_at(rng, 80.0, 45.0, n_real=30)
    dxy = np.column_stack([det["x"], det["y"]])
    a = np.radians(0.3)
    cx, cy = (SHAPE[1] - 1) / 2, (SHAPE[0] - 1) / 2
    px = cx + (x - cx) * np.cos(a) - (y - cy) * np.sin(a) + 3.0
    py = cy + (x - cx) * np.sin(a) + (y - cy) * np.cos(a) - 2.0
    order = np.argsort(np.asarray(cat["mag"]))
    pred = np.column_stack([px, py])[order]
    T = Transform(1 + 0j, 0j, 1)
    v = verify_match(dxy, pred, SHAPE, T, det_sigma=np.full(len(dxy), 0.1), prior_sigma=6.0)
    assert v.log_odds - math.log(1) >= math.log(ODDS_TO_ACCEPT)
    res = refine_match(dxy, pred, SHAPE, v.det_index, v.ref_index,
                       det_sigma=np.full(len(dxy), 0.1), transform=T)
    ids = np.asarray(cat["id"])[order][res.ref_index]
    assert np.all(ids == np.asarray(det["truth"])[res.det_index])
    assert len(res.det_index) >= 28
    # a wrong field: the same detections against another field's predictions
    other = sky_catalog(200.0, -30.0, 9.0, 5000, rng)
    w2 = true_wcs(200.0, -30.0, 20.0, 0.0, 1)
    qx, qy = w2.wcs_world2pix(other["ra"], other["dec"], 0)
    v2 = verify_match(dxy, np.column_stack([qx, qy]), SHAPE, T,
                      det_sigma=np.full(len(dxy), 0.1), prior_sigma=6.0)
    assert v2.log_odds < math.log(ODDS_TO_ACCEPT)


@pytest.mark.parametrize("n_stars", [5, 6, 7])
def test_sparse_frames_are_identified_from_a_few_stars(n_stars):
    """5–7 stars (centroids to 0.1 px, no other detections) are enough for the odds: the
    decision accepts them, none falsely (the fixed count rule needed 10)."""
    accepted = 0
    for seed in range(2):
        rng = np.random.default_rng(100 + seed)
        det, cat, w, _x, _y, _on = _frame_at(rng, rng.uniform(0, 360), rng.uniform(-60, 60),
                                             n_real=n_stars)
        ra0, dec0 = (float(v) for v in w.wcs.crval)
        try:
            res = identify_frame(det, SHAPE, radec=(ra0, dec0), scale_arcsec=20.0,
                                 catalog=cat)
        except SolveError:
            continue
        accepted += 1
        got = np.array(["" if c is None else c for c in res.stars["catalog_id"]])
        truth = dict(zip(np.round(np.asarray(det["x"], float), 6), det["truth"]))
        tr = np.array([truth[round(float(v), 6)] for v in res.stars["x"]])
        assert np.all(got[got != ""] == tr[got != ""])
        assert res.decision["log_odds"] >= res.decision["threshold"]
    assert accepted >= (1 if n_stars == 5 else 2)


def test_wide_lens_distortion_is_followed_and_edge_stars_never_go_to_a_neighbour():
    """A wide lens: radial distortion moving the corners by ~25 px (barrel), 150 stars: the
    match grows from the centre out with a model the data choose, the edge stars are
    identified right or left unmatched, and the TAN-SIP fit (order chosen by held-out
    residuals) follows the distortion to the centroid noise."""
    rng = np.random.default_rng(61)
    ra0, dec0 = 30.0, 50.0
    scale = 60.0  # ″/px: a 17° × 13° field
    cat = sky_catalog(ra0, dec0, 16.0, 9000, rng)
    w = true_wcs(ra0, dec0, scale, 10.0, 1)
    x0, y0 = w.wcs_world2pix(cat["ra"], cat["dec"], 0)
    cx, cy = (SHAPE[1] - 1) / 2, (SHAPE[0] - 1) / 2
    r2 = ((x0 - cx) ** 2 + (y0 - cy) ** 2) / (0.5 * math.hypot(*SHAPE)) ** 2
    k = -25.0 / (0.5 * math.hypot(*SHAPE))  # fractional shift at the corner
    x = cx + (x0 - cx) * (1 + k * r2)
    y = cy + (y0 - cy) * (1 + k * r2)
    on = np.flatnonzero((x > 3) & (x < SHAPE[1] - 4) & (y > 3) & (y < SHAPE[0] - 4))[:150]
    n = len(on)
    det = Table({"x": x[on] + rng.normal(0, 0.15, n), "y": y[on] + rng.normal(0, 0.15, n),
                 "flux": 10 ** (-0.4 * (np.asarray(cat["mag"][on]) - 12)),
                 "sigma_x": np.full(n, 0.15), "sigma_y": np.full(n, 0.15),
                 "truth": np.asarray(cat["id"][on])})
    res = identify_frame(det, SHAPE, radec=(ra0, dec0), scale_arcsec=scale, catalog=cat)
    got = np.array(["" if c is None else c for c in res.stars["catalog_id"]])
    truth = dict(zip(np.round(np.asarray(det["x"], float), 6), det["truth"]))
    tr = np.array([truth[round(float(v), 6)] for v in res.stars["x"]])
    m = got != ""
    assert np.all(got[m] == tr[m]), "a star matched to a neighbour"
    assert m.sum() >= 0.9 * n
    # the edge: stars beyond 80 % of the half-diagonal are identified too
    rad = np.hypot(np.asarray(res.stars["x"]) - cx, np.asarray(res.stars["y"]) - cy)
    edge = rad > 0.8 * 0.5 * math.hypot(*SHAPE)
    assert edge.sum() >= 5 and m[edge].mean() >= 0.8
    assert res.sip_order >= 3
    assert res.rms_px < 3 * 0.15 * math.sqrt(2)


def test_noise_model_finds_misstated_centroid_sigmas():
    """The sky fit's per-star variance e + k²·σ²: a frame whose stated σ are 2× too small,
    with 0.1 px² beyond them, is recognised (k² = 4, e = 0.1; bounds 3 standard errors of
    40 simulated frames: 0.27 and 0.023); accurate σ keep k = 1 and e ≈ 0."""
    from zenith_astrometry.identify import noise_model

    rng = np.random.default_rng(0)
    n = 300
    s = rng.uniform(0.05, 1.0, n)
    r2 = (0.1 + 4.0 * s**2) * (rng.normal(size=n) ** 2 + rng.normal(size=n) ** 2)
    e, k2 = noise_model(r2, s**2, 2 * n)
    assert abs(k2 - 4.0) < 0.8 and abs(e - 0.1) < 0.07
    r2 = s**2 * (rng.normal(size=n) ** 2 + rng.normal(size=n) ** 2)
    e, k2 = noise_model(r2, s**2, 2 * n)
    assert abs(k2 - 1.0) < 0.3 and e < 0.03


def test_planet_preselection_covers_every_body_near_the_field():
    """The cheap pre-selection of bodies near a frame (ERFA plan94 / moon98 geocentric
    places) agrees with astropy's get_body direction (geocentric, ICRS axes) to well
    inside its margins at instants over four decades; a field centred on each body keeps
    that body (and a field 90° away keeps none of the planets)."""
    import warnings

    import erfa
    from astropy.coordinates import ICRS, UnitSphericalRepresentation, get_body
    from astropy.time import Time
    from astropy.wcs import WCS

    from zenith_astrometry import identify as ident

    def wcs_at(ra, dec):
        w = WCS(naxis=2)
        w.wcs.ctype = ["RA---TAN", "DEC--TAN"]
        w.wcs.crval = [ra, dec]
        w.wcs.crpix = [256.5, 256.5]
        w.wcs.cdelt = [-20.0 / 3600, 20.0 / 3600]
        return w

    for mjd in (46000.0, 51544.5, 56000.0, 60500.0, 61000.0):
        t = Time(mjd, format="mjd", scale="utc")
        tdb = t.tdb
        earth = erfa.epv00(tdb.jd1, tdb.jd2)[0]["p"]
        for k, body in enumerate(ident.BODIES):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                c = get_body(body, t)
                c = c.frame.realize_frame(c.frame.data.represent_as(
                    UnitSphericalRepresentation)).transform_to(ICRS())
            ra, dec = float(c.ra.deg), float(c.dec.deg)
            u = ident._unit(ra, dec)
            if body == "moon":
                approx = erfa.moon98(tdb.jd1, tdb.jd2)["p"]
            else:
                n = {"mercury": 1, "venus": 2, "mars": 4, "jupiter": 5, "saturn": 6,
                     "uranus": 7, "neptune": 8}[body]
                approx = erfa.plan94(tdb.jd1, tdb.jd2, n)["p"] - earth
            margin = ident.BODY_MARGIN_DEG["moon" if body == "moon" else "planet"]
            assert ident._angle_deg(approx, u) < 0.1 * margin, (body, mjd)
            assert body in ident._bodies_near(t, wcs_at(ra, dec), 512, 512)
            if k == 0:
                far = ident._bodies_near(t, wcs_at((ra + 90.0) % 360.0, 0.0), 512, 512)
                assert "mercury" not in far
