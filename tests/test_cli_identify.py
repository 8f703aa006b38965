"""The identify command: one JSON document, documented keys, one-line errors."""

import json
import math

import numpy as np
import pytest
from astropy.io import fits

from zenith_astrometry.cli import main


def _documented_keys():
    import os
    import re

    here = os.path.dirname(os.path.abspath(__file__))
    with open(os.path.join(here, "..", "docs", "cli.md")) as fh:
        text = fh.read()
    sec = text.split("## identify", 1)[1].split("\n## ", 1)[0]
    return set(re.findall(r"^\| `([a-z_]+)` \|", sec, flags=re.M))


def test_identify_json_on_synthetic_frame(tmp_path, capsys):
    from starfield import render
    from test_identify import SHAPE, sky_catalog, true_wcs

    rng = np.random.default_rng(21)
    cat = sky_catalog(120.0, 40.0, 8.0, 4000, rng)
    w = true_wcs(120.0, 40.0, 20.0, 33.0, -1)
    x, y = w.wcs_world2pix(cat["ra"], cat["dec"], 0)
    on = np.flatnonzero((x > 3) & (x < SHAPE[1] - 4) & (y > 3) & (y < SHAPE[0] - 4))[:40]
    img = render(SHAPE, x[on], y[on], 10 ** (-0.4 * (np.asarray(cat["mag"][on]) - 17.0)),
                 sigma=1.2, rng=rng)
    frame = tmp_path / "f.fits"
    fits.PrimaryHDU(img.astype(np.float32)).writeto(frame)
    # a store-less run: give the catalogue through a monkeypatched cone
    import zenith_astrometry.identify as ident

    orig = ident._catalog_cone
    ident._catalog_cone = lambda *a, **k: cat
    try:
        rc = main(["identify", str(frame), "--radec", "120.3,40.2", "--scale", "20.4",
                   "--wcs-out", str(tmp_path / "fit.wcs"), "--plot",
                   str(tmp_path / "id.png"), "--json"])
    finally:
        ident._catalog_cone = orig
    assert rc == 0
    out = capsys.readouterr().out
    doc = json.loads(out)
    for k in ("frame", "n_detected", "n_matched", "stars"):
        assert k in doc
    assert set(doc) <= _documented_keys()
    assert doc["n_matched"] >= 30
    s = next(s for s in doc["stars"] if s["catalog_id"] is not None)
    for k in ("x", "y", "sigma_x", "sigma_y", "flux", "flags", "catalog_id", "ra_deg",
              "dec_deg"):
        assert k in s
    assert isinstance(s["catalog_id"], str)
    assert doc["wcs"]["parity"] == -1
    # the written WCS reproduces the reported solution; no temporary files are left
    import warnings

    from astropy.wcs import WCS, FITSFixedWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FITSFixedWarning)  # a header-only file (NAXIS = 0)
        wfit = WCS(fits.getheader(tmp_path / "fit.wcs"))
    ra, dec = wfit.all_pix2world(s["x"], s["y"], 0)
    assert abs(float(ra) - s["ra_deg"]) < 2e-3 and abs(float(dec) - s["dec_deg"]) < 2e-3
    assert (tmp_path / "id.png").stat().st_size > 10000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.fits", "fit.wcs", "id.png"]


def test_identify_error_is_one_line(tmp_path, capsys):
    frame = tmp_path / "flat.fits"
    fits.PrimaryHDU(np.random.default_rng(1).normal(100, 5, (64, 64))).writeto(frame)
    rc = main(["identify", str(frame), "--json"])
    assert rc == 2
    err = capsys.readouterr()
    line = err.err.strip().splitlines()[-1]           # the last line (INFO lines may precede)
    assert line.startswith("zenith-astrometry identify: error:")
    assert err.err.count(": error:") == 1 and "Traceback" not in err.err
    assert json.loads(err.out) == {"error": line, "command": "identify"}
    with pytest.raises(SystemExit):
        main(["identify", str(frame), "--radec", "1,2", "--wcs-hint", "x.wcs"])


