"""The simulator's physics: positions, trails, refraction, tilts, times, noise, truth."""

import argparse
import dataclasses
import json
import math
import os
import re

import numpy as np
import pytest
from astropy import units as u
from astropy.coordinates import AltAz, SkyCoord
from astropy.io import fits
from astropy.table import Table
from astropy.time import Time

from zenith_astrometry import simulate as S
from zenith_astrometry.camera import ARCSEC, FrameState, enu_matrix, unit_vector
from zenith_astrometry.exceptions import InputError

DOCS = [os.path.join(os.path.dirname(__file__), "..", "docs", name)
        for name in ("simulator.md", "cli.md")]


def _quiet(sc, **kw):
    """No spurious sources, no anomalous refraction: clean physics checks."""
    base = {"hot_pixel_fraction": 0.0, "cosmic_rate_cm2_s": 0.0,
            "faint_star_density_deg2": 0.0}
    base.update(kw)
    return dataclasses.replace(sc, **base)


def _centroids(data, x0, y0, fwhm):
    """sep's windowed centroids (0-based px) started at (x0, y0)."""
    import sep

    d = data.astype(np.float64)
    d = d - sep.Background(d, bw=64, bh=64).back()
    x, y, _ = sep.winpos(d, np.asarray(x0, float), np.asarray(y0, float),
                         np.full(len(x0), 1.5 * fwhm / 2.355))
    return np.c_[x, y]


@pytest.fixture(scope="module")
def small_cycle(tmp_path_factory):
    """A 2-frame, 384² cycle at the paper's plate scale with dense synthetic stars."""
    out = tmp_path_factory.mktemp("sim")
    sc = _quiet(S.scenario("paper", size=384, keep="scale"), positions=2, direction="cw",
                anomalous_refraction_arcsec=0.0)
    stars = S.synthetic_star_field(sc, seed=3, density_deg2=400.0, mag_min=6.0)
    cyc = S.simulate_cycle(sc, str(out), seed=11, stars=stars, workers=1, progress=False)
    return sc, stars, cyc


def test_cycle_rotations():
    np.testing.assert_allclose(S.cycle_rotations(2, "cw"), [0, 180])
    np.testing.assert_allclose(S.cycle_rotations(8, "cw"), np.arange(8) * 45.0)
    np.testing.assert_allclose(S.cycle_rotations(8, "ccw"), [0, 315, 270, 225, 180, 135, 90, 45])
    r16 = S.cycle_rotations(16, "cw+ccw")
    assert len(r16) == 16 and list(r16[:8]) == list(np.arange(8) * 45.0)
    np.testing.assert_allclose(r16[8:], r16[:8][::-1])


def test_scenarios_valid_and_resized():
    for name in S.SCENARIOS:
        sc = S.scenario(name)
        assert sc.fwhm_px() > 1.5
    sc = S.scenario("paper")
    small = S.scenario("paper", size=1024)
    # same field of view, proportionally shorter focal length
    assert small.width * small.plate_scale_arcsec == pytest.approx(
        sc.width * sc.plate_scale_arcsec)
    assert small.camera().focal_px == pytest.approx(sc.camera().focal_px / 4)
    with pytest.raises(InputError):
        S.scenario("nope")
    with pytest.raises(InputError):
        S.scenario("paper", positions=16, direction="cw")


def test_paper_truth_is_table5():
    sc = S.scenario("paper")
    cam = sc.camera()
    assert cam.focal_mm - sc.focal_mm == pytest.approx(0.30)
    assert cam.xc - 2047.5 == pytest.approx(2.32) and cam.yc - 2047.5 == pytest.approx(-1.09)
    assert (cam.axis_x_arcsec, cam.axis_y_arcsec) == (1.27, 2.36)
    assert sc.dbeta_rms_arcsec == 5.04
    # astronomical = geodetic + deflection of the vertical
    assert (sc.lat_deg - sc.geodetic_lat_deg) * 3600 == pytest.approx(sc.dov_xi_arcsec)
    assert ((sc.lon_deg - sc.geodetic_lon_deg) * 3600 * math.cos(math.radians(33.0))
            == pytest.approx(sc.dov_eta_arcsec))


