"""New frames made from the real ones (issue 11, "unseen data decides"): the degradation
study of benchmarks/degradation.py and tests/test_degradation.py.

Every variant is a frame neither engine was developed on, with a known pixel mapping from
the original, so the original's reference solution (astrometry.net's ``.wcs``) says where
every catalogue star must be on it:

- ``noise2`` / ``noise4``: Gaussian noise of 2× / 4× the frame's own noise added (σ of the
  frame: the robust scatter of neighbouring-pixel differences / √2, of the pixels above
  the frame's minimum; at least a quantisation step / √12);
- ``8bit``: requantised to 256 levels spanning the frame's minimum…maximum (no change to
  an 8-bit frame);
- ``crop``: the central half in each axis;
- ``rot90``: turned by 90° (``numpy.rot90``); ``mirror``: flipped left–right (parity);
- ``bin2``: 2 × 2 binned (sums; scale doubles);
- ``saturated``: a bright extended object (Gaussian σ = 3 × the PSF's, peak 50 × the frame's
  maximum) clipped at the saturation level;
- ``planet``: a star-like blob 3 × as bright as the brightest star, where no catalogue star
  is (it must never be paired);
- ``hot_column``: one column at the saturation level;
- ``rot37``: turned by 37° about the frame centre (bilinear interpolation, edges filled with
  the nearest pixel): a roll that is no multiple of 90°, pixels resampled;
- ``corner``: the top-left quarter (an off-centre field: the lens's corner distortion, the
  hint at the quarter's centre);
- ``dim``: the signal above the frame's minimum × 0.4, requantised to integers (a shorter
  exposure or a lower gain of the same camera);
- ``blur``: Gaussian-smoothed with σ = 1.5 px (defocus);
- ``cloud``: the signal above the median × a smooth transmission 0.35…1 across the frame, plus
  a sky gradient of 8 × the frame's noise (thin patchy cloud, moonlight);
- ``trail``: a satellite trail (Gaussian cross-section of the PSF's σ, peak half the
  saturation level) across the frame.

The kinds of the judges' unseen frames (other exposures, gains, lenses, a planet, thin
cloud, a poorer hint):

- ``exp50`` / ``exp25``: a shorter exposure, the signal above the frame's sky × 0.5 /
  × 0.25 and the noise re-drawn to the frame's own noise model (:func:`rescale_signal`:
  the sky keeps its measured level and noise, a clipped sky first given back its values
  below the clip), so only the signal falls; requantised as the original;
- ``gain2`` / ``gain4``: a higher gain, the signal above the minimum × 2 / × 4 (signal and
  noise in data units both scale), clipped at the frame's maximum level so the bright stars
  saturate; requantised;
- ``thin_cloud``: 30–60 % attenuation over about 40 % of the frame (a soft-edged patch, its
  depth varying along the edge), the noise re-drawn there as for a shorter exposure, plus a
  smooth sky gradient of 6 × the frame's noise;
- ``distort``: stronger barrel distortion, the frame resampled (bilinear) so that a pixel at
  radius r from the centre shows the original at r·(1 + k1·r²/R²), R the half diagonal,
  k1·R = max(6 px, 1.5 % of R) (the corners move by that much); its known mapping
  (:func:`to_variant`, a Newton inverse) carries the reference onto it;
- ``planet_star``: a planet that is star-like: a copy of one of the frame's own stars (an
  isolated detection at the median flux of the SNR > 20 ones: the same PSF, the stars'
  fluxes) where no catalogue star is;
- ``hint5deg`` / ``hint_half``: the pixels unchanged, the centre hint 5° / half the field
  width off the true centre and the search radius (``--radius``) 1.2 × the offset;
- ``scale8``: the pixels unchanged, the scale hint 8 % too large and the scale range ±10 %.

Pixels are 0-based, x the column. ``to_variant(name, x, y, shape)`` maps original pixels to
the variant's.
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np

VARIANTS = ("original", "noise2", "noise4", "8bit", "crop", "rot90", "mirror", "bin2",
            "saturated", "planet", "hot_column", "rot37", "corner", "dim", "blur", "cloud",
            "trail", "exp50", "exp25", "gain2", "gain4", "thin_cloud", "distort",
            "planet_star", "hint5deg", "hint_half", "scale8")

#: the variants of the judges' unseen kinds (other exposures, gains, lenses, a star-like
#: planet, thin cloud, a poorer hint)
UNSEEN_KINDS = ("exp50", "exp25", "gain2", "gain4", "thin_cloud", "distort", "planet_star",
                "hint5deg", "hint_half", "scale8")

#: variants that change the hint, not the pixels
HINT_VARIANTS = ("hint5deg", "hint_half", "scale8")

#: the roll of the ``rot37`` variant (deg)
ROT_DEG = 37.0


def frame_noise(data):
    """The frame's own pixel noise: robust σ of horizontal neighbour differences / √2,
    over pixel pairs both above the frame's minimum (a sky clipped to 0 has no noise to
    measure there), at least one quantisation step / √12 for integer-valued data."""
    d = np.asarray(data, float)
    lo = float(d.min())
    a, b = d[:, 1:], d[:, :-1]
    ok = (a > lo) & (b > lo)
    diff = (a - b)[ok] if ok.sum() > 100 else (a - b).ravel()
    med = np.median(diff)
    s = 1.4826 * float(np.median(np.abs(diff - med))) / math.sqrt(2.0)
    if np.all(d == np.round(d)):
        s = max(s, 1.0 / math.sqrt(12.0))
    return s


def sky_noise(data):
    """The frame's own sky: (μ, σ, m₀, Δ) — its level and noise, and for a sky clipped at the
    frame's minimum m₀ (an 8-bit dark level at 0) that minimum and the frame's smallest step
    Δ above it, else m₀ None. σ of a clipped sky from its two lowest levels
    (:func:`zenith_astrometry.extraction.clipped_sky_sigma`) and μ = m₀ + Δ/2 − σ·Φ⁻¹(F₀),
    F₀ the fraction at m₀; otherwise σ = :func:`frame_noise` and μ the median."""
    from scipy.special import ndtri

    from zenith_astrometry.extraction import clipped_sky_sigma

    d = np.asarray(data, float)
    sig = clipped_sky_sigma(d)
    if sig is None:
        return float(np.median(d)), frame_noise(d), None, None
    m0 = float(d.min())
    step = float(d[d > m0].min()) - m0
    f0 = float((d == m0).mean())
    return m0 + 0.5 * step - sig * float(ndtri(f0)), float(sig), m0, step


def sky_maps(data):
    """The frame's own sky level and noise maps (μ, σ), as the extraction models them: sep's
    background and background rms (64-px meshes), σ at least the noise of a sky clipped at
    the frame's minimum (:func:`sky_noise`: the rms of clipped values is too small)."""
    import sep

    d = np.ascontiguousarray(np.asarray(data, float))
    bkg = sep.Background(d, bw=64, bh=64)
    mu, sig = bkg.back(), bkg.rms()
    mu0, sig0, m0, _step = sky_noise(d)
    if m0 is not None:
        sig = np.maximum(sig, sig0)
        mu = np.minimum(mu, mu0) if mu0 < float(np.median(mu)) else mu
    return mu, sig