def test_identify_zenith_camera_frame_from_its_header(tmp_path, capsys):
    """A FITS frame with DATE-OBS/EXPTIME, OBSGEO-*, FOCALLEN, XPIXSZ, ROTANGLE identifies
    with no start option (site + time + nominal camera), the rotation unknown."""
    import astropy.units as u
    from astropy.coordinates import EarthLocation
    from astropy.time import Time
    from starfield import render
    from test_identify import SHAPE, sky_catalog

    import zenith_astrometry.identify as ident
    from zenith_astrometry.apparent import apparent_places, zenith_icrs
    from zenith_astrometry.camera import CameraModel, FrameState

    site = EarthLocation.from_geodetic(108.9 * u.deg, 34.2 * u.deg, 400 * u.m)
    start = Time("2024-03-01T15:10:00", scale="utc")
    mid = start + 0.25 * u.s
    zra, zdec = zenith_icrs(site, mid)
    rng = np.random.default_rng(31)
    cat = sky_catalog(zra, zdec, 4.0, 2500, rng)
    truth = CameraModel(lon_deg=108.9, lat_deg=34.2, focal_mm=200.0, pixel_um=20.0,
                        width=SHAPE[1], height=SHAPE[0], theta0_deg=-70.0)
    app = apparent_places(cat, site, mid)
    x, y = truth.project(np.asarray(app["lon"]), np.asarray(app["lat"]),
                         FrameState(rotation_deg=90.0))
    on = np.flatnonzero((x > 3) & (x < SHAPE[1] - 4) & (y > 3) & (y < SHAPE[0] - 4))[:40]
    img = render(SHAPE, x[on], y[on], 10 ** (-0.4 * (np.asarray(cat["mag"][on]) - 17.0)),
                 sigma=1.2, rng=rng)
    hdu = fits.PrimaryHDU(img.astype(np.float32))
    h = hdu.header
    h["DATE-OBS"], h["EXPTIME"], h["TIMESYS"] = start.isot, 0.5, "UTC"
    h["OBSGEO-B"], h["OBSGEO-L"], h["OBSGEO-H"] = 34.2, 108.9, 400.0
    h["FOCALLEN"], h["XPIXSZ"], h["YPIXSZ"], h["ROTANGLE"] = 200.0, 20.0, 20.0, 90.0
    frame = tmp_path / "dzc.fits"
    hdu.writeto(frame)
    orig = ident._catalog_cone
    ident._catalog_cone = lambda *a, **k: cat
    try:
        rc = main(["identify", str(frame), "--json"])
    finally:
        ident._catalog_cone = orig
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["start"] == "site" and doc["tiltmeter"] is False
    assert doc["time_utc"].startswith("2024-03-01T15:10:00.25")
    assert doc["n_matched"] >= 30
    truth_ids = {str(cat["id"][k]): (x[k], y[k]) for k in on}
    for s in doc["stars"]:
        if s["catalog_id"] is not None:
            tx, ty = truth_ids[s["catalog_id"]]
            assert abs(s["x"] - tx) < 0.5 and abs(s["y"] - ty) < 0.5


def test_identify_uses_the_frames_own_wcs_and_reports_the_decision(tmp_path, capsys):
    """A frame carrying a (rough) celestial WCS identifies with no start option; the JSON
    holds the decision; a wrong field is refused with one line (and the JSON error)."""
    from starfield import render
    from test_identify import SHAPE, sky_catalog, true_wcs

    import zenith_astrometry.identify as ident

    rng = np.random.default_rng(22)
    cat = sky_catalog(60.0, -20.0, 8.0, 4000, rng)
    w = true_wcs(60.0, -20.0, 20.0, 120.0, 1)
    x, y = w.wcs_world2pix(cat["ra"], cat["dec"], 0)
    on = np.flatnonzero((x > 3) & (x < SHAPE[1] - 4) & (y > 3) & (y < SHAPE[0] - 4))[:40]
    img = render(SHAPE, x[on], y[on], 10 ** (-0.4 * (np.asarray(cat["mag"][on]) - 17.0)),
                 sigma=1.2, rng=rng)
    rough = true_wcs(60.2, -20.1, 20.0 * 1.02, 121.5, 1)
    hdu = fits.PrimaryHDU(img.astype(np.float32), header=rough.to_header())
    frame = tmp_path / "wcs.fits"
    hdu.writeto(frame)
    orig = ident._catalog_cone
    ident._catalog_cone = lambda *a, **k: cat
    try:
        assert main(["identify", str(frame), "--json"]) == 0
        doc = json.loads(capsys.readouterr().out)
        assert doc["start"] == "wcs"
        d = doc["decision"]
        assert d["accepted"] is True and d["log_odds"] >= d["threshold"]
        assert d["threshold"] == pytest.approx(math.log(1e9) + math.log(d["trials"])
                                               + math.log(d["n_stages"]))
        assert set(doc) <= _documented_keys()
        other = sky_catalog(250.0, 50.0, 8.0, 4000, rng)
        ident._catalog_cone = lambda *a, **k: other
        rc = main(["identify", str(frame), "--radec", "250,50", "--scale", "20", "--json"])
    finally:
        ident._catalog_cone = orig
    assert rc == 2
    err = capsys.readouterr()
    line = err.err.strip().splitlines()[-1]
    assert "no identification" in line or "no star triangle" in line or \
        "no consistent" in line
    assert json.loads(err.out)["command"] == "identify"
    assert main(["identify", str(frame), "--radius", "5"]) == 2
    assert "--radius needs --radec" in capsys.readouterr().err


@pytest.mark.parametrize("flag,target,words", [
    ("--wcs-out", "folder", "is a folder"),
    ("--wcs-out", "missing/fit.wcs", "does not exist"),
    ("--plot", "folder", "is a folder"),
    ("--plot", "missing/id.png", "does not exist"),
    ("--wcs-out", "f.fits", "is an input"),
])
def test_identify_output_paths_checked_before_any_computation(tmp_path, capsys, monkeypatch,
                                                              flag, target, words):
    """A bad --wcs-out / --plot path: one error line, exit 2, the JSON error object, and
    nothing computed (the frame is not even read) and nothing written."""
    import zenith_astrometry.frames as frames

    frame = tmp_path / "f.fits"
    fits.PrimaryHDU(np.zeros((16, 16), np.float32)).writeto(frame)
    (tmp_path / "folder").mkdir()
    before = frame.read_bytes()

    def no_read(*a, **k):
        raise AssertionError("the frame was read before the output path was checked")

    monkeypatch.setattr(frames, "read_frame", no_read)
    rc = main(["identify", str(frame), "--radec", "10,20", "--scale", "20", flag,
               str(tmp_path / target), "--json"])
    assert rc == 2
    err = capsys.readouterr()
    assert err.err.count(": error:") == 1 and "Traceback" not in err.err
    line = err.err.strip().splitlines()[-1]
    assert flag in line and words in line
    assert json.loads(err.out) == {"error": line, "command": "identify"}
    assert frame.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.fits", "folder"]