def test_earth_rotation_matches_astropy():
    """Diurnal motion: R_z(−ω dt) of the apparent direction equals astropy 20 s later."""
    sc = S.scenario("paper")
    site = S._site(sc)
    t = Time("2025-07-15T15:00:00", scale="utc")
    stars = S.synthetic_catalog(*S._zenith_icrs(site, t), 1.5, 5.0, 5, 10,
                                np.random.default_rng(1))
    v0 = S._astropy_apparent_vectors(stars, site, t)
    v1 = S._astropy_apparent_vectors(stars, site, t + 20 * u.s)
    vr = S._earth_rotate(v0, np.array([20.0]))[:, 0]
    sep = np.linalg.norm(vr - v1, axis=-1) / ARCSEC     # chord = angle at this size
    assert np.max(sep) < 0.002          # arcsec
    # and the motion is westward at 15.04″/s · cos δ
    moved = np.linalg.norm(v1 - v0, axis=-1) / ARCSEC
    dec = np.radians(np.asarray(stars["dec"], float))
    np.testing.assert_allclose(moved, 20 * 15.041 * np.cos(dec), rtol=2e-3)
    dlon = np.degrees(np.arctan2(v1[:, 1], v1[:, 0]) - np.arctan2(v0[:, 1], v0[:, 0]))
    assert np.all(dlon < 0)


def test_refraction_matches_astropy_altaz():
    """Our A tan z + B tan³ z about the vertical equals astropy's AltAz refraction."""
    site = S._site(S.scenario("paper"))
    t = Time("2025-07-15T15:00:00", scale="utc")
    kw = {"obstime": t, "location": site, "temperature": 15 * u.deg_C,
          "relative_humidity": 0.5, "obswl": 0.55 * u.micron}
    z = np.array([0.2, 1.0, 1.75, 2.5, 10.0])
    c = SkyCoord(alt=(90 - z) * u.deg, az=[10, 100, 200, 300, 45] * u.deg,
                 frame=AltAz(pressure=0 * u.hPa, **kw))
    obs = c.transform_to(AltAz(pressure=950 * u.hPa, **kw))
    dz_astropy = (obs.alt.deg - c.alt.deg) * 3600
    # our function in the local frame (x east, y north, z up)
    alt, az = np.radians(90 - z), np.radians(c.az.deg)
    v = np.stack([np.cos(alt) * np.sin(az), np.cos(alt) * np.cos(az), np.sin(alt)], -1)
    vr = S.refract(v, [0, 0, 1], 950.0, 15.0, 50.0, 0.55)
    dz_ours = (np.degrees(np.arcsin(vr[:, 2])) - np.degrees(alt)) * 3600
    np.testing.assert_allclose(dz_ours, dz_astropy, atol=1e-3)
    assert dz_ours[2] == pytest.approx(58 * 950 / 1013 * 288 / 288 * math.tan(math.radians(1.75)),
                                       rel=0.05)
    # azimuth unchanged; pressure 0 is no refraction
    np.testing.assert_allclose(np.arctan2(vr[:, 0], vr[:, 1]), np.arctan2(v[:, 0], v[:, 1]),
                               atol=1e-12)
    np.testing.assert_allclose(S.refract(v, [0, 0, 1], 0.0, 15, 50, 0.55), v)


def test_tiltmeter_convention():
    """Readings are the axis tilt along sensor +x/+y; the zenith is imaged at pivot − F·tilt."""
    for parity, sense, th0 in ((1, 1, 0.5), (-1, -1, 137.0)):
        sc = S.scenario("paper", parity=parity, sense=sense, theta0_deg=th0, axis_x_arcsec=0.0,
                        axis_y_arcsec=0.0)
        cam = sc.camera()
        enu = enu_matrix(cam.lon_deg, cam.lat_deg)
        te, tn = 12.0, -7.0
        for rot in (0.0, 45.0, 200.0):
            st = FrameState(rotation_deg=rot, dbeta_arcsec=3.0)
            tx, ty = S.axis_tilt_components(cam, st, te, tn)
            assert math.hypot(tx, ty) == pytest.approx(math.hypot(te, tn))
            st = dataclasses.replace(st, tilt_x_arcsec=tx, tilt_y_arcsec=ty)
            axis = cam.rotation_matrix(st)[2]   # camera z (the rotation axis) in Earth frame
            want = enu[2] + (te * enu[0] + tn * enu[1]) * ARCSEC
            np.testing.assert_allclose(axis, want / np.linalg.norm(want), atol=1e-4 * ARCSEC)
            zx, zy = cam.zenith_pixel(st)
            np.testing.assert_allclose([zx, zy], [cam.xc - cam.focal_px * tx * ARCSEC,
                                                  cam.yc - cam.focal_px * ty * ARCSEC],
                                       atol=1e-3)


