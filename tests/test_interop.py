"""Source lists from SExtractor and astrometry.net: 1-based FITS pixels → our 0-based ones."""

import numpy as np
import pytest
from astropy.io import fits
from astropy.table import Table
from starfield import render

from zenith_astrometry.exceptions import InputError
from zenith_astrometry.extraction import FLAGS, extract
from zenith_astrometry.interop import read_astrometry_net, read_sextractor, read_sources

STARS_X = np.array([20.0, 61.3, 97.75])
STARS_Y = np.array([30.0, 12.6, 50.25])


@pytest.fixture
def ours():
    img = render((72, 128), STARS_X, STARS_Y, [30000.0, 20000.0, 10000.0],
                 rng=np.random.default_rng(2))
    t = extract(img)
    assert len(t) == 3
    return t


def _same_pixel(a, b, tol=1e-4):
    for xa, ya in zip(a["x"], a["y"]):
        d = np.hypot(b["x"] - xa, b["y"] - ya)
        assert d.min() < tol


def test_xyls_round_trip(tmp_path, ours):
    """A star written 1-based (as astrometry.net does) lands on our 0-based pixel."""
    path = tmp_path / "f.xyls"
    fits.HDUList([fits.PrimaryHDU(), fits.BinTableHDU.from_columns([
        fits.Column("X", "D", array=np.asarray(ours["x"]) + 1.0),
        fits.Column("Y", "D", array=np.asarray(ours["y"]) + 1.0),
        fits.Column("FLUX", "E", array=np.asarray(ours["flux"]))])]).writeto(path)
    back = read_sources(path)
    _same_pixel(ours, back)
    assert back.meta["sigma_known"] is False and np.all(np.isnan(back["sigma_x"]))
    # the true star pixels too (0-based)
    _same_pixel(Table({"x": STARS_X, "y": STARS_Y}), back, tol=0.05)


def test_sextractor_ascii_head(tmp_path, ours):
    lines = ["#   1 NUMBER                 Running object number",
             "#   2 XWIN_IMAGE             Windowed position estimate along x  [pixel]",
             "#   3 YWIN_IMAGE             Windowed position estimate along y  [pixel]",
             "#   4 ERRX2WIN_IMAGE         Variance of windowed pos along x  [pixel**2]",
             "#   5 ERRY2WIN_IMAGE         Variance of windowed pos along y  [pixel**2]",
             "#   6 FLUX_AUTO              Flux within a Kron-like elliptical aperture  [count]",
             "#   7 FLUXERR_AUTO           RMS error for AUTO flux  [count]",
             "#   8 FWHM_IMAGE             FWHM assuming a gaussian core  [pixel]",
             "#   9 FLAGS                  Extraction flags"]
    sflags = [0, 4, 8]
    for i, r in enumerate(ours):
        lines.append(f"{i + 1} {r['x'] + 1:.6f} {r['y'] + 1:.6f} {r['sigma_x']**2:.3e} "
                     f"{r['sigma_y']**2:.3e} {r['flux']:.2f} {r['flux'] / r['snr']:.3f} "
                     f"{r['fwhm']:.3f} {sflags[i]}")
    path = tmp_path / "f.cat"
    path.write_text("\n".join(lines) + "\n")
    back = read_sextractor(path)
    _same_pixel(ours, back)
    assert back.meta["sigma_known"]
    np.testing.assert_allclose(np.sort(back["sigma_x"]), np.sort(ours["sigma_x"]), rtol=1e-3)
    by_number = {int(n): f for n, f in zip(back["number"], back["flags"])}
    assert by_number[2] & FLAGS["saturated"] and by_number[3] & FLAGS["edge"]
    assert read_sources(path)["x"][0] == back["x"][0]


def test_sextractor_fits_ldac(tmp_path, ours):
    imhead = fits.BinTableHDU.from_columns([fits.Column("Field Header Card", "1680A",
                                                        array=["SIMPLE = T"])])
    imhead.name = "LDAC_IMHEAD"
    obj = fits.BinTableHDU.from_columns([
        fits.Column("X_IMAGE", "E", array=np.asarray(ours["x"]) + 1.0),
        fits.Column("Y_IMAGE", "E", array=np.asarray(ours["y"]) + 1.0),
        fits.Column("FLUX_APER", "2E", array=np.stack([ours["flux"], ours["flux"]], 1)),
        fits.Column("FLAGS", "I", array=np.zeros(3, dtype=np.int16))])
    obj.name = "LDAC_OBJECTS"
    path = tmp_path / "f.ldac"
    fits.HDUList([fits.PrimaryHDU(), imhead, obj]).writeto(path)
    back = read_sources(path)
    _same_pixel(ours, back, tol=1e-3)  # float32 columns
    assert back.meta["source"] == "sextractor"


