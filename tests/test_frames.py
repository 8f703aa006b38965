"""Reading frames: pixel types, header conventions, time scales, instrument files."""

import numpy as np
import pytest
from astropy import units as u
from astropy.coordinates import EarthLocation
from astropy.io import fits
from astropy.time import Time
from PIL import Image

from zenith_astrometry.exceptions import InputError
from zenith_astrometry.frames import read_frame

PIX = np.array([[0, 1, 2, 3], [100, 200, 300, 400], [1000, 2000, 30000, 65535]] * 6)


def _write(tmp_path, name, hdus):
    path = tmp_path / name
    fits.HDUList(hdus).writeto(path)
    return path


@pytest.mark.parametrize("bitpix", [8, 16, 32, -32, -64])
def test_bitpix_with_bzero_bscale(tmp_path, bitpix):
    """Each BITPIX reads back as the physical values (BZERO/BSCALE applied)."""
    if bitpix == 8:
        phys = (PIX % 256).astype(float)
        hdu = fits.PrimaryHDU(phys.astype(np.uint8))
    elif bitpix == 16:
        # unsigned 16-bit: stored as int16 with BZERO = 32768
        phys = PIX.astype(float)
        hdu = fits.PrimaryHDU(PIX.astype(np.uint16))
    elif bitpix == 32:
        # scaled integers: physical = 2.5 * stored - 1000
        stored = (PIX * 7).astype(np.int32)
        hdu = fits.PrimaryHDU(stored)
        hdu.header["BSCALE"] = 2.5
        hdu.header["BZERO"] = -1000.0
        phys = stored * 2.5 - 1000.0
    else:
        phys = PIX.astype(float) + 0.25
        hdu = fits.PrimaryHDU(phys.astype(np.float32 if bitpix == -32 else np.float64))
    path = _write(tmp_path, f"b{bitpix}.fits", [hdu])
    assert fits.getheader(path)["BITPIX"] == bitpix
    fr = read_frame(path)
    # float32 where it holds the values exactly (≤ 16-bit integers, float32 files)
    assert fr.data.dtype == (np.float32 if bitpix in (8, 16, -32) else np.float64)
    assert fr.data.shape == PIX.shape
    if bitpix in (8, 16, -32, -64):
        np.testing.assert_array_equal(fr.data, phys)
    else:
        np.testing.assert_allclose(fr.data, phys, rtol=1e-6)
    if bitpix == 16:
        assert fits.getheader(path)["BZERO"] == 32768
        assert fr.saturation == 65535.0
        assert fr.saturated.sum() == (PIX == 65535).sum()
    if bitpix == 8:
        assert fr.saturation == 255.0


def test_first_image_hdu_and_named_hdu(tmp_path):
    prim = fits.PrimaryHDU()
    prim.header["FOCALLEN"] = 600.0
    a = fits.ImageHDU(np.ones((20, 30)), name="SCI")
    b = fits.ImageHDU(np.full((20, 30), 7.0), name="OTHER")
    path = _write(tmp_path, "mef.fits", [prim, fits.BinTableHDU.from_columns(
        [fits.Column("a", "E", array=[1.0])]), a, b])
    fr = read_frame(path)
    assert np.all(fr.data == 1.0)
    assert fr.focal_mm == 600.0  # inherited from the primary header
    assert np.all(read_frame(path, hdu="OTHER").data == 7.0)
    with pytest.raises(InputError, match="no HDU"):
        read_frame(path, hdu="NOPE")


def _frame_with(tmp_path, **cards):
    hdu = fits.PrimaryHDU(np.zeros((20, 20), dtype=np.float32))
    for k, v in cards.items():
        hdu.header[k.replace("_", "-")] = v
    return _write(tmp_path, "h.fits", [hdu])


def test_time_start_plus_half_exposure(tmp_path):
    path = _frame_with(tmp_path, DATE_OBS="2024-03-01T22:10:00.000", EXPTIME=0.8)
    fr = read_frame(path)
    assert fr.time.scale == "utc"
    assert abs((fr.time - Time("2024-03-01T22:10:00.4", scale="utc")).sec) < 1e-6