def test_star_lands_at_mid_exposure(small_cycle):
    """Bright rendered stars are centred where the camera model images them at mid-exposure.

    The expected pixel is computed independently of the simulator's chain: astropy's AltAz
    with the header's P/T/RH (refraction included) at the header's mid-exposure time, carried
    into the Earth-fixed frame through the geodetic ENU basis and projected with the true
    camera model. The header's time tag carries ms jitter, so the true instant is used.
    """
    sc, stars, cyc = small_cycle
    truth = cyc.truth
    cam = sc.camera()
    site = S._site(sc)
    for k, path in enumerate(cyc.files):
        data = fits.getdata(path)
        hdr = fits.getheader(path)
        fr = truth["frames"][k]
        t = Time(fr["time_utc_mid"], scale="utc")
        aa = AltAz(obstime=t, location=site, pressure=hdr["PRESSURE"] * u.hPa,
                   temperature=hdr["AMBTEMP"] * u.deg_C, relative_humidity=hdr["RELHUM"] / 100,
                   obswl=0.55 * u.micron)
        c = SkyCoord(ra=np.asarray(stars["ra"]) * u.deg, dec=np.asarray(stars["dec"]) * u.deg,
                     frame="icrs").transform_to(aa)
        alt, az = np.radians(c.alt.deg), np.radians(c.az.deg)
        enu = enu_matrix(sc.geodetic_lon_deg, sc.geodetic_lat_deg)
        loc = np.stack([np.cos(alt) * np.sin(az), np.cos(alt) * np.cos(az), np.sin(alt)], -1)
        v = loc @ enu
        st = FrameState(rotation_deg=fr["rotation_deg"], dbeta_arcsec=fr["dbeta_arcsec"],
                        tilt_x_arcsec=fr["tilt_x_arcsec"], tilt_y_arcsec=fr["tilt_y_arcsec"])
        x, y = cam.project_vectors(v, st)
        bright = (np.asarray(stars["mag"]) < 9.0) & (x > 15) & (x < sc.width - 16) & \
                 (y > 15) & (y < sc.height - 16)
        # isolated: no other star within 15 px
        xy = np.c_[x, y]
        d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
        np.fill_diagonal(d, np.inf)
        sel = bright & (d.min(axis=1) > 15)
        assert sel.sum() >= 5
        meas = _centroids(data, x[sel], y[sel], truth["image"]["fwhm_px"])
        dx, dy = meas[:, 0] - x[sel], meas[:, 1] - y[sel]
        assert np.max(np.hypot(dx, dy)) < 0.08, (dx, dy)
        assert abs(np.mean(dx)) < 0.02 and abs(np.mean(dy)) < 0.02
        # and the truth table agrees with this independent route to a few mas
        tab = cyc.stars[cyc.stars["frame"] == k]
        ids = {s: i for i, s in enumerate(np.asarray(stars["id"]).astype(str))}
        j = np.array([ids[s] for s in tab["id"]])
        np.testing.assert_allclose(tab["x_mid"], x[j], atol=0.005)
        np.testing.assert_allclose(tab["y_mid"], y[j], atol=0.005)


