"""The TAN comparison fits, the TAN-based fix and the fit-stars command."""

import json
import math
import os

import numpy as np
import pytest

from zenith_astrometry.camera import CameraModel
from zenith_astrometry.simstars import cycle_rotations, simulate_star_table
from zenith_astrometry.solver import rms_px
from zenith_astrometry.tanfit import tan_comparison, weighted_tan

TRUTH = CameraModel(lon_deg=108.0003, lat_deg=33.0002, theta0_deg=12.0, sense=-1, parity=-1,
                    xc=1025.8, yc=1022.1, focal_mm=600.3, width=2048, height=2048)


def test_tan_is_exact_for_a_pure_gnomonic_field():
    """No distortion, no axis offset, zenith as projection point: TAN reproduces the model,
    and the fixed point of opposite frames is the station (independent of the solver)."""
    truth = TRUTH.replace(xc=1020.0, yc=1030.0)
    t = simulate_star_table(truth, cycle_rotations(4, both_senses=False), n_per_frame=30,
                            sigma_px=0.0, seed=2)
    c = tan_comparison(t, (truth.lon_deg, truth.lat_deg), width=2048, height=2048)
    assert c.rms["tan"] < 1e-5
    assert c.rms["tan_weighted"] < 1e-6
    assert c.fix is not None and c.fix["n_pairs"] == 2
    assert abs(c.fix["lat_deg"] - truth.lat_deg) * 3600 < 1e-3
    assert abs(c.fix["lon_deg"] - truth.lon_deg) * 3600 * math.cos(math.radians(33)) < 1e-3
    np.testing.assert_allclose(c.fix["pixel"], [1020.0, 1030.0], atol=1e-3)


def test_weighted_tan_pixel_convention():
    """CRPIX is 1-based; pixels map with origin 0 (the model's convention)."""
    t = simulate_star_table(TRUTH, [0.0], n_per_frame=20, sigma_px=0.0, seed=1)
    w = weighted_tan(t["x"], t["y"], t["lon"], t["lat"], (TRUTH.lon_deg, TRUTH.lat_deg))
    x, y = w.all_world2pix(TRUTH.lon_deg, TRUTH.lat_deg, 0)
    assert abs(x - TRUTH.xc) < 1e-6 and abs(y - TRUTH.yc) < 1e-6
    assert abs(w.wcs.crpix[0] - (TRUTH.xc + 1)) < 1e-6


def test_sip_absorbs_distortion_tan_does_not():
    truth = TRUTH.replace(k1=6.0)   # ≈ 4 px at the sensor corners
    t = simulate_star_table(truth, [0.0, 180.0], n_per_frame=60, sigma_px=0.02, seed=5)
    c = tan_comparison(t, (truth.lon_deg, truth.lat_deg))
    assert c.rms["tan"] > 0.2
    assert c.rms["tan_sip3"] < 0.05
    assert c.rms["tan_sip3"] <= c.rms["tan_sip2"] + 1e-9


def _write(tmp_path, table, name):
    p = tmp_path / name
    table.write(p, overwrite=True)
    return str(p)


def test_fit_stars_json_cycle(tmp_path, capsys):
    from zenith_astrometry.cli import main

    t = simulate_star_table(TRUTH, cycle_rotations(4), n_per_frame=25, sigma_px=0.1,
                            outlier_fraction=0.03, frame_sigma_arcsec=0.05, seed=9)
    path = _write(tmp_path, t, "cycle.ecsv")
    assert main(["fit-stars", path, "--width", "2048", "--height", "2048", "--json",
                 "--geodetic", "108", "33"]) == 0
    out = capsys.readouterr().out
    doc = json.loads(out)
    for key in ("n_stars", "rms_px", "parameters", "sigma", "tan", "tan_sip", "rejected"):
        assert key in doc
    p = doc["parameters"]
    for key in ("lon_deg", "lat_deg", "focal_px", "theta_deg", "parity", "xc", "yc"):
        assert key in p
    assert set(doc["sigma"]) == set(p) - {"parity"}
    assert p["parity"] == -1 and doc["rotation_sense"] == -1
    assert abs(p["lat_deg"] - TRUTH.lat_deg) * 3600 < 4 * doc["sigma"]["lat_deg"] * 3600
    assert abs(p["xc"] - TRUTH.xc) < 4 * doc["sigma"]["xc"]
    assert doc["n_stars"] == len(t) - len(doc["rejected"])
    assert {r["index"] for r in doc["rejected"]} >= set(np.nonzero(np.asarray(t["outlier"]))[0])
    assert doc["tan"]["rms_px"] > 0 and doc["tan_sip"]["rms_px"] > 0
    assert doc["tan_fix"]["n_pairs"] >= 2
    assert doc["dov"]["xi_arcsec"] == pytest.approx((p["lat_deg"] - 33) * 3600)
    # rms_px is the per-axis RMS over the accepted stars
    assert 0.07 < doc["rms_px"] < 0.13