def test_date_avg_wins(tmp_path):
    path = _frame_with(tmp_path, DATE_OBS="2024-03-01T22:10:00", EXPTIME=10.0,
                       DATE_AVG="2024-03-01T22:10:03.25")
    fr = read_frame(path)
    assert abs((fr.time - Time("2024-03-01T22:10:03.25", scale="utc")).sec) < 1e-6


@pytest.mark.parametrize("timesys, offset_s", [
    ("UTC", 0.0),
    ("TAI", -37.0),        # UTC = TAI − 37 s since 2017
    ("GPS", -18.0),        # UTC = GPS − 18 s since 2017 (GPS = TAI − 19 s)
    ("TT", -69.184),       # UTC = TT − 32.184 s − 37 s
])
def test_timesys_converted_to_utc(tmp_path, timesys, offset_s):
    path = _frame_with(tmp_path, DATE_AVG="2024-03-01T22:10:00.000", TIMESYS=timesys)
    fr = read_frame(path)
    expected = Time("2024-03-01T22:10:00.000", scale="utc")
    # compare the UTC strings: the labelled instant minus the fixed offset
    assert abs((fr.time - expected).sec - offset_s) < 1e-6
    assert fr.timesys == timesys


def test_bad_timesys_is_an_input_error(tmp_path):
    path = _frame_with(tmp_path, DATE_AVG="2024-03-01T22:10:00", TIMESYS="LOCAL")
    with pytest.raises(InputError, match="TIMESYS"):
        read_frame(path)


def test_site_keywords(tmp_path):
    path = _frame_with(tmp_path, OBSGEO_B=52.38, OBSGEO_L=9.71, OBSGEO_H=105.0)
    site = read_frame(path).site
    assert abs(site.lat.deg - 52.38) < 1e-9 and abs(site.lon.deg - 9.71) < 1e-9
    assert abs(site.height.to_value(u.m) - 105.0) < 1e-6
    path2 = tmp_path / "s2.fits"
    hdu = fits.PrimaryHDU(np.zeros((20, 20)))
    hdu.header["SITELAT"] = "+52 22 48"
    hdu.header["SITELONG"] = "9 42 36"
    hdu.header["SITEELEV"] = 105.0
    hdu.writeto(path2)
    site2 = read_frame(path2).site
    assert abs(site2.lat.deg - (52 + 22 / 60 + 48 / 3600)) < 1e-9
    assert abs(site2.lon.deg - (9 + 42 / 60 + 36 / 3600)) < 1e-9
    # geocentric OBSGEO-X/Y/Z round-trips
    loc = EarthLocation.from_geodetic(-70.7 * u.deg, -30.2 * u.deg, 2200 * u.m)
    path3 = tmp_path / "s3.fits"
    hdu = fits.PrimaryHDU(np.zeros((20, 20)))
    for k, v in zip("XYZ", loc.to_value(u.m)):
        hdu.header[f"OBSGEO-{k}"] = float(v)
    hdu.writeto(path3)
    site3 = read_frame(path3).site
    assert abs(site3.lon.deg + 70.7) < 1e-8 and abs(site3.lat.deg + 30.2) < 1e-8


def test_optics_tilt_meteo(tmp_path):
    path = _frame_with(tmp_path, FOCALLEN=600.0, XPIXSZ=9.0, YPIXSZ=9.0, ROTANGLE=45.0,
                       TILTX=1.5, TILTY=-2.0, PRESSURE=0.0, AMBTEMP=5.0, RELHUM=60.0)
    fr = read_frame(path)
    assert fr.focal_mm == 600.0 and fr.pixel_um == (9.0, 9.0)
    assert abs(fr.scale_arcsec - 3.0939) < 1e-3  # 9 µm / 600 mm
    assert fr.rotation_deg == 45.0
    assert fr.has_tiltmeter and (fr.tilt_x_arcsec, fr.tilt_y_arcsec) == (1.5, -2.0)
    assert fr.pressure_hpa == 0.0 and not fr.refraction_on
    assert fr.humidity == pytest.approx(0.6)


def test_missing_tiltmeter_is_none_and_said(tmp_path):
    fr = read_frame(_frame_with(tmp_path, FOCALLEN=600.0))
    assert fr.tilt_x_arcsec is None and not fr.has_tiltmeter
    assert any("no tiltmeter" in n for n in fr.notes)
    assert fr.refraction_on and fr.time is None and fr.site is None


