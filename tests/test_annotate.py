"""FITS annotation: keywords, the model's TAN-SIP WCS, ZA_STARS, ZA_TAN, idempotency."""

import hashlib
import json
import math
import os

import numpy as np
import pytest
from astropy.io import fits
from astropy.wcs import WCS

from zenith_astrometry.annotate import annotate_frame, cycle_summary, write_fix_json
from zenith_astrometry.camera import CameraModel
from zenith_astrometry.exceptions import InputError
from zenith_astrometry.simstars import cycle_rotations, simulate_star_table
from zenith_astrometry.solver import fit_cycle
from zenith_astrometry.tanfit import tan_comparison

NOMINAL = CameraModel(lon_deg=108.0, lat_deg=33.0, width=512, height=384, focal_mm=200.0)
TRUTH = NOMINAL.replace(lon_deg=108.0 + 2 / 3600, lat_deg=33.0 - 1 / 3600, theta0_deg=8.0,
                        xc=257.0, yc=190.0, k1=0.3, parity=-1)


@pytest.fixture(scope="module")
def cycle():
    t = simulate_star_table(TRUTH, cycle_rotations(4, both_senses=False), n_per_frame=40,
                            sigma_px=0.05, outlier_fraction=0.03, seed=12, margin_px=5)
    t["frame"] = [f"f{int(r):03d}.fits" for r in t["rotation"]]
    t["ra_cat"] = t["lon"] + 1.0
    t["dec_cat"] = t["lat"]
    sol = fit_cycle(t, NOMINAL, geodetic=(108.0, 33.0), fit_distortion=True,
                    frame_info={f"f{r:03d}.fits": {"time_utc": f"2017-07-15T15:0{i}:00",
                                                   "file": f"f{r:03d}.fits"}
                                for i, r in enumerate((0, 90, 180, 270))})
    tan = tan_comparison(t, (108.0, 33.0), exclude=np.asarray(sol.residuals["rejected"]))
    return t, sol, tan


def _sha(path):
    with open(path, "rb") as fh:
        return hashlib.sha256(fh.read()).hexdigest()


def _frame_file(path):
    hdr = fits.Header()
    hdr["OBJECT"] = "zenith"
    hdr["CTYPE1"], hdr["CTYPE2"] = "RA---TAN", "DEC--TAN"   # an old WCS to be replaced
    hdr["CRVAL1"], hdr["CRVAL2"] = 10.0, 20.0
    fits.PrimaryHDU(np.zeros((384, 512), dtype=np.uint16), header=hdr).writeto(path)
    return path


def test_annotation_content(tmp_path, cycle):
    t, sol, tan = cycle
    src = _frame_file(str(tmp_path / "f090.fits"))
    digest = _sha(src)
    out = str(tmp_path / "out" / "f090.fits")
    info = annotate_frame(src, out, sol, "f090.fits", tan=tan,
                          provenance={"catalog_release": "test", "apparent_frame": "itrs"})
    assert _sha(src) == digest   # input untouched
    with fits.open(out) as h:
        names = [x.name for x in h]
        assert names == ["PRIMARY", "ZA_STARS", "ZA_TAN"]
        p = h[0].header
        st = sol.station()
        assert p["ZA_LAT"] == pytest.approx(st["lat_deg"])
        assert p["ZA_LON"] == pytest.approx(st["lon_deg"])
        assert p["ZA_ELON"] == pytest.approx(st["sigma_lon_arcsec"])
        assert p["ZA_XI"] == pytest.approx(sol.dov()["xi_arcsec"])
        fr = sol.frames[[f.key for f in sol.frames].index("f090.fits")]
        assert p["ZA_NSTAR"] == fr.n_stars and p["ZA_NREJ"] == fr.n_rejected
        assert p["ZA_RMS"] == pytest.approx(fr.rms_px)
        assert p["ZA_PARIT"] == -1 and p["ZA_K1"] == pytest.approx(sol.model.k1)
        assert p["ZA_CAT"] == "test" and p["ZA_VERS"]
        assert p["OBJECT"] == "zenith"
        assert p["CTYPE1"] == "TLON-TAN-SIP"          # the old WCS is gone
        stars = h["ZA_STARS"].data
        sel = np.asarray(t["frame"]) == "f090.fits"
        assert len(stars) == sel.sum()
        np.testing.assert_allclose(stars["x"], np.asarray(t["x"])[sel])
        assert stars["rejected"].sum() == fr.n_rejected
        np.testing.assert_allclose(stars["ra_cat"], np.asarray(t["ra_cat"])[sel])
        assert h["ZA_TAN"].header["ZA_TRMS"] > 0
        assert WCS(h["ZA_TAN"].header, naxis=2).wcs.ctype[0] == "TLON-TAN"
        assert "tan_sip3" in list(h["ZA_TAN"].data["fit"])
        # the written WCS maps the matched stars to within the stated approximation error
        w = WCS(p)
        xm, ym = stars["x_model"], stars["y_model"]
        lon, lat = w.all_pix2world(xm, ym, 0)
        sep = np.hypot((lon - stars["lon"]) * math.cos(math.radians(33.0)),
                       lat - stars["lat"]) * 3600 / sol.model.scale_arcsec
        assert np.max(sep) <= p["ZA_SIPER"] * 1.05 + 1e-6
        assert info["sip_max_error_px"] == p["ZA_SIPER"]
        assert p["ZA_SIPER"] < 0.05