def test_trail_length_and_direction(tmp_path):
    """A long exposure trails stars westward at 15.04″/s·cos δ, along −(cos θ, sin θ)."""
    sc = _quiet(S.scenario("paper", size=320, keep="scale"), positions=2, direction="cw",
                exptime_s=8.0, sky_mag_arcsec2=21.0, anomalous_refraction_arcsec=0.0,
                theta0_deg=30.0, parity=-1, oversample=1)
    stars = S.synthetic_star_field(sc, seed=1, density_deg2=300.0, mag_min=8.0)
    cyc = S.simulate_cycle(sc, str(tmp_path), seed=2, stars=stars, workers=1, progress=False)
    tr = cyc.truth
    expected_len = 15.041 * math.cos(math.radians(sc.lat_deg)) * sc.exptime_s \
        / tr["camera"]["plate_scale_arcsec"]
    assert tr["image"]["trail_px"] == pytest.approx(expected_len, rel=2e-3)
    for k, path in enumerate(cyc.files):
        data = fits.getdata(path).astype(float)
        theta = math.radians(tr["frames"][k]["theta_deg"])
        tab = cyc.stars[(cyc.stars["frame"] == k) & (cyc.stars["mag"] > 8.0)]
        good = 0
        sky = tr["image"]["sky_e_per_px"] / sc.gain_e_adu + sc.bias_adu
        for row in tab:
            ix, iy = round(row["x_mid"]), round(row["y_mid"])
            h = 30
            if not (h <= ix < sc.width - h and h <= iy < sc.height - h):
                continue
            others = np.hypot(cyc.stars["x_mid"] - row["x_mid"], cyc.stars["y_mid"] - row["y_mid"])
            if np.sum((others < 50) & (cyc.stars["frame"] == k)) > 1:
                continue
            # unthresholded second moments in a square box: the noise adds the same to both
            # axes, so var_major − var_minor is the trail's L²/12 (segment ⊗ round PSF)
            w = data[iy - h:iy + h + 1, ix - h:ix + h + 1] - sky
            yy, xx = np.mgrid[-h:h + 1, -h:h + 1]
            m0 = w.sum()
            mx, my = (w * xx).sum() / m0, (w * yy).sum() / m0
            cxx = (w * (xx - mx) ** 2).sum() / m0
            cyy = (w * (yy - my) ** 2).sum() / m0
            cxy = (w * (xx - mx) * (yy - my)).sum() / m0
            ev, evec = np.linalg.eigh([[cxx, cxy], [cxy, cyy]])
            ang = math.atan2(evec[1, 1], evec[0, 1])
            # direction of the trail: the image of west, −(cos θ, sin θ), modulo 180°
            diff = (ang - theta + math.pi / 2) % math.pi - math.pi / 2
            assert abs(diff) < math.radians(1.5)
            length = math.sqrt(12 * (ev[1] - ev[0]))
            assert length == pytest.approx(expected_len, rel=0.04), (length, expected_len)
            good += 1
        assert good >= 2


def test_blank_frame_noise_statistics():
    """Without stars, mean and variance of a frame follow bias, sky, gain and read noise."""
    sc = _quiet(S.scenario("paper", size=512), sky_gradient=0.0, gain_e_adu=2.2,
                read_noise_e=6.5, bias_adu=300.0, dark_e_s=0.0)
    rng = np.random.default_rng(5)
    adu = S.expose(np.zeros((512, 512), np.float32), sc, rng).astype(float)
    n = adu.size
    sky = S.sky_electrons_per_px(sc)
    mean_expected = sc.bias_adu + sky / sc.gain_e_adu
    var_expected = (sky + sc.read_noise_e ** 2) / sc.gain_e_adu ** 2 + 1 / 12  # + quantisation
    assert abs(adu.mean() - mean_expected) < 3 * math.sqrt(var_expected / n)
    kurt = sky / (sky + sc.read_noise_e ** 2) ** 2    # excess kurtosis of Poisson + Gaussian
    se_var = var_expected * math.sqrt(2 / (n - 1) + kurt / n)
    assert abs(adu.var(ddof=1) - var_expected) < 3 * se_var


def test_saturation_and_16_bit():
    sc = _quiet(S.scenario("paper", size=128))
    img = np.zeros((128, 128), np.float32)
    img[60, 60] = 5e6
    adu = S.expose(img, sc, np.random.default_rng(1))
    assert adu.dtype == np.uint16
    assert adu[60, 60] == S.saturation_adu(sc)
    assert adu.max() <= 65535