def rescale_signal(data, factor, rng, *, gain=None, level_max=None):
    """The signal above the frame's sky × ``factor`` (a scalar or a map), the noise re-drawn
    to the frame's own noise model (:func:`sky_maps`; with ``gain``, e⁻ per data unit, also
    the photon noise of the signal).

    The sky keeps its level μ and noise σ (maps; the camera's dark level and the sky's noise
    as the frame shows them): out = μ + f·(d − μ) + Gaussian noise of variance σ²·(1 − f²)
    (+ s·(f − f²)/gain, s the signal from the 3 × 3-smoothed frame, where the gain is
    known; without it the star's own photon noise is scaled by f rather than √f — slightly
    kind to the bright stars, not to the faint ones, whose noise is the sky's). A sky
    clipped at m₀ is first given back its values below the clip: each pixel at m₀ draws from
    N(μ, σ) truncated above m₀ + Δ/2. Then clipped to m₀ (the frame's minimum) …
    ``level_max`` (default the frame's maximum) and requantised to integers when the frame
    is integer-valued."""
    from scipy import ndimage
    from scipy.special import ndtr, ndtri

    d0 = np.asarray(data, float)
    _mu0, _sig0, m0, step = sky_noise(d0)
    mu, sig = sky_maps(d0)
    lo = float(d0.min())
    d = d0
    if m0 is not None:
        at0 = d0 == m0
        mu_c, sig_c = mu[at0], sig[at0]
        top = ndtr((m0 + 0.5 * step - mu_c) / sig_c)
        u = rng.uniform(0.0, 1.0, int(at0.sum())) * top
        d = d0.copy()
        d[at0] = mu_c + sig_c * ndtri(np.clip(u, 1e-300, 1.0))
    f = np.broadcast_to(np.asarray(factor, float), d.shape)
    out = mu + f * (d - mu)
    add = sig * sig * np.maximum(1.0 - f * f, 0.0)
    if gain:
        s = np.maximum(ndimage.uniform_filter(d, 3) - mu, 0.0)
        add = add + s * np.maximum(f - f * f, 0.0) / float(gain)
    out = out + rng.normal(0.0, 1.0, d.shape) * np.sqrt(add)
    if bool(np.all(d0 == np.round(d0))):
        out = np.round(out)
    return np.clip(out, lo, float(d0.max()) if level_max is None else level_max)