def test_fit_stars_one_frame_csv(tmp_path, capsys):
    from zenith_astrometry.cli import main

    t = simulate_star_table(TRUTH.replace(xc=None, yc=None), [0.0], n_per_frame=30,
                            sigma_px=0.1, seed=4)
    t.remove_columns(["frame", "rotation", "tilt_x", "tilt_y"])
    path = _write(tmp_path, t, "one.csv")
    assert main(["fit-stars", path, "--width", "2048", "--height", "2048", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["parameters"]["xc"] == 1023.5 and doc["sigma"]["xc"] == 0.0
    assert doc["pivot_fixed"] is True
    assert doc["tan_fix"] is None
    # without the sensor size one frame has no pivot: a one-line error, exit 2
    assert main(["fit-stars", path]) == 2
    err = capsys.readouterr().err
    assert "width" in err and len(err.strip().splitlines()) == 1
    assert main(["fit-stars", str(tmp_path / "missing.csv")]) == 2
    # text output
    assert main(["fit-stars", path, "--width", "2048", "--height", "2048"]) == 0
    assert "station" in capsys.readouterr().out


def _corr_stars(folder, i):
    """astrometry.net's matched stars of a real frame (1-based field_x/y → 0-based)."""
    import warnings

    from astropy.io import fits
    from astropy.table import Table
    from astropy.units import UnitsWarning
    from astropy.wcs import WCS, FITSFixedWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnitsWarning)      # 'pixels', 'degrees' in the file
        c = Table.read(os.path.join(folder, f"img{i}.corr"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FITSFixedWarning)
        h = fits.getheader(os.path.join(folder, f"img{i}.wcs"))
        w = WCS(h)
    t = Table({"x": np.asarray(c["field_x"], float) - 1.0,
               "y": np.asarray(c["field_y"], float) - 1.0,
               "lon": np.asarray(c["index_ra"], float), "lat": np.asarray(c["index_dec"], float)})
    return t, h, w


@pytest.mark.parametrize("i", [0, 3])
def test_real_frames_against_astrometry_net(real_data, i):
    """Real star-tracker frames (openstartracker) with astrometry.net's TAN-SIP (order 2)
    solutions: astropy's TAN-SIP 2 through our comparison reproduces astrometry.net's
    residual RMS on the same matched stars, and the physical model (a gnomonic camera with
    pivot at the sensor centre) gets the calibrated plate scale and fits like a TAN."""
    from zenith_astrometry.solver import fit_frame

    folder = os.path.join(real_data, "openstartracker")
    t, h, w = _corr_stars(folder, i)
    xa, ya = w.all_world2pix(t["lon"], t["lat"], 0)
    anet = rms_px(t["x"] - xa, t["y"] - ya)
    c = tan_comparison(t, (h["CRVAL1"], h["CRVAL2"]), width=1392, height=1040)
    assert c.rms["tan_sip2"] == pytest.approx(anet, rel=0.02)
    # nested models: a fitted tangent point cannot fit worse than one held at CRVAL
    assert c.rms["tan"] <= c.rms["tan_weighted"] * (1 + 1e-9)
    m0 = CameraModel(lon_deg=h["CRVAL1"], lat_deg=h["CRVAL2"], width=1392, height=1040,
                     pixel_um=6.45, focal_mm=84.3)
    sol = fit_frame(t, m0, robust=False)
    assert sol.model.scale_arcsec == pytest.approx(15.7768, rel=0.005)   # calibration.txt
    assert sol.rms_px < 1.2 * c.rms["tan_weighted"]