def test_reannotation_is_idempotent(tmp_path, cycle):
    _, sol, tan = cycle
    src = _frame_file(str(tmp_path / "f000.fits"))
    a = str(tmp_path / "a" / "f000.fits")
    b = str(tmp_path / "b" / "f000.fits")
    annotate_frame(src, a, sol, "f000.fits", tan=tan)
    annotate_frame(a, b, sol, "f000.fits", tan=tan)      # annotate the annotated file
    with fits.open(a) as ha, fits.open(b) as hb:
        assert [x.name for x in ha] == [x.name for x in hb]
        for xa, xb in zip(ha, hb):
            ka, kb = list(xa.header.keys()), list(xb.header.keys())
            assert sorted(ka) == sorted(kb)
            assert len(ka) == len(set(ka) - {"COMMENT", "HISTORY", ""}) + sum(
                k in ("COMMENT", "HISTORY", "") for k in ka)
            for k in set(ka) - {"COMMENT", "HISTORY", ""}:
                assert xa.header[k] == xb.header[k], k
            assert str(xa.header.get("COMMENT", "")) == str(xb.header.get("COMMENT", ""))
    with pytest.raises(InputError, match="overwrite"):
        annotate_frame(a, a, sol, "f000.fits")


def test_fix_json(tmp_path, cycle):
    _, sol, tan = cycle
    path = str(tmp_path / "fix.json")
    write_fix_json(path, sol, tan=tan, skipped=[{"file": "bad.fits", "reason": "unreadable"}],
                   provenance={"catalog_release": "x", "iers_table_version": "y",
                               "apparent_frame": "itrs"})
    with open(path) as fh:
        doc = json.load(fh)
    for key in ("station", "dov", "parameters", "frames", "tan_fix", "time_utc", "covariance",
                "rejected", "provenance", "skipped"):
        assert key in doc
    s = doc["station"]
    assert set(s) >= {"lat_deg", "lon_deg", "sigma_lat_arcsec", "sigma_lon_arcsec"}
    assert set(doc["dov"]) >= {"xi_arcsec", "eta_arcsec", "sigma_xi_arcsec", "sigma_eta_arcsec"}
    assert all({"file", "n_stars", "rms_px"} <= set(f) for f in doc["frames"])
    assert doc["frames"][0]["file"] == "f000.fits"
    assert doc["time_utc"]["mean"].startswith("2017-07-15T15:01:30")
    c = np.array(doc["covariance"]["station"]["matrix"])
    assert math.sqrt(c[0, 0]) == pytest.approx(s["sigma_lat_arcsec"])
    assert math.sqrt(c[1, 1]) == pytest.approx(s["sigma_lon_arcsec"])
    assert doc["provenance"]["software_version"]
    assert doc["skipped"][0]["file"] == "bad.fits"
    assert doc["tan_fix"]["n_pairs"] == 2
    assert cycle_summary(sol)["tan_fix"] is None
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".tmp-")]


def test_non_fits_input_becomes_primary_image(tmp_path, cycle):
    _, sol, _ = cycle
    img = np.arange(384 * 512, dtype=np.float32).reshape(384, 512)
    out = str(tmp_path / "f180.fits")
    annotate_frame(None, out, sol, "f180.fits", data=img)
    with fits.open(out) as h:
        np.testing.assert_array_equal(h[0].data, img)
        assert h[0].header["ZA_FRAME"] == "f180.fits"
        assert [x.name for x in h] == ["PRIMARY", "ZA_STARS"]
    with pytest.raises(InputError, match="not part"):
        annotate_frame(None, out, sol, "nope", data=img)
