"""Bad-pixel masks and dark frames named in the instrument file are applied when the frame
is read, before any extraction (issue 11)."""

import os

import numpy as np
import pytest
from astropy.io import fits
from starfield import render

from zenith_astrometry.extraction import extract
from zenith_astrometry.frames import read_frame

SHAPE = (96, 128)
STARS = (np.array([30.0, 70.5, 100.2]), np.array([20.0, 60.0, 40.7]),
         np.array([20000.0, 15000.0, 10000.0]))


def _write(path, data, **hdr):
    fits.PrimaryHDU(np.asarray(data, np.float32), header=fits.Header(hdr)).writeto(path)


def test_bad_pixel_mask_and_dark_frame(tmp_path):
    rng = np.random.default_rng(3)
    img = render(SHAPE, *STARS, sky=100.0, rng=rng)
    hot = [(10, 15), (50, 100), (80, 30), (33, 90)]
    warm = np.zeros(SHAPE)
    for y, x in hot[:2]:          # hot pixels of the sensor: in the dark frame
        warm[y, x] = 4000.0
    for y, x in hot[2:]:          # dead/hot pixels listed in the mask only
        img[y, x] += 8000.0
    _write(tmp_path / "f.fits", img + warm, EXPTIME=10.0)
    _write(tmp_path / "dark.fits", warm * 0.5, EXPTIME=5.0)   # half the exposure
    mask = np.zeros(SHAPE, np.uint8)
    for y, x in hot[2:]:
        mask[y, x] = 1
    _write(tmp_path / "mask.fits", mask)
    plain = extract(read_frame(tmp_path / "f.fits"))
    assert len(plain) >= 3 + len(hot)  # the hot pixels are detected without calibration
    cfg = tmp_path / "cam.toml"
    cfg.write_text('[image]\nbad_pixel_mask = "mask.fits"\ndark = "dark.fits"\n')
    fr = read_frame(tmp_path / "f.fits", str(cfg))
    assert fr.bad_pixels is not None and int(fr.bad_pixels.sum()) == 2
    assert any("dark frame subtracted (scaled by 2" in n for n in fr.notes)
    # calibrated: the hot pixels are gone (the dark's are subtracted scaled to the
    # exposure, the mask's filled from their neighbours), the stars untouched
    for y, x in hot:
        assert abs(fr.data[y, x] - 100.0) < 60.0
    det = extract(fr, mask=fr.bad_pixels)
    assert len(det) == 3
    for x, y in zip(STARS[0], STARS[1]):
        assert np.hypot(det["x"] - x, det["y"] - y).min() < 0.3


def test_calibration_applied_through_the_doors(tmp_path):
    """The sensor's hot pixels in a dark frame and its dead/hot pixels in a mask, named in
    the instrument file: through the stage API and the ``reduce`` door the calibrated frames
    give exactly the detections and the fix of the same frames without those pixels; without
    the instrument file the hot pixels are detected, flagged ``sharp`` and never identified."""
    import json

    from helpers import need_catalogue
    from scipy.spatial import cKDTree

    from zenith_astrometry import simulate, stage
    from zenith_astrometry.cli import main
    from zenith_astrometry.extraction import FLAGS

    need_catalogue()
    sc = simulate.scenario("paper", size=384, positions=2, direction="cw",
                           hot_pixel_fraction=0.0, cosmic_rate_cm2_s=0.0)
    cyc = simulate.simulate_cycle(sc, str(tmp_path / "clean"), seed=2, workers=1,
                                  progress=False)
    rng = np.random.default_rng(9)
    sxy = np.column_stack([cyc.stars["x_mid"], cyc.stars["y_mid"]])
    cand = rng.integers(10, 374, (400, 2))
    cand = cand[cKDTree(sxy).query(cand)[0] > 20][:24]  # (x, y) far from every star
    hot, dead = cand[:16], cand[16:]
    warm = np.zeros((384, 384), np.float32)
    warm[hot[:, 1], hot[:, 0]] = rng.uniform(2000.0, 20000.0, len(hot))
    mask = np.zeros((384, 384), np.uint8)
    mask[dead[:, 1], dead[:, 0]] = 1
    os.makedirs(tmp_path / "hot")
    files = []
    for f in cyc.files:
        with fits.open(f) as hdul:
            data = hdul[0].data.astype(np.float32) + warm
            data[dead[:, 1], dead[:, 0]] += 30000.0
            out = tmp_path / "hot" / os.path.basename(f)
            fits.PrimaryHDU(data, header=hdul[0].header).writeto(out)
            files.append(str(out))
            exptime = hdul[0].header["EXPTIME"]
    _write(tmp_path / "dark.fits", warm, EXPTIME=exptime)
    _write(tmp_path / "mask.fits", mask)
    cfg = tmp_path / "cam.toml"
    cfg.write_text('[image]\nbad_pixel_mask = "mask.fits"\ndark = "dark.fits"\n')
    # the stage API: the calibrated frame's detections are the clean frame's
    clean = stage.prepare_frame(cyc.files[0])
    cal = stage.prepare_frame(files[0], instrument=str(cfg))
    np.testing.assert_allclose(cal.detections["x"], clean.detections["x"], atol=1e-6)
    np.testing.assert_allclose(cal.detections["y"], clean.detections["y"], atol=1e-6)
    raw = stage.prepare_frame(files[0])
    d, _ = cKDTree(cand).query(np.column_stack([raw.detections["x"], raw.detections["y"]]))
    at = d < 0.6
    assert at.sum() >= len(hot)
    assert ((np.asarray(raw.detections["flags"])[at] & FLAGS["sharp"]) != 0).all()
    di, _ = cKDTree(cand).query(np.column_stack([raw.identified["x"], raw.identified["y"]]))
    assert (di > 3).all()
    # the reduce door: the same fix as the clean frames'
    fixes = []
    for name, frs, extra in (("clean", cyc.files, []), ("cal", files, ["--config", str(cfg)])):
        assert main(["reduce", *frs, "--out", str(tmp_path / f"out_{name}"), "--no-progress",
                     "-q", *extra]) == 0
        with open(tmp_path / f"out_{name}" / "fix.json") as fh:
            fixes.append(json.load(fh)["station"])
    for k in ("lat_deg", "lon_deg"):
        assert fixes[1][k] == pytest.approx(fixes[0][k], abs=1e-12)
