"""The camera model: identities, physical properties and the analytic Jacobian."""

import dataclasses

import numpy as np
import pytest

from zenith_astrometry.camera import (
    ARCSEC,
    JACOBIAN_PARAMETERS,
    CameraModel,
    FrameState,
    gnomonic_standard,
    wrap_lon,
)


def field_stars(model, n=400, seed=3):
    """Directions spread over the sensor (via the inverse of a distortion-free model)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, model.width - 1, n)
    y = rng.uniform(0, model.height - 1, n)
    plain = model.replace(k1=0.0, k2=0.0)
    return plain.unproject(x, y)


MODELS = [
    CameraModel(lon_deg=108.0, lat_deg=33.0),
    CameraModel(lon_deg=-70.7, lat_deg=-33.9, parity=-1, theta0_deg=37.0, sense=-1,
                axis_x_arcsec=60.0, axis_y_arcsec=-40.0, xc=2040.3, yc=2055.1),
    CameraModel(lon_deg=179.9, lat_deg=52.0, width=1000, height=800, focal_mm=200,
                pixel_um=5.0, k1=0.02, k2=-0.3, ppx=520.0, ppy=390.0, axis_x_arcsec=-25.0),
]
FRAME = FrameState(rotation_deg=45.0, dbeta_arcsec=30.0, tilt_x_arcsec=5.0, tilt_y_arcsec=-3.0)


def test_matches_design_note_formula():
    """No tilt, axis offset or distortion: [x, y] = c + F R(θ) diag(1, p) [ξ, η]."""
    for parity in (1, -1):
        m = CameraModel(lon_deg=108.0, lat_deg=33.0, theta0_deg=20.0, parity=parity, sense=-1)
        lon, lat = field_stars(m)
        fr = FrameState(rotation_deg=45.0)
        x, y = m.project(lon, lat, fr)
        xi, eta = gnomonic_standard(lon, lat, 108.0, 33.0)
        th = np.radians(20.0 - 45.0)
        xe = m.xc + m.focal_px * (np.cos(th) * xi - np.sin(th) * parity * eta)
        ye = m.yc + m.focal_px * (np.sin(th) * xi + np.cos(th) * parity * eta)
        np.testing.assert_allclose(x, xe, atol=1e-8)
        np.testing.assert_allclose(y, ye, atol=1e-8)


def test_paper_form_of_standard_coordinates():
    """ξ, η agree with the paper's closed form with t = L − Λ."""
    lon = np.array([107.0, 108.5, 109.2])
    lat = np.array([32.0, 33.4, 34.1])
    phi, t = np.radians(33.0), np.radians(lon - 108.0)
    tb = np.tan(np.radians(lat))
    den = np.sin(phi) * tb + np.cos(phi) * np.cos(t)
    xi, eta = gnomonic_standard(lon, lat, 108.0, 33.0)
    np.testing.assert_allclose(xi, np.sin(t) / den, rtol=1e-12)
    np.testing.assert_allclose(eta, (np.cos(phi) * tb - np.sin(phi) * np.cos(t)) / den,
                               rtol=1e-12)


@pytest.mark.parametrize("model", MODELS)
def test_inverse_forward_identity(model):
    lon, lat = field_stars(model)
    x, y = model.project(lon, lat, FRAME)
    lon2, lat2 = model.unproject(x, y, FRAME)
    x2, y2 = model.project(lon2, lat2, FRAME)
    assert np.max(np.abs(x2 - x)) < 1e-9
    assert np.max(np.abs(y2 - y)) < 1e-9
    dlon = wrap_lon(lon2 - lon) * np.cos(np.radians(lat))
    assert np.max(np.hypot(dlon, lat2 - lat)) * 3600 < 1e-6


def test_vectorised_over_frames():
    m = MODELS[1]
    lon, lat = field_stars(m, n=6)
    rot = np.array([0.0, 45.0, 90.0, 135.0, 180.0, 225.0])
    x, y = m.project(lon, lat, FrameState(rotation_deg=rot))
    for i in range(6):
        xi, yi = m.project(lon[i], lat[i], FrameState(rotation_deg=rot[i]))
        assert abs(xi - x[i]) < 1e-9 and abs(yi - y[i]) < 1e-9


