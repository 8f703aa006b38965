"""TAN / TAN-SIP fits by linear least squares with a fitted tangent point (wcsfit), checked
against WCSs made by astropy (an independent implementation of the projection), and the TAN
comparison of tanfit on the paper's camera."""

import math
import warnings

import numpy as np
import pytest
from astropy.wcs import WCS, Sip

from zenith_astrometry.exceptions import SolveError
from zenith_astrometry.wcsfit import fit_wcs, gnomonic, inverse_gnomonic

ZENITH = (108.0, 33.0)
SCALE = 9.0 / 600e3 * 180 / math.pi  # the paper's camera: 9 µm at 600 mm, deg per px
N = 4096


def _tan_wcs(tangent, crpix0, rot_deg=37.0, sip=None, ctype=("RA---TAN", "DEC--TAN")):
    """An astropy TAN (CRPIX given 0-based) with CRVAL = tangent, optional SIP (a, b)."""
    w = WCS(naxis=2)
    w.wcs.ctype = list(ctype)
    w.wcs.crval = [tangent[0] % 360.0, tangent[1]]
    w.wcs.crpix = [crpix0[0] + 1.0, crpix0[1] + 1.0]
    t = math.radians(rot_deg)
    w.wcs.cd = SCALE * np.array([[-math.cos(t), math.sin(t)], [math.sin(t), math.cos(t)]])
    if sip is not None:
        w.wcs.ctype = [c + "-SIP" for c in ctype]
        w.sip = Sip(sip[0], sip[1], None, None, w.wcs.crpix)
    w.wcs.set()
    return w


def _stars(w, n, sigma, seed, outliers=0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, N - 1, n)
    y = rng.uniform(0, N - 1, n)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lon, lat = w.all_pix2world(x, y, 0)
    xo = x + rng.normal(0, sigma, n)
    yo = y + rng.normal(0, sigma, n)
    bad = np.zeros(n, bool)
    if outliers:
        bad[:outliers] = True
        ang = rng.uniform(0, 2 * math.pi, outliers)
        xo[:outliers] += 8.0 * np.cos(ang)
        yo[:outliers] += 8.0 * np.sin(ang)
    return xo, yo, np.asarray(lon), np.asarray(lat), bad


def _off_zenith_tangent():
    """A tangent point 1° from the zenith (0.6° east, 0.8° north on the sky)."""
    lon, lat = inverse_gnomonic(math.radians(0.6), math.radians(0.8), *ZENITH)
    return float(lon), float(lat)


def test_gnomonic_round_trip():
    lon = np.array([107.0, 108.5, 109.9, -72.0])
    lat = np.array([32.0, 33.7, 34.2, -30.0])
    xi, eta = gnomonic(lon[:3], lat[:3], *ZENITH)
    lo, la = inverse_gnomonic(xi, eta, *ZENITH)
    np.testing.assert_allclose(lo, lon[:3], atol=1e-12)
    np.testing.assert_allclose(la, lat[:3], atol=1e-12)
    # the far hemisphere has no gnomonic image
    assert np.isnan(gnomonic(lon[3:], lat[3:], *ZENITH)[0]).all()


def test_exact_tan_off_the_zenith_is_fitted_to_its_noise():
    """An exact TAN about a tangent point 1° from the zenith (its pixel ≈ 1200 px from the
    centre): the fit started at the zenith finds the tangent point, the residuals are the
    noise (χ²/ν within 3 standard errors of 1), and a TAN held at the zenith misses."""
    tangent = _off_zenith_tangent()
    w = _tan_wcs(tangent, (2947.5, 1297.5))
    sigma = 0.05
    n = 300
    x, y, lon, lat, _ = _stars(w, n, sigma, seed=1)
    f = fit_wcs(x, y, lon, lat, sigma=np.full(n, sigma), tangent=ZENITH, shape=(N, N),
                clip=None)
    dof = 2 * n - 8
    assert abs(f.chi2_reduced - 1.0) < 3 * math.sqrt(2.0 / dof)
    assert abs(f.rms_px**2 / (sigma**2 * dof / (2 * n)) - 1.0) < 3 * math.sqrt(2.0 / dof)
    # the tangent point within 3σ of its stated covariance
    se, sn = f.tangent_sigma_arcsec()
    de = (f.tangent[0] - tangent[0]) * 3600 * math.cos(math.radians(tangent[1]))
    dn = (f.tangent[1] - tangent[1]) * 3600
    assert abs(de) < 3 * se and abs(dn) < 3 * sn
    assert se < 60 and sn < 60
    # the fitted WCS is the reference one over the whole frame, to a fraction of the noise
    gx, gy = (g.ravel() for g in np.meshgrid(np.linspace(0, N - 1, 9), np.linspace(0, N - 1, 9)))
    lo, la = w.wcs_pix2world(gx, gy, 0)
    px, py = f.wcs.wcs_world2pix(lo, la, 0)
    assert np.max(np.hypot(px - gx, py - gy)) < sigma
    held = fit_wcs(x, y, lon, lat, sigma=np.full(n, sigma), tangent=ZENITH, fit_tangent=False,
                   shape=(N, N), clip=None)
    assert held.rms_px > 4 * f.rms_px


