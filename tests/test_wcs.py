"""The camera model through astropy's shared WCS API and its TAN-SIP approximation."""

import numpy as np
import pytest
from astropy import units as u
from astropy.coordinates import SkyCoord
from astropy.wcs.wcsapi import HighLevelWCSWrapper

from zenith_astrometry.camera import CameraModel, FrameState
from zenith_astrometry.exceptions import InputError
from zenith_astrometry.wcs import CameraWCS, tan_sip_header

MODEL = CameraModel(lon_deg=108.0, lat_deg=33.0, axis_x_arcsec=60.0, axis_y_arcsec=-30.0,
                    parity=-1, theta0_deg=30.0, width=2048, height=1536, focal_mm=300.0)
DISTORTED = MODEL.replace(k1=0.5, k2=10.0, ppx=1000.0, ppy=780.0)
FRAME = FrameState(rotation_deg=45.0, tilt_x_arcsec=2.0)


def grid(model, n=15):
    x, y = np.meshgrid(np.linspace(0, model.width - 1, n), np.linspace(0, model.height - 1, n))
    return x.ravel(), y.ravel()


def test_ape14_round_trip_earth_fixed():
    w = CameraWCS(MODEL, FRAME)
    x, y = grid(MODEL)
    c = w.pixel_to_world(x, y)
    assert isinstance(c, SkyCoord)
    lon, lat = MODEL.unproject(x, y, FRAME)
    np.testing.assert_allclose(c.spherical.lon.wrap_at(180 * u.deg).deg, lon, atol=1e-10)
    np.testing.assert_allclose(c.spherical.lat.deg, lat, atol=1e-10)
    x2, y2 = w.world_to_pixel(c)
    assert np.max(np.hypot(x2 - x, y2 - y)) < 1e-8
    assert w.world_axis_physical_types == ["pos.earth.lon", "pos.earth.lat"]
    assert w.pixel_shape == (2048, 1536)
    # The wrapper astropy uses for low-level objects agrees with our mixin.
    hl = HighLevelWCSWrapper(w)
    x3, y3 = hl.world_to_pixel(hl.pixel_to_world(x, y))
    assert np.max(np.hypot(x3 - x, y3 - y)) < 1e-8