def test_time_keywords_and_timesys(tmp_path):
    """TIMESYS GPS: DATE-AVG is the tagged mid-exposure in GPS = TAI − 19 s."""
    sc = _quiet(S.scenario("mirror-gps", size=128), positions=2, direction="cw",
                time_jitter_ms=3.0)
    stars = S.synthetic_star_field(sc, seed=1, density_deg2=20.0)
    cyc = S.simulate_cycle(sc, str(tmp_path), seed=4, stars=stars, workers=1, progress=False)
    for k, path in enumerate(cyc.files):
        h = fits.getheader(path)
        fr = cyc.truth["frames"][k]
        assert h["TIMESYS"] == "GPS" and "DATE-OBS" not in h
        t_tag = Time(h["DATE-AVG"], scale="tai") + 19 * u.s
        t_true = Time(fr["time_utc_mid"], scale="utc")
        dt = (t_tag - t_true).to_value(u.s)
        assert dt == pytest.approx(fr["time_jitter_s"], abs=2e-6)
        assert (Time(fr["time_utc_mid_header"]) - t_tag).to_value(u.s) == pytest.approx(0,
                                                                                         abs=2e-6)
        assert "TILTX" in h and h["ROTANGLE"] == fr["rotation_deg"]


def test_header_conventions(small_cycle):
    sc, _, cyc = small_cycle
    h = fits.getheader(cyc.files[1])
    for key in ("DATE-OBS", "EXPTIME", "DATE-AVG", "TIMESYS", "OBSGEO-B", "OBSGEO-L",
                "OBSGEO-H", "FOCALLEN", "XPIXSZ", "YPIXSZ", "ROTANGLE", "TILTX", "TILTY",
                "PRESSURE", "AMBTEMP", "RELHUM", "GAIN", "RDNOISE", "SATURATE"):
        assert key in h, key
    t_start = Time(h["DATE-OBS"], scale="utc")
    t_avg = Time(h["DATE-AVG"], scale="utc")
    assert (t_avg - t_start).to_value(u.s) == pytest.approx(h["EXPTIME"] / 2, abs=1e-6)
    assert h["FOCALLEN"] == sc.focal_mm       # nominal, the truth is in truth.json
    assert h["BITPIX"] == 16 and h["BZERO"] == 32768


def _documented_keys():
    text = ""
    for path in DOCS:
        with open(path) as f:
            text += f.read()
    return set(re.findall(r"`([A-Za-z_0-9-]+)`", text))


def _keys(doc, prefix=""):
    for k, v in doc.items():
        yield k
        if isinstance(v, dict) and k != "settings":
            yield from _keys(v)
        if isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v[:1]:
                yield from _keys(item)


def test_truth_json_complete_and_documented(small_cycle):
    sc, _, cyc = small_cycle
    with open(cyc.truth_path) as f:
        truth = json.load(f)
    assert truth == json.loads(json.dumps(cyc.truth))
    for key in ("station", "camera", "errors", "axis_tilt", "atmosphere", "image", "frames",
                "time_utc", "timesys", "seed", "scenario"):
        assert key in truth
    assert len(truth["frames"]) == len(cyc.files) == 2
    assert truth["station"]["lat_deg"] == pytest.approx(sc.lat_deg)
    missing = set(_keys(truth)) - _documented_keys()
    assert not missing, f"truth.json keys not documented in docs/simulator.md: {missing}"
    for k in ("dbeta_arcsec", "tilt_x_arcsec", "tilt_y_arcsec", "time_utc_mid"):
        assert all(k in fr for fr in truth["frames"])
    tab = Table.read(os.path.join(os.path.dirname(cyc.truth_path), "truth_stars.ecsv"))
    assert len(tab) == len(cyc.stars) > 10