def distortion_k(shape):
    """The ``distort`` variant's k1·R (px): the corners move by max(6 px, 1.5 % of R)."""
    h, w = shape
    r_max = 0.5 * math.hypot(w - 1, h - 1)
    return max(6.0, 0.015 * r_max), r_max


def _distort_from(x, y, shape):
    """Variant pixels → original pixels of ``distort``: r ↦ r·(1 + k1·r²/R²)."""
    h, w = shape
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    k_px, r_max = distortion_k(shape)
    dx, dy = x - cx, y - cy
    g = 1.0 + (k_px / r_max) * (dx * dx + dy * dy) / r_max**2
    return cx + dx * g, cy + dy * g


def _distort_to(x, y, shape):
    """The inverse of :func:`_distort_from` (Newton on r_o = r·(1 + c·r²))."""
    h, w = shape
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    k_px, r_max = distortion_k(shape)
    c = (k_px / r_max) / r_max**2
    dx, dy = x - cx, y - cy
    ro = np.hypot(dx, dy)
    r = ro.copy()
    for _ in range(30):
        r = r - (r * (1.0 + c * r * r) - ro) / (1.0 + 3.0 * c * r * r)
    g = np.where(ro > 0, r / np.where(ro > 0, ro, 1.0), 1.0)
    return cx + dx * g, cy + dy * g


def star_stamp(data, det, psf_sigma):
    """A copy of one of the frame's own stars, its local sky subtracted: the isolated
    detection (no other within 8 σ_PSF, none flagged) nearest the median flux of those
    with SNR > 20 (else the brightest isolated one). Returns (stamp, its flux)."""
    d = np.asarray(data, float)
    x, y = np.asarray(det["x"], float), np.asarray(det["y"], float)
    flux, snr = np.asarray(det["flux"], float), np.asarray(det["snr"], float)
    flags = np.asarray(det["flags"], int) if "flags" in det.colnames else np.zeros(len(x), int)
    rad = max(math.ceil(5.0 * psf_sigma), 3)
    h, w = d.shape
    iso = np.ones(len(x), bool)
    for i in range(len(x)):
        dd = np.hypot(x - x[i], y - y[i])
        dd[i] = np.inf
        iso[i] = (dd.min() if len(x) > 1 else np.inf) > 8.0 * psf_sigma
    inside = (x >= rad) & (x < w - rad - 1) & (y >= rad) & (y < h - rad - 1)
    cand = iso & inside & (flags == 0)
    good = cand & (snr > 20)
    if good.sum() == 0:
        good = cand
    if good.sum() == 0:
        raise ValueError("no isolated star to copy")
    idx = np.flatnonzero(good)
    target = np.median(flux[idx])
    i = int(idx[np.argmin(np.abs(flux[idx] - target))])
    xi, yi = round(x[i]), round(y[i])
    box = d[yi - rad: yi + rad + 1, xi - rad: xi + rad + 1].copy()
    edge = np.concatenate([box[0], box[-1], box[1:-1, 0], box[1:-1, -1]])
    box -= float(np.median(edge))
    return box, float(flux[i])