def test_instrument_file_maps_keywords_and_tiltmeter(tmp_path):
    path = _frame_with(tmp_path, MYTIME="2024-03-01T22:10:00", SHUTTER=2.0, TX=10.0, TY=0.0)
    toml = tmp_path / "inst.toml"
    toml.write_text(
        '[keywords]\ndate_obs = "MYTIME"\nexptime = "SHUTTER"\n'
        'tilt_x_arcsec = "TX"\ntilt_y_arcsec = "TY"\n'
        "[defaults]\nfocal_mm = 600.0\npixel_x_um = 9.0\ntime_offset_s = 0.05\n"
        "site_lat = 33.0\nsite_lon = 108.0\nsite_height = 400.0\n"
        "[tiltmeter]\nsign_x = -1\nrotation_deg = 90.0\nzero_x_arcsec = 2.0\n")
    fr = read_frame(path, toml)
    assert abs((fr.time - Time("2024-03-01T22:10:01.05", scale="utc")).sec) < 1e-6
    assert fr.focal_mm == 600.0 and fr.pixel_um == (9.0, 9.0)
    assert abs(fr.site.lat.deg - 33.0) < 1e-9
    # TX = 10 → minus zero 2 → sign −1 → −8 along the tiltmeter x; rotated by 90° → sensor +y
    assert fr.tilt_x_arcsec == pytest.approx(0.0, abs=1e-12)
    assert fr.tilt_y_arcsec == pytest.approx(-8.0)
    bad = tmp_path / "bad.toml"
    bad.write_text("[keywords]\nnot_a_field = 'X'\n")
    with pytest.raises(InputError, match="unknown key"):
        read_frame(path, bad)


def test_png_rgba_sum_and_16bit_tiff(tmp_path):
    rgb = np.zeros((10, 12, 4), dtype=np.uint8)
    rgb[..., 0], rgb[..., 1], rgb[..., 2], rgb[..., 3] = 10, 20, 30, 255
    rgb[2, 3, 1] = 255
    Image.fromarray(rgb, "RGBA").save(tmp_path / "f.png")
    fr = read_frame(tmp_path / "f.png")
    assert fr.data.shape == (10, 12)
    assert fr.data[0, 0] == 60.0  # R + G + B, alpha dropped
    assert fr.saturated[2, 3] and fr.saturated.sum() == 1
    assert read_frame(tmp_path / "f.png", channel=1).data[0, 0] == 20.0
    arr = (np.arange(10 * 12, dtype=np.uint16).reshape(10, 12) * 500)
    Image.fromarray(arr).save(tmp_path / "f.tiff")
    fr = read_frame(tmp_path / "f.tiff", focal_mm=50.0)
    np.testing.assert_array_equal(fr.data, arr.astype(float))
    assert fr.saturation == 65535.0 and fr.focal_mm == 50.0