def test_deterministic_per_seed(tmp_path):
    sc = S.scenario("paper", size=96, positions=2, direction="cw")
    stars = S.synthetic_star_field(sc, seed=0)
    a = S.simulate_cycle(sc, str(tmp_path / "a"), seed=5, stars=stars, workers=1, progress=False)
    b = S.simulate_cycle(sc, str(tmp_path / "b"), seed=5, stars=stars, workers=2, progress=False)
    c = S.simulate_cycle(sc, str(tmp_path / "c"), seed=6, stars=stars, workers=1, progress=False)
    da, db, dc = (fits.getdata(x.files[1]) for x in (a, b, c))
    assert np.array_equal(da, db)
    assert not np.array_equal(da, dc)
    assert a.truth["frames"][1]["dbeta_arcsec"] == b.truth["frames"][1]["dbeta_arcsec"]


def test_cli_simulate_json(tmp_path, capsys):
    from zenith_astrometry.commands import simulate as cmd

    p = argparse.ArgumentParser()
    cmd.add_arguments(p)
    args = p.parse_args(["--scenario", "two-position", "--out", str(tmp_path), "--size", "96",
                         "--synthetic-stars", "--json", "--workers", "1"])
    assert cmd.run(args) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["n_frames"] == 2 and all(os.path.exists(f) for f in doc["files"])
    assert set(doc) <= _documented_keys()
    h = fits.getheader(doc["files"][0])
    assert h["TIMESYS"] == "TAI" and "TILTX" not in h
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".tmp")]


def test_apparent_vectors_unit(small_cycle):
    sc, stars, _ = small_cycle
    v = S._apparent_vectors(stars[:5], S._site(sc), Time("2025-07-15T15:00:00"))
    np.testing.assert_allclose(np.linalg.norm(v, axis=-1), 1.0)
    # near the zenith of the station
    zen = unit_vector(sc.lon_deg, sc.lat_deg)
    assert np.all(v @ zen > math.cos(math.radians(3)))


@pytest.mark.parametrize("name", ["paper", "mirror-gps", "two-position"])
def test_header_round_trip_through_frames(tmp_path, name):
    """frames.read_frame recovers every header fact the simulator wrote."""
    from zenith_astrometry.frames import read_frame

    sc = _quiet(S.scenario(name, size=96), positions=2, direction="cw")
    stars = S.synthetic_star_field(sc, seed=0)
    cyc = S.simulate_cycle(sc, str(tmp_path), seed=1, stars=stars, workers=1, progress=False)
    for k, path in enumerate(cyc.files):
        fr = cyc.truth["frames"][k]
        fd = read_frame(path)
        assert fd.timesys == sc.timesys
        dt = (fd.time - Time(fr["time_utc_mid_header"], scale="utc")).to_value(u.s)
        assert abs(dt) < 2e-6
        assert abs((fd.time - Time(fr["time_utc_mid"], scale="utc")).to_value(u.s)
                   - fr["time_jitter_s"]) < 2e-6
        assert fd.site.lat.deg == pytest.approx(sc.geodetic_lat_deg, abs=1e-9)
        assert fd.site.lon.deg == pytest.approx(sc.geodetic_lon_deg, abs=1e-9)
        assert fd.site.height.to_value(u.m) == pytest.approx(sc.height_m, abs=1e-3)
        assert fd.focal_mm == sc.focal_mm and tuple(fd.pixel_um) == (sc.pixel_um,) * 2
        assert fd.rotation_deg == fr["rotation_deg"]
        if sc.tiltmeters:
            assert fd.tilt_x_arcsec == pytest.approx(fr["tiltx_reading_arcsec"])
            assert fd.tilt_y_arcsec == pytest.approx(fr["tilty_reading_arcsec"])
            assert abs(fd.tilt_x_arcsec - fr["tilt_x_arcsec"]) < 5 * sc.tiltmeter_noise_arcsec
        else:
            assert not fd.has_tiltmeter
        assert fd.pressure_hpa == sc.pressure_hpa and fd.temperature_c == sc.temperature_c
        assert fd.humidity == pytest.approx(sc.humidity_pct / 100)
        assert fd.gain == sc.gain_e_adu and fd.saturation == S.saturation_adu(sc)
        np.testing.assert_array_equal(fd.data, fits.getdata(path).astype(float))
