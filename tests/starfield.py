"""Simulated star fields for the extraction and identification tests (pixel-integrated
Gaussian stars, optionally trailed, Poisson + read noise). 0-based pixels, x the column."""

import numpy as np
from scipy.special import erf


def _profile(grid, centre, sigma):
    a = (grid - 0.5 - centre) / (np.sqrt(2.0) * sigma)
    b = (grid + 0.5 - centre) / (np.sqrt(2.0) * sigma)
    return 0.5 * (erf(b) - erf(a))


def render(shape, x, y, flux, sigma=1.3, sky=100.0, read_noise=5.0, gain=1.0,
           trail=0.0, trail_angle_deg=0.0, rng=None, noise=True):
    """Image in data units (ADU) with stars of total flux ``flux`` (ADU) at (x, y).

    ``trail`` (px) smears each star uniformly along ``trail_angle_deg`` (centroid at the
    trail midpoint, as for a symmetric exposure).
    """
    h, w = shape
    img = np.full(shape, float(sky))
    gx = np.arange(w, dtype=float)
    gy = np.arange(h, dtype=float)
    nsub = max(1, int(np.ceil(trail / 0.25))) if trail > 0 else 1
    offs = (np.arange(nsub) + 0.5) / nsub - 0.5 if trail > 0 else np.zeros(1)
    ca, sa = np.cos(np.radians(trail_angle_deg)), np.sin(np.radians(trail_angle_deg))
    half = int(np.ceil(6 * sigma + trail))
    for xi, yi, fi in zip(np.atleast_1d(x), np.atleast_1d(y), np.atleast_1d(flux)):
        x0, x1 = max(int(xi) - half, 0), min(int(xi) + half + 2, w)
        y0, y1 = max(int(yi) - half, 0), min(int(yi) + half + 2, h)
        for o in offs:
            px = _profile(gx[x0:x1], xi + o * trail * ca, sigma)
            py = _profile(gy[y0:y1], yi + o * trail * sa, sigma)
            img[y0:y1, x0:x1] += fi / len(offs) * py[:, None] * px[None, :]
    if noise:
        rng = rng or np.random.default_rng(0)
        img = rng.poisson(np.maximum(img * gain, 0)).astype(float) / gain
        img += rng.normal(0.0, read_noise / gain, shape)
    return img


def random_field(shape, n, rng, flux_range=(2000.0, 20000.0), margin=12):
    h, w = shape
    x = rng.uniform(margin, w - 1 - margin, n)
    y = rng.uniform(margin, h - 1 - margin, n)
    # keep stars apart (no blends) by rejection
    keep = []
    for i in range(n):
        if all(np.hypot(x[i] - x[j], y[i] - y[j]) > 12 for j in keep):
            keep.append(i)
    keep = np.array(keep)
    f = np.exp(rng.uniform(*np.log(flux_range), len(keep)))
    return x[keep], y[keep], f
