"""Bad-pixel masks and dark frames named in the instrument file are applied when the frame
is read, before any extraction (issue 11)."""

import numpy as np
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