def test_missing_file_is_input_error(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        read_frame(tmp_path / "nope.fits")


def test_real_frames_read(real_data):
    fr = read_frame(f"{real_data}/tetra3/2019-07-29T204726_Alt40_Azi45_Try1.tiff")
    assert fr.data.shape == (768, 1024) and fr.saturation == 65535.0
    fr = read_frame(f"{real_data}/openstartracker/img0.png")
    # an 8-bit RGB frame, its channels summed: the sum saturates at 3 × 255
    assert fr.data.shape == (1040, 1392) and fr.saturation == 765.0
    assert fr.data.max() <= fr.saturation and fr.quantisation_var == pytest.approx(3 / 12)


@pytest.mark.parametrize("channel, level, quant", [
    (None, 765.0, 3 / 12), ("sum", 765.0, 3 / 12), ("mean", 255.0, 1 / 36), (1, 255.0, 1 / 12)])
def test_rgb_saturation_level_and_rounding(tmp_path, channel, level, quant):
    """Colour channels combined: the saturation level is that of the combined values (a
    sum reaches 3 × 255), every pixel with a channel at 255 is flagged, and the rounding
    variance is 1/12 per channel, summed or averaged with them."""
    from PIL import Image

    rgb = np.zeros((20, 30, 3), dtype=np.uint8)
    rgb[..., 0] = 100
    rgb[5, 7] = (255, 10, 10)         # one channel saturated: the sum is only 275
    rgb[9, 9] = (255, 255, 255)
    path = tmp_path / "rgb.png"
    Image.fromarray(rgb).save(path)
    fr = read_frame(path, channel=channel)
    assert fr.saturation == level
    assert fr.quantisation_var == pytest.approx(quant)
    assert fr.saturated[5, 7] and fr.saturated[9, 9] and fr.saturated.sum() == 2
    assert fr.data.max() <= fr.saturation


def _int_hdu(kind, data, extension):
    cls = fits.ImageHDU if extension else fits.PrimaryHDU
    if kind == "int8":   # signed bytes: stored as uint8 with BZERO = -128
        hdu = cls(data.astype(np.int8))
    elif kind == "blank":   # BLANK with scaling: astropy makes those pixels NaN
        hdu = cls((data - 32768).astype(np.int16))
        hdu.header["BZERO"] = 100
        hdu.header["BLANK"] = -32768
    elif kind == "bscale":
        hdu = cls(data.astype(np.int16))
        hdu.header["BSCALE"] = 2.0
    else:
        hdu = cls(data.astype(kind))
    return [fits.PrimaryHDU(), hdu] if extension else [hdu]


@pytest.mark.parametrize("extension", [False, True])
@pytest.mark.parametrize("kind", ["uint16", "int16", "uint8", "int8", "blank", "bscale"])
def test_own_integer_conversion_equals_astropys_scaled_read(tmp_path, kind, extension):
    """The reader converts plain 8/16-bit integer images itself (one pass from the stored
    integers): the same float32 values, header, saturation level and mask as astropy's
    scaled read (BZERO applied by astropy); images it does not convert (BLANK, BSCALE ≠ 1,
    signed bytes, whose header astropy rewrites, tile-compressed) go through astropy's
    scaling and read the same."""
    from zenith_astrometry import frames

    rng = np.random.default_rng(3)
    lo, hi = {"uint16": (0, 65536), "int16": (-32768, 32768), "uint8": (0, 256),
              "int8": (-128, 128), "blank": (0, 65536), "bscale": (-32768, 32768)}[kind]
    data = rng.integers(lo, hi, size=(40, 50))
    data[0, :3] = [lo, hi - 1, hi - 1]          # the extremes, saturated pixels
    path = _write(tmp_path, f"{kind}.fits", _int_hdu(kind, data, extension))
    own = frames._read_fits_checked(str(path), None, None)
    ref = frames._open_fits(str(path), None, None, unscaled=False)
    assert own[5] is (kind not in ("blank", "bscale", "int8"))   # which path read it
    np.testing.assert_array_equal(own[0], ref[0])
    assert own[0].dtype == ref[0].dtype == np.float32
    assert list(own[1].items()) == list(ref[1].items())
    assert own[2] == ref[2]                     # saturation level
    np.testing.assert_array_equal(own[3], ref[3])
    assert own[4] == ref[4]
    # against the values astropy's own reader gives
    phys = fits.getdata(path, ext=1 if extension else 0).astype(np.float64)
    np.testing.assert_array_equal(own[0], phys)
    if kind == "blank":
        assert np.isnan(own[0]).sum() == (data == 0).sum() > 0
    elif own[5]:    # (astropy's scaled reads rewrite the header: the level from it, as before)
        assert own[3].sum() == (phys == own[2]).sum() >= 2
    fr = read_frame(path)
    if kind == "blank":         # the non-finite pixels are still found and replaced
        assert np.all(np.isfinite(fr.data))
    else:
        np.testing.assert_array_equal(fr.data, phys)


def test_compressed_frame_reads_as_astropy(tmp_path):
    """A tile-compressed 16-bit frame (``.fz``) goes through astropy's reader."""
    from zenith_astrometry import frames

    data = np.random.default_rng(4).integers(0, 65536, size=(64, 64)).astype(np.uint16)
    path = tmp_path / "c.fits.fz"
    fits.HDUList([fits.PrimaryHDU(), fits.CompImageHDU(data)]).writeto(path)
    own = frames._read_fits_checked(str(path), None, None)
    assert own[5] is False
    np.testing.assert_array_equal(own[0], data.astype(np.float32))
    assert own[2] == 65535.0