def test_bad_source_files(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        read_sources(tmp_path / "none.axy")
    p = tmp_path / "bad.axy"
    fits.HDUList([fits.PrimaryHDU(), fits.BinTableHDU.from_columns(
        [fits.Column("A", "E", array=[1.0])])]).writeto(p)
    with pytest.raises(InputError, match="X/Y"):
        read_astrometry_net(p)


def test_real_corr_matches_our_extraction(real_data):
    """astrometry.net's matched stars (1-based field_x/y) sit on our 0-based centroids."""
    from zenith_astrometry.frames import read_frame

    for name in ("img0", "img3"):
        corr = read_sources(f"{real_data}/openstartracker/{name}.corr")
        assert "ra" in corr.colnames and corr.meta["source"] == "astrometry.net corr"
        t = extract(read_frame(f"{real_data}/openstartracker/{name}.png"))
        d = np.array([np.hypot(t["x"] - x, t["y"] - y).min()
                      for x, y in zip(corr["x"], corr["y"])])
        # without the 1-pixel shift the offsets would be ≈ √2 px
        d_unshifted = np.array([np.hypot(t["x"] - x - 1, t["y"] - y - 1).min()
                                for x, y in zip(corr["x"], corr["y"])])
        assert np.median(d) < 0.3, d
        assert np.median(d_unshifted) > 1.0


def _ldac_pair(header_cards, xs, ys):
    imhead = fits.Header(header_cards)
    hcol = fits.Column(name="Field Header Card", format=f"{len(imhead.tostring())}A",
                       array=np.array([imhead.tostring()]))
    cols = [fits.Column(name="XWIN_IMAGE", format="D", array=np.asarray(xs, float)),
            fits.Column(name="YWIN_IMAGE", format="D", array=np.asarray(ys, float)),
            fits.Column(name="FLUX_AUTO", format="D", array=np.arange(len(xs), 0, -1.0))]
    return [fits.BinTableHDU.from_columns([hcol], name="LDAC_IMHEAD"),
            fits.BinTableHDU.from_columns(cols, name="LDAC_OBJECTS")]


def test_ldac_with_several_tables_uses_the_frames_own(tmp_path):
    """One LDAC_OBJECTS per image extension: the frame's (by EXTNAME and size) is read,
    --sources-hdu picks one, and without a way to tell them apart: one line listing them."""
    path = tmp_path / "multi.ldac"
    a = _ldac_pair({"EXTNAME": "CCD1", "NAXIS1": 128, "NAXIS2": 72}, [11.0, 21.0], [5.0, 6.0])
    b = _ldac_pair({"EXTNAME": "CCD2", "NAXIS1": 128, "NAXIS2": 72}, [31.0, 41.0, 51.0],
                   [7.0, 8.0, 9.0])
    fits.HDUList([fits.PrimaryHDU(), *a, *b]).writeto(path)
    frame_hdr = fits.Header({"EXTNAME": "CCD2", "NAXIS1": 128, "NAXIS2": 72})
    t = read_sources(path, image_header=frame_hdr)
    assert len(t) == 3 and np.allclose(sorted(t["x"]), [30.0, 40.0, 50.0])  # 1-based → 0
    t1 = read_sources(path, hdu=2)
    assert len(t1) == 2
    with pytest.raises(InputError) as exc:
        read_sources(path)
    msg = str(exc.value)
    assert "\n" not in msg and "--sources-hdu" in msg
    assert "HDU 2" in msg and "HDU 4" in msg and "EXTNAME=CCD1" in msg
    # a frame HDU that matches neither (another size) is not guessed
    with pytest.raises(InputError, match="none is known to belong"):
        read_sources(path, image_header=fits.Header({"EXTNAME": "CCD2", "NAXIS1": 64,
                                                     "NAXIS2": 72}))
    with pytest.raises(InputError, match="not a table"):
        read_sources(path, hdu=0)
    with pytest.raises(InputError, match="no HDU"):
        read_sources(path, hdu=9)