def test_wcsaxes_plots(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    w = CameraWCS(MODEL, FRAME)
    fig = plt.figure()
    ax = fig.add_subplot(projection=w)
    ax.imshow(np.zeros((MODEL.height, MODEL.width)), origin="lower")
    ax.coords.grid(True)
    out = tmp_path / "wcsaxes.png"
    fig.savefig(out)
    plt.close(fig)
    assert out.stat().st_size > 1000


def test_photutils_sky_aperture_round_trip():
    from photutils.aperture import CircularAperture, SkyCircularAperture

    w = CameraWCS(MODEL, FRAME)
    pix = CircularAperture([(300.0, 400.0), (1500.0, 1000.0)], r=5.0)
    sky = pix.to_sky(w)
    assert isinstance(sky, SkyCircularAperture)
    back = sky.to_pixel(w)
    np.testing.assert_allclose(back.positions, pix.positions, atol=1e-6)
    np.testing.assert_allclose(back.r, 5.0, rtol=1e-3)


@pytest.mark.parametrize("model", [MODEL, DISTORTED])
def test_tan_sip_reproduces_model_within_reported_error(model):
    approx = tan_sip_header(model, FRAME, order=3)
    wcs = approx.wcs
    assert wcs.wcs.ctype[0] == "TLON-TAN-SIP"
    # Tangent point: the model's optical axis, at CRPIX.
    xo, yo = model.optical_axis_pixel()
    lon_t, lat_t = model.tangent_point(FRAME)
    assert abs(wcs.wcs.crval[1] - lat_t) < 1e-9
    assert abs((wcs.wcs.crval[0] - lon_t + 180) % 360 - 180) < 1e-9
    assert abs(wcs.wcs.crpix[0] - 1 - xo) < 1e-6 and abs(wcs.wcs.crpix[1] - 1 - yo) < 1e-6
    rng = np.random.default_rng(5)
    x = rng.uniform(-0.5, model.width - 0.5, 500)
    y = rng.uniform(-0.5, model.height - 0.5, 500)
    a, b = wcs.all_pix2world(x, y, 0)
    lon, lat = model.unproject(x, y, FRAME)
    dlon = (a - lon + 180) % 360 - 180
    sep_px = np.hypot(dlon * np.cos(np.radians(lat)), b - lat) * 3600 / model.scale_arcsec
    assert sep_px.max() <= approx.max_error_px * 1.05 + 1e-9
    # And back: astropy's all_world2pix (iterative) within the reported error.
    xb, yb = wcs.all_world2pix(lon, lat, 0)
    assert np.max(np.hypot(xb - x, yb - y)) <= 2 * approx.max_error_px + 1e-6
    assert approx.header["ZA_SIPER"] == approx.max_error_px


def test_tan_sip_is_exact_without_distortion():
    approx = tan_sip_header(MODEL, FRAME, order=2)
    assert approx.max_error_px < 1e-6
    assert approx.max_error_inverse_px < 1e-6


def test_higher_order_takes_up_distortion():
    e2 = tan_sip_header(DISTORTED, FRAME, order=2).max_error_px
    e3 = tan_sip_header(DISTORTED, FRAME, order=3).max_error_px
    assert e3 < 0.1 * e2


def test_bad_order():
    with pytest.raises(InputError):
        tan_sip_header(MODEL, FRAME, order=1)


def test_reproject_accepts_camera_wcs():
    """reproject resamples an image from one turntable position to another via the model."""
    reproject = pytest.importorskip("reproject")
    small = MODEL.replace(width=64, height=48, focal_mm=20.0)
    w0 = CameraWCS(small, FrameState(rotation_deg=0.0))
    w1 = CameraWCS(small, FrameState(rotation_deg=10.0))
    yy, xx = np.mgrid[0:48, 0:64]
    image = np.exp(-((xx - 30.0) ** 2 + (yy - 20.0) ** 2) / (2 * 2.0**2))
    out, footprint = reproject.reproject_interp((image, w0), w1, shape_out=(48, 64))
    # The star moves where the model says it does.
    lon, lat = small.unproject(30.0, 20.0, FrameState(rotation_deg=0.0))
    xe, ye = small.project(lon, lat, FrameState(rotation_deg=10.0))
    good = np.nan_to_num(out)
    yc, xc = np.unravel_index(np.argmax(good), good.shape)
    assert abs(xc - xe) <= 1 and abs(yc - ye) <= 1
    assert footprint.sum() > 0.5 * footprint.size


def test_icrs_world_with_site_and_time():
    """With a site and an instant the world frame is ICRS, via the apparent-place chain."""
    from astropy.coordinates import EarthLocation
    from astropy.time import Time

    from zenith_astrometry.apparent import earth_fixed_to_icrs, zenith_icrs

    site = EarthLocation.from_geodetic(108.0 * u.deg, 33.0 * u.deg, 400.0 * u.m)
    time = Time("2017-07-20T15:00:00", scale="utc")
    w = CameraWCS(MODEL, FRAME, site=site, time=time)
    assert w.world_axis_physical_types == ["pos.eq.ra", "pos.eq.dec"]
    x, y = grid(MODEL, 7)
    c = w.pixel_to_world(x, y)
    assert c.frame.name == "icrs"
    ra, dec = earth_fixed_to_icrs(*MODEL.unproject(x, y, FRAME), site, time)
    np.testing.assert_allclose(c.ra.deg, ra, atol=1e-10)
    np.testing.assert_allclose(c.dec.deg, dec, atol=1e-10)
    x2, y2 = w.world_to_pixel(c)
    assert np.max(np.hypot(x2 - x, y2 - y)) < 1e-6
    # The zenith of a camera at the geodetic station lies near the image of the pivot.
    ra_z, dec_z = zenith_icrs(site, time)
    xz, yz = w.world_to_pixel(SkyCoord(ra_z * u.deg, dec_z * u.deg))
    assert np.hypot(xz - MODEL.xc, yz - MODEL.yc) < 5.0  # tilt of 2″ only
    # And the ICRS TAN-SIP header reproduces it within its reported error.
    approx = tan_sip_header(MODEL, FRAME, site=site, time=time)
    assert approx.wcs.wcs.ctype[0] == "RA---TAN-SIP"
    a, b = approx.wcs.all_pix2world(x, y, 0)
    sep = SkyCoord(a * u.deg, b * u.deg).separation(c).arcsec / MODEL.scale_arcsec
    assert sep.max() <= approx.max_error_px * 1.05 + 1e-9
    assert approx.max_error_px < 0.01  # differential aberration is nearly linear


def test_icrs_world_undoes_refraction():
    """Refracted model directions map to unrefracted ICRS; the round trip is exact."""
    from astropy.coordinates import EarthLocation
    from astropy.time import Time

    from zenith_astrometry.apparent import earth_fixed_to_icrs, icrs_to_earth_fixed

    site = EarthLocation.from_geodetic(108.0 * u.deg, 33.0 * u.deg, 400.0 * u.m)
    time = Time("2017-07-20T15:00:00", scale="utc")
    refr = {"pressure": 960.0, "temperature": 25.0, "humidity": 0.6, "wavelength": 0.6}
    x, y = grid(MODEL, 5)
    lon, lat = MODEL.unproject(x, y, FRAME)
    ra0, dec0 = earth_fixed_to_icrs(lon, lat, site, time)
    ra1, dec1 = earth_fixed_to_icrs(lon, lat, site, time, refraction=refr)
    shift = SkyCoord(ra0 * u.deg, dec0 * u.deg).separation(SkyCoord(ra1 * u.deg, dec1 * u.deg))
    # Undoing refraction moves directions away from the zenith by ≈ A tan z (≈ 55″ tan z).
    z = np.radians(90.0) - np.arcsin(np.clip(np.sum(
        np.stack([np.cos(np.radians(lat)) * np.cos(np.radians(lon)),
                  np.cos(np.radians(lat)) * np.sin(np.radians(lon)),
                  np.sin(np.radians(lat))], -1) * np.array(
            [np.cos(np.radians(33.0)) * np.cos(np.radians(108.0)),
             np.cos(np.radians(33.0)) * np.sin(np.radians(108.0)),
             np.sin(np.radians(33.0))]), axis=-1), -1, 1))
    ratio = shift.arcsec[z > 0.01] / np.tan(z[z > 0.01])
    assert np.all((ratio > 45.0) & (ratio < 65.0))
    lon2, lat2 = icrs_to_earth_fixed(ra1, dec1, site, time, refraction=refr)
    assert np.max(np.abs((lon2 - lon + 180) % 360 - 180)) * 3600 < 1e-6
    assert np.max(np.abs(lat2 - lat)) * 3600 < 1e-6
    w = CameraWCS(MODEL, FRAME, site=site, time=time, refraction=refr)
    c = w.pixel_to_world(x, y)
    np.testing.assert_allclose(c.dec.deg, dec1, atol=1e-10)
    x2, y2 = w.world_to_pixel(c)
    assert np.max(np.hypot(x2 - x, y2 - y)) < 1e-6
    approx = tan_sip_header(MODEL, FRAME, site=site, time=time, refraction=refr)
    a, b = approx.wcs.all_pix2world(x, y, 0)
    sep = SkyCoord(a * u.deg, b * u.deg).separation(c).arcsec / MODEL.scale_arcsec
    assert sep.max() <= approx.max_error_px * 1.05 + 1e-9