def test_pivot_is_fixed_point_and_tilt_moves_zenith():
    m = MODELS[1]
    for rot in (0.0, 90.0, 180.0, 270.0):
        # The rotation axis (no tilt: the plumb line) is imaged at the pivot in every frame.
        x, y = m.zenith_pixel(FrameState(rotation_deg=rot))
        assert abs(x - m.xc) < 1e-9 and abs(y - m.yc) < 1e-9
    fr = FrameState(tilt_x_arcsec=5.0, tilt_y_arcsec=-3.0)
    x, y = m.zenith_pixel(fr)
    # The zenith is imaged at the pivot minus F·tilt (design note, section 4).
    assert abs(x - (m.xc - m.focal_px * 5.0 * ARCSEC)) < 1e-3
    assert abs(y - (m.yc + m.focal_px * 3.0 * ARCSEC)) < 1e-3


def test_optical_axis_pixel_and_tangent_point():
    m = MODELS[1]
    xo, yo = m.optical_axis_pixel()
    assert abs(xo - (m.xc + m.focal_px * 60.0 * ARCSEC)) < 1e-3
    assert abs(yo - (m.yc - m.focal_px * 40.0 * ARCSEC)) < 1e-3
    lon_t, lat_t = m.tangent_point()
    x, y = m.project(lon_t, lat_t)
    assert abs(x - xo) < 1e-8 and abs(y - yo) < 1e-8


def _perturbed(model, frame, name, h):
    m, f = model, dataclasses.replace(frame)
    if name in ("lon", "lat"):
        m = model.replace(**{f"{name}_deg": getattr(model, f"{name}_deg") + np.degrees(h)})
    elif name == "theta":
        m = model.replace(theta0_deg=model.theta0_deg + np.degrees(h))
    elif name == "focal_px":
        m = model.replace(focal_px=model.focal_px + h)
    elif name in ("axis_x", "axis_y"):
        m = model.replace(**{f"{name}_arcsec": getattr(model, f"{name}_arcsec") + h / ARCSEC})
    elif name in ("tilt_x", "tilt_y"):
        setattr(f, f"{name}_arcsec", getattr(f, f"{name}_arcsec") + h / ARCSEC)
    else:
        m = model.replace(**{name: getattr(model, name) + h})
    return m, f


STEPS = {"focal_px": 1e-3, "xc": 1e-4, "yc": 1e-4, "ppx": 1e-4, "ppy": 1e-4,
         "k1": 1e-6, "k2": 1e-4}


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("name", list(JACOBIAN_PARAMETERS))
def test_jacobian_matches_finite_differences(model, name):
    lon, lat = field_stars(model, n=200)
    jac = model.jacobian(lon, lat, FRAME, parameters=[name])[name]
    h = STEPS.get(name, 1e-7)
    mp, fp = _perturbed(model, FRAME, name, h)
    mm, fm = _perturbed(model, FRAME, name, -h)
    xp, yp = mp.project(lon, lat, fp)
    xm, ym = mm.project(lon, lat, fm)
    for analytic, numeric in ((jac[0], (xp - xm) / (2 * h)), (jac[1], (yp - ym) / (2 * h))):
        scale = max(np.max(np.abs(numeric)), 1e-3)
        assert np.max(np.abs(analytic - numeric)) < 1e-5 * scale + 1e-7


def test_bad_parameters():
    from zenith_astrometry.exceptions import InputError

    with pytest.raises(InputError):
        CameraModel(parity=0)
    with pytest.raises(InputError):
        CameraModel(focal_mm=-1)
    with pytest.raises(InputError):
        MODELS[0].jacobian(0.0, 0.0, parameters=["bogus"])


def test_wrap_lon():
    np.testing.assert_array_equal(wrap_lon([180.0, -180.0, 540.0, -190.0, 0.0]),
                                  [180.0, 180.0, 180.0, 170.0, 0.0])