def test_noise_free_tan_is_exact_and_wraps_ra():
    """Noise-free stars of a TAN at RA ≈ 0: exact to 1e-6 px, CRVAL1 in [0, 360)."""
    w = _tan_wcs((0.3, -20.0), (1800.0, 2300.0))
    x, y, lon, lat, _ = _stars(w, 40, 0.0, seed=2)
    f = fit_wcs(x, y, lon, lat, tangent=(359.0, -21.0), shape=(N, N))
    assert f.rms_px < 1e-6
    assert 0.0 <= f.wcs.wcs.crval[0] < 360.0
    assert abs(f.wcs.wcs.crval[0] - 0.3) < 1e-8 and abs(f.wcs.wcs.crval[1] + 20.0) < 1e-8
    np.testing.assert_allclose(f.wcs.wcs.crpix, [1801.0, 2301.0], atol=1e-5)


@pytest.mark.parametrize("order", [2, 3])
def test_tan_sip_reproduces_a_sip_wcs(order):
    """A TAN-SIP of order 2 (≈ 4 px at the edges) is fitted to its noise by order 2 and 3,
    about the tangent point of the TAN fit; a plain TAN cannot (a fitted tangent point
    absorbs part of the quadratic terms, one held at the zenith none)."""
    a = np.zeros((3, 3))
    b = np.zeros((3, 3))
    a[2, 0], a[1, 1], b[0, 2], b[1, 1] = 1e-6, -5e-7, 7.5e-7, 4e-7
    w = _tan_wcs(ZENITH, (2047.5, 2047.5), sip=(a, b), ctype=("TLON-TAN", "TLAT-TAN"))
    n, sigma = 250, 0.03
    x, y, lon, lat, _ = _stars(w, n, sigma, seed=3)
    tan = fit_wcs(x, y, lon, lat, sigma=np.full(n, sigma), tangent=ZENITH, shape=(N, N),
                  ctype=("TLON", "TLAT"), clip=None)
    f = fit_wcs(x, y, lon, lat, order=order, sigma=np.full(n, sigma), tangent=tan.tangent,
                shape=(N, N), ctype=("TLON", "TLAT"), clip=None)
    assert f.wcs.wcs.ctype[0] == "TLON-TAN-SIP"
    dof = 2 * n - 2 * (order + 1) * (order + 2) // 2
    assert abs(f.chi2_reduced - 1.0) < 3 * math.sqrt(2.0 / dof)
    held = fit_wcs(x, y, lon, lat, sigma=np.full(n, sigma), tangent=ZENITH, fit_tangent=False,
                   shape=(N, N), ctype=("TLON", "TLAT"), clip=None)
    assert held.rms_px > 10 * f.rms_px and tan.rms_px > 3 * f.rms_px
    # the SIP inverse (AP, BP) undoes the forward polynomials (A, B) to well below the noise
    sip = f.wcs.sip
    gx, gy = np.meshgrid(np.linspace(0, N - 1, 9), np.linspace(0, N - 1, 9))
    u, v = gx.ravel() - (sip.crpix[0] - 1), gy.ravel() - (sip.crpix[1] - 1)

    def poly(c, u, v):
        return sum(c[p, q] * u**p * v**q for p in range(c.shape[0]) for q in range(c.shape[1]))

    fu, fv = u + poly(sip.a, u, v), v + poly(sip.b, u, v)
    u2, v2 = fu + poly(sip.ap, fu, fv), fv + poly(sip.bp, fu, fv)
    assert np.max(np.hypot(u2 - u, v2 - v)) < 0.01


def test_outliers_rejected_and_pulls_of_the_tangent_point():
    """8 px outliers are rejected (and only they); over seeds the tangent point's errors
    scatter as its stated σ (pull RMS within 3 standard errors of 1)."""
    tangent = _off_zenith_tangent()
    w = _tan_wcs(tangent, (2947.5, 1297.5))
    x, y, lon, lat, bad = _stars(w, 200, 0.1, seed=4, outliers=6)
    f = fit_wcs(x, y, lon, lat, sigma=np.full(200, 0.1), tangent=ZENITH, shape=(N, N))
    assert np.array_equal(f.rejected, bad)
    pulls = []
    for seed in range(10, 30):
        x, y, lon, lat, _ = _stars(w, 120, 0.1, seed=seed)
        f = fit_wcs(x, y, lon, lat, sigma=np.full(120, 0.1), tangent=ZENITH, shape=(N, N),
                    clip=None)
        se, sn = f.tangent_sigma_arcsec()
        pulls.append((f.tangent[0] - tangent[0]) * 3600 * math.cos(math.radians(tangent[1]))
                     / se)
        pulls.append((f.tangent[1] - tangent[1]) * 3600 / sn)
    p = np.asarray(pulls)
    assert abs(math.sqrt(np.mean(p**2)) - 1.0) < 3 / math.sqrt(2 * len(p))


def test_too_few_stars():
    w = _tan_wcs(ZENITH, (2047.5, 2047.5))
    x, y, lon, lat, _ = _stars(w, 4, 0.1, seed=5)
    with pytest.raises(SolveError):
        fit_wcs(x, y, lon, lat, order=1)


def test_tan_and_model_agree_on_the_paper_camera():
    """The paper's camera with its distortion-free model, one frame: the TAN comparison's
    rms (tangent point fitted) and the physical model's rms agree within 10 %."""
    from zenith_astrometry.error_analysis import paper_model
    from zenith_astrometry.simstars import simulate_star_table
    from zenith_astrometry.solver import fit_frame
    from zenith_astrometry.tanfit import tan_comparison

    truth = paper_model()
    t = simulate_star_table(truth, [0.0], n_per_frame=150, sigma_px=0.05, seed=6)
    sol = fit_frame(t, truth, robust=False)
    c = tan_comparison(t, ZENITH, width=N, height=N)
    assert c.rms["tan"] == pytest.approx(sol.rms_px, rel=0.10)
    assert c.rms["tan"] == pytest.approx(0.05, rel=0.15)
