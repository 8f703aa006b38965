"""Centroids of faint, elongated stars on an 8-bit sky clipped at 0 (the wide-lens
openstartracker frames: 32-px blobs, 71 % of the pixels 0; issue 11), against the truth
and the Cramér–Rao bound of that very pixel model.

Rendered frames: elliptical Gaussian stars (σ 6.5 × 3.0 px at −65°, as the stars of
feb16/2), a sky of −0.53 ADU with Gaussian noise of 1.87 ADU (the levels the clipped sky
of feb16/2 implies), rounded and clipped to 0…255. Each pixel's value is then a
censored, quantised Gaussian of its mean m: P(0) = Φ((0.5 − m)/σ),
P(k) = Φ((k + 0.5 − m)/σ) − Φ((k − 0.5 − m)/σ); its Fisher information J(m) =
Σ_k (∂P(k)/∂m)² / P(k), so the bound of the centre is the inverse of
Σ_pixels J(m)·∇m ∇mᵀ (shape and flux known: a lower bound for any estimator that has to
find them too). The windowed centroid of the sep engine must be near it, and its stated σ
must describe its errors. (The photutils engine's PSF fit is no better: 1.22–1.27 against
1.28–1.37 × the bound at 300–600 ADU, equal above, `benchmarks/bench_clipped_centroids.py`;
it is left out here for its cost, ≈ 50 s a frame on these blobs.)"""

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.stats import norm

SA, SB, THETA = 6.5, 3.0, math.radians(-65.0)
NOISE, SKY = 1.87, -0.53
SHAPE = (480, 640)


def _profile(dx, dy, flux):
    c, s = math.cos(THETA), math.sin(THETA)
    u = c * dx + s * dy
    v = -s * dx + c * dy
    g = flux / (2 * math.pi * SA * SB) * np.exp(-0.5 * (u**2 / SA**2 + v**2 / SB**2))
    # ∂g/∂x0, ∂g/∂y0 (du/dx0 = −c, dv/dx0 = s; du/dy0 = −s, dv/dy0 = −c)
    gx = g * (u / SA**2 * c - v / SB**2 * s)
    gy = g * (u / SA**2 * s + v / SB**2 * c)
    return g, gx, gy


def _fisher_per_pixel():
    m = np.linspace(SKY - 1.0, 60.0, 3000)
    k = np.arange(0, 256)[:, None]
    up = norm.cdf((k + 0.5 - m) / NOISE)
    lo = np.where(k == 0, 0.0, norm.cdf((k - 0.5 - m) / NOISE))
    p = up - lo
    dp = (np.where(k == 0, 0.0, norm.pdf((k - 0.5 - m) / NOISE))
          - norm.pdf((k + 0.5 - m) / NOISE)) / NOISE
    j = np.sum(np.where(p > 1e-300, dp**2 / np.maximum(p, 1e-300), 0.0), axis=0)
    return m, j


def _render(rng):
    h, w = SHAPE
    gx, gy = np.meshgrid(np.arange(56.0, w - 48, 88.0), np.arange(56.0, h - 48, 88.0))
    xs = gx.ravel() + rng.uniform(-0.5, 0.5, gx.size)
    ys = gy.ravel() + rng.uniform(-0.5, 0.5, gy.size)
    flux = 10 ** rng.uniform(math.log10(300.0), math.log10(1200.0), xs.size)
    img = np.full(SHAPE, SKY)
    r = 26
    for x0, y0, f in zip(xs, ys, flux):
        xa, ya = int(x0) - r, int(y0) - r
        yy, xx = np.mgrid[ya:ya + 2 * r + 1, xa:xa + 2 * r + 1]
        img[ya:ya + 2 * r + 1, xa:xa + 2 * r + 1] += _profile(xx - x0, yy - y0, f)[0]
    data = np.clip(np.round(img + rng.normal(0.0, NOISE, SHAPE)), 0, 255).astype(np.uint8)
    return data, xs, ys, flux


def _crb(x0, y0, f, mgrid, jgrid):
    r = 26
    d = np.arange(-r, r + 1)
    dx = d[None, :] - (x0 - round(x0))
    dy = d[:, None] - (y0 - round(y0))
    g, gx, gy = _profile(dx, dy, f)
    j = np.interp(SKY + g, mgrid, jgrid)
    fisher = np.array([[np.sum(gx * gx * j), np.sum(gx * gy * j)],
                       [np.sum(gx * gy * j), np.sum(gy * gy * j)]])
    cov = np.linalg.inv(fisher)
    return math.sqrt(cov[0, 0]), math.sqrt(cov[1, 1])


@pytest.fixture(scope="module")
def frames():
    rng = np.random.default_rng(20261215)
    mgrid, jgrid = _fisher_per_pixel()
    out = []
    for _ in range(2):
        data, xs, ys, flux = _render(rng)
        crb = np.array([_crb(x, y, f, mgrid, jgrid) for x, y, f in zip(xs, ys, flux)])
        out.append((data, xs, ys, crb))
    return out


def test_centroids_on_a_clipped_8bit_sky_near_the_cramer_rao_bound(frames):
    from zenith_astrometry.extraction import extract
    from zenith_astrometry.frames import frame_from_image

    z_crb, z_stated = [], []
    assert (frames[0][0] == 0).mean() > 0.6  # the sky is mostly clipped, as on feb16/2
    for data, xs, ys, crb in frames:
        det = extract(frame_from_image(data))
        d, j = cKDTree(np.column_stack([det["x"], det["y"]])).query(np.column_stack([xs, ys]))
        assert (d < 5).mean() >= 0.95  # every star found (at 300 ADU: SNR ≈ 10)
        ok = d < 5
        ex = np.asarray(det["x"], float)[j[ok]] - xs[ok]
        ey = np.asarray(det["y"], float)[j[ok]] - ys[ok]
        z_crb += list(ex / crb[ok, 0]) + list(ey / crb[ok, 1])
        z_stated += list(ex / np.asarray(det["sigma_x"], float)[j[ok]]) + list(
            ey / np.asarray(det["sigma_y"], float)[j[ok]])
    z_crb, z_stated = np.asarray(z_crb), np.asarray(z_stated)
    n = len(z_crb)
    # rms of the normalised errors; its standard error ≈ rms / √(2n) for Gaussian errors
    eff = float(np.sqrt(np.mean(z_crb**2)))
    se = eff / math.sqrt(2 * n)
    # no estimator beats the bound (a test that can fail both ways), and ours is near it
    assert eff >= 1.0 - 3 * se, (eff, se)
    assert eff <= 1.5 + 3 * se, (eff, se)
    # the stated σ describe the errors (clipped-sky and rounding floor, extraction.py)
    ks = float(np.sqrt(np.mean(z_stated**2)))
    se_s = ks / math.sqrt(2 * n)
    assert 0.7 - 3 * se_s <= ks <= 1.4 + 3 * se_s, ks