def hint(name, ra, dec, scale, shape):
    """The hint of a variant: (ra, dec, scale, search radius deg or None, relative scale
    tolerance or None — the identify command's ``--radius`` and ``--scale-tolerance``).
    ``hint5deg`` / ``hint_half``: the centre moved 5° / half the field width at
    position angle 30° from the true one, the radius 1.2 × the offset; ``scale8``: the scale
    × 1.08 with the range ±10 %."""
    _h, w = shape
    if name in ("hint5deg", "hint_half"):
        off = 5.0 if name == "hint5deg" else 0.5 * w * scale / 3600.0
        import astropy.units as u
        from astropy.coordinates import SkyCoord

        c = SkyCoord(ra * u.deg, dec * u.deg).directional_offset_by(30.0 * u.deg,
                                                                     off * u.deg)
        return float(c.ra.deg), float(c.dec.deg), scale, 1.2 * off, None
    if name == "scale8":
        return ra, dec, scale * 1.08, None, 0.1
    return ra, dec, scale, None, None


def _gauss(shape, x0, y0, sigma, peak):
    h, w = shape
    r = math.ceil(6 * sigma)
    xa, xb = max(int(x0) - r, 0), min(int(x0) + r + 1, w)
    ya, yb = max(int(y0) - r, 0), min(int(y0) + r + 1, h)
    out = np.zeros(shape)
    yy, xx = np.mgrid[ya:yb, xa:xb]
    out[ya:yb, xa:xb] = peak * np.exp(-0.5 * ((xx - x0) ** 2 + (yy - y0) ** 2) / sigma**2)
    return out


def _empty_place(shape, stars_xy, frac, min_sep):
    """The point of a coarse grid farthest from every star (≥ ``min_sep``), near ``frac``."""
    h, w = shape
    best, far = None, -1.0
    for fx in np.linspace(0.15, 0.85, 15):
        for fy in np.linspace(0.15, 0.85, 15):
            x, y = fx * (w - 1), fy * (h - 1)
            d = np.min(np.hypot(stars_xy[:, 0] - x, stars_xy[:, 1] - y)) if len(
                stars_xy) else np.inf
            score = min(d, 3 * min_sep) - 0.1 * math.hypot(fx - frac[0], fy - frac[1]) * w
            if score > far:
                best, far = (x, y), score
    return best


def make_variant(name, data, *, saturation, psf_sigma, star_flux_max, stars_xy, seed=0,
                 det=None, gain=None):
    """The variant ``name`` of ``data`` (float array) and its saturation level.

    ``stars_xy``: pixel positions of the catalogue stars the reference puts on the frame
    (the planet goes where none is); ``psf_sigma``: the frame's PSF σ (px);
    ``star_flux_max``: the brightest star's flux (data units).
    ``det``: the original's detections (``planet_star`` copies one of its stars);
    ``gain``: e⁻ per data unit where known (the photon noise of the re-drawn noise).
    Returns (array, saturation level, extra) where ``extra`` holds the planet's position.
    """
    d = np.asarray(data, float)
    rng = np.random.default_rng(seed)
    extra = {}
    if name == "original" or name in HINT_VARIANTS:
        return d.copy(), saturation, extra
    if name in ("exp50", "exp25"):
        f = 0.5 if name == "exp50" else 0.25
        return rescale_signal(d, f, rng, gain=gain), saturation, extra
    if name in ("gain2", "gain4"):
        g, lo, top = (2.0 if name == "gain2" else 4.0), float(d.min()), float(d.max())
        out = np.minimum(lo + g * (d - lo), top)
        if bool(np.all(d == np.round(d))):
            out = np.round(out)
        return out, top, extra
    if name in ("noise2", "noise4"):
        f = 2.0 if name == "noise2" else 4.0
        return d + rng.normal(0.0, f * frame_noise(d), d.shape), saturation, extra
    if name == "8bit":
        lo, hi = float(d.min()), float(d.max())
        q = np.round((d - lo) / max(hi - lo, 1e-30) * 255.0)
        return q, 255.0 if saturation is not None else None, extra
    if name == "crop":
        h, w = d.shape
        return d[h // 4: h // 4 + h // 2, w // 4: w // 4 + w // 2].copy(), saturation, extra
    if name == "rot90":
        return np.rot90(d).copy(), saturation, extra
    if name == "mirror":
        return d[:, ::-1].copy(), saturation, extra
    if name == "bin2":
        h, w = (d.shape[0] // 2) * 2, (d.shape[1] // 2) * 2
        b = d[:h, :w].reshape(h // 2, 2, w // 2, 2).sum(axis=(1, 3))
        return b, None if saturation is None else 4.0 * saturation, extra
    level = saturation if saturation is not None else float(d.max())
    if name == "saturated":
        x0, y0 = _empty_place(d.shape, stars_xy, (0.3, 0.6), 8 * psf_sigma)
        out = np.minimum(d + _gauss(d.shape, x0, y0, 3.0 * psf_sigma, 50.0 * level), level)
        extra["object_xy"] = (x0, y0)
        return out, level, extra
    if name == "planet":
        x0, y0 = _empty_place(d.shape, stars_xy, (0.7, 0.35), 8 * psf_sigma)
        peak = 3.0 * star_flux_max / (2 * math.pi * psf_sigma**2)
        out = np.minimum(d + _gauss(d.shape, x0, y0, psf_sigma, peak), level)
        extra["planet_xy"] = (x0, y0)
        return out, level, extra
    if name == "hot_column":
        out = d.copy()
        out[:, int(0.55 * d.shape[1])] = level
        return out, level, extra
    h, w = d.shape
    if name == "rot37":
        from scipy import ndimage

        return ndimage.rotate(d, ROT_DEG, reshape=False, order=1, mode="nearest"), \
            saturation, extra
    if name == "corner":
        return d[: h // 2, : w // 2].copy(), saturation, extra
    if name == "dim":
        lo = float(d.min())
        return np.round(lo + (d - lo) * 0.4), saturation, extra
    if name == "blur":
        from scipy import ndimage

        return ndimage.gaussian_filter(d, 1.5), saturation, extra
    if name == "cloud":
        yy, xx = np.mgrid[0:h, 0:w]
        t = 0.35 + 0.65 * (0.5 + 0.5 * np.sin(2.5 * xx / w + 1.3 * yy / h))
        sky = float(np.median(d))
        out = (d - sky) * t + sky + 8.0 * frame_noise(d) * xx / w
        return np.minimum(out, level), saturation, extra
    if name == "thin_cloud":
        yy, xx = np.mgrid[0:h, 0:w]
        # a soft-edged patch over ≈ 40 % of the frame, its depth 30…60 % along the edge
        u = (xx / w + 0.6 * yy / h - 0.62) / 0.06
        depth = 0.3 + 0.3 * (yy / max(h - 1, 1))
        t = 1.0 - depth / (1.0 + np.exp(u))
        out = rescale_signal(d, t, rng, gain=gain)
        out = out + 6.0 * frame_noise(d) * (0.3 * xx / w + 0.7 * yy / h)
        if bool(np.all(d == np.round(d))):
            out = np.round(out)
        return np.minimum(out, level), saturation, extra
    if name == "distort":
        from scipy import ndimage

        yy, xx = np.mgrid[0:h, 0:w].astype(float)
        ox, oy = _distort_from(xx, yy, (h, w))
        out = ndimage.map_coordinates(d, [oy, ox], order=1, mode="nearest")
        return out, saturation, extra
    if name == "planet_star":
        if det is None:
            raise ValueError("planet_star needs the original's detections (det=)")
        stamp, flux = star_stamp(d, det, psf_sigma)
        x0, y0 = _empty_place(d.shape, stars_xy, (0.7, 0.35), 8 * psf_sigma)
        r = stamp.shape[0] // 2
        xi, yi = round(x0), round(y0)
        out = d.copy()
        out[yi - r: yi + r + 1, xi - r: xi + r + 1] += stamp
        if bool(np.all(d == np.round(d))):
            out = np.round(out)
        extra["planet_xy"] = (float(xi), float(yi))
        extra["planet_flux"] = flux
        return np.clip(out, float(d.min()), level), level, extra
    if name == "trail":
        yy, xx = np.mgrid[0:h, 0:w]
        dist = np.abs((yy - 0.2 * h) - 0.6 * (xx - 0.1 * w)) / math.hypot(1.0, 0.6)
        out = d + 0.5 * level * np.exp(-0.5 * (dist / psf_sigma) ** 2)
        return np.minimum(out, level), level, extra
    raise ValueError(f"unknown variant {name!r}")


def to_variant(name, x, y, shape):
    """Original pixel positions → the variant's (0-based; ``shape`` the original's)."""
    h, w = shape
    x, y = np.asarray(x, float), np.asarray(y, float)
    if name == "crop":
        return x - w // 4, y - h // 4
    if name == "rot90":   # new[i, j] = old[j, w − 1 − i]
        return y, (w - 1) - x
    if name == "mirror":
        return (w - 1) - x, y
    if name == "bin2":
        return (x - 0.5) / 2.0, (y - 0.5) / 2.0
    if name == "rot37":   # scipy.ndimage.rotate: new[o] = old[c + R(o − c)]
        c, si = math.cos(math.radians(ROT_DEG)), math.sin(math.radians(ROT_DEG))
        cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
        return cx + c * (x - cx) + si * (y - cy), cy - si * (x - cx) + c * (y - cy)
    if name == "distort":
        return _distort_to(x, y, shape)
    return x, y


def from_variant(name, x, y, shape):
    """The inverse of :func:`to_variant`."""
    h, w = shape
    x, y = np.asarray(x, float), np.asarray(y, float)
    if name == "crop":
        return x + w // 4, y + h // 4
    if name == "rot90":
        return (w - 1) - y, x
    if name == "mirror":
        return (w - 1) - x, y
    if name == "bin2":
        return 2.0 * x + 0.5, 2.0 * y + 0.5
    if name == "rot37":
        c, si = math.cos(math.radians(ROT_DEG)), math.sin(math.radians(ROT_DEG))
        cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
        return cx + c * (x - cx) - si * (y - cy), cy + si * (x - cx) + c * (y - cy)
    if name == "distort":
        return _distort_from(x, y, shape)
    return x, y


def scale_factor(name):
    return 2.0 if name == "bin2" else 1.0


def read_wcs(path):
    from astropy.io import fits
    from astropy.wcs import WCS

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return WCS(fits.getheader(path))


def reference(path, solution=None):
    """The original frame, its reference WCS, rms, scale and the positions of its matched
    stars (astrometry.net's ``solution + ".wcs"`` and ``".corr"``; default beside the
    frame)."""
    import os

    from zenith_astrometry.frames import read_frame
    from zenith_astrometry.interop import read_sources

    fr = read_frame(path)
    base = os.path.splitext(path)[0] if solution is None else solution
    ref = read_wcs(base + ".wcs")
    corr = read_sources(base + ".corr")
    px, py = ref.all_world2pix(corr["ra"], corr["dec"], 0)
    rms = float(np.sqrt(np.mean((px - corr["x"]) ** 2 + (py - corr["y"]) ** 2)))
    scale = math.sqrt(abs(np.linalg.det(ref.pixel_scale_matrix))) * 3600.0
    return fr, ref, rms, scale, np.column_stack([np.asarray(corr["x"], float),
                                                 np.asarray(corr["y"], float)])


def frame_facts(fr, with_detections=False):
    """PSF σ, brightest flux and source positions of the original (for the planet); with
    ``with_detections`` also the detections (for ``planet_star``)."""
    from zenith_astrometry.extraction import extract

    det = extract(fr)
    good = np.asarray(det["snr"]) > 20
    fwhm = float(np.median(np.asarray(det["fwhm"])[good])) if good.sum() >= 3 else 3.0
    xy = np.column_stack([np.asarray(det["x"], float), np.asarray(det["y"], float)])
    if with_detections:
        return fwhm / 2.3548, float(np.max(det["flux"])), xy, det
    return fwhm / 2.3548, float(np.max(det["flux"])), xy


def check_ours(res, name, ref, shape0, hull_xy, bound, extra, psf_sigma):
    """How many identified stars are wrong (off the reference beyond the bound inside the
    hull, or the planet / the saturated object paired)."""
    from scipy.spatial import Delaunay

    m = res.stars[np.asarray(res.stars["catalog_row"]) >= 0]
    mx, my = np.asarray(m["x"], float), np.asarray(m["y"], float)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ox, oy = ref.all_world2pix(np.asarray(m["ra_deg"], float),
                                   np.asarray(m["dec_deg"], float), 0, quiet=True)
    qx, qy = to_variant(name, ox, oy, shape0)
    dev = np.hypot(mx - qx, my - qy)
    hx, hy = to_variant(name, hull_xy[:, 0], hull_xy[:, 1], shape0)
    inside = Delaunay(np.column_stack([hx, hy])).find_simplex(np.column_stack([mx, my])) >= 0
    wrong = int((dev[inside] > bound).sum())
    for key, rad in (("planet_xy", 3 * psf_sigma), ("object_xy", 9 * psf_sigma)):
        if key in extra:
            px, py = extra[key]
            wrong += int((np.hypot(mx - px, my - py) <= rad).sum())
    return wrong, float(dev[inside].max()) if inside.any() else 0.0


def write_fits(arr, saturation, path):
    from astropy.io import fits

    hdr = fits.Header()
    if saturation is not None:
        hdr["SATURATE"] = float(saturation)
    fits.PrimaryHDU(arr.astype(np.float32), header=hdr).writeto(path, overwrite=True)


def run_ours(path, ra, dec, scale, *, radius=None, scale_tolerance=None, method="sep"):
    """Our extraction (``method``) + identification (with the extraction-depth retry of the
    identify command; ``radius``: ``--radius``, ``scale_tolerance``: ``--scale-tolerance``,
    default 0.03); (Identification or the SolveError, wall s)."""
    from zenith_astrometry.exceptions import SolveError
    from zenith_astrometry.extraction import extract
    from zenith_astrometry.frames import read_frame
    from zenith_astrometry.identify import identify_frame

    t0 = time.perf_counter()
    fr = read_frame(path)
    det = extract(fr, method)
    try:
        # as the identify command: a refused frame re-extracted once, deeper
        res = identify_frame(det, fr.shape, radec=(ra, dec), scale_arcsec=scale,
                             search_radius_deg=radius,
                             scale_tolerance=0.03 if scale_tolerance is None else
                             scale_tolerance,
                             reextract=lambda t: extract(fr, method, threshold=t))
    except SolveError as exc:
        return exc, time.perf_counter() - t0
    return res, time.perf_counter() - t0
