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
            "trail")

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


def make_variant(name, data, *, saturation, psf_sigma, star_flux_max, stars_xy, seed=0):
    """The variant ``name`` of ``data`` (float array) and its saturation level.

    ``stars_xy``: pixel positions of the catalogue stars the reference puts on the frame
    (the planet goes where none is); ``psf_sigma``: the frame's PSF σ (px);
    ``star_flux_max``: the brightest star's flux (data units).
    Returns (array, saturation level, extra) where ``extra`` holds the planet's position.
    """
    d = np.asarray(data, float)
    rng = np.random.default_rng(seed)
    extra = {}
    if name == "original":
        return d.copy(), saturation, extra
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


def frame_facts(fr):
    """PSF σ, brightest flux and source positions of the original (for the planet)."""
    from zenith_astrometry.extraction import extract

    det = extract(fr)
    good = np.asarray(det["snr"]) > 20
    fwhm = float(np.median(np.asarray(det["fwhm"])[good])) if good.sum() >= 3 else 3.0
    xy = np.column_stack([np.asarray(det["x"], float), np.asarray(det["y"], float)])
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


def run_ours(path, ra, dec, scale):
    """Our extraction + identification (with the extraction-depth retry of the identify
    command); (Identification or the SolveError, wall s)."""
    from zenith_astrometry.exceptions import SolveError
    from zenith_astrometry.extraction import extract
    from zenith_astrometry.frames import read_frame
    from zenith_astrometry.identify import identify_frame

    t0 = time.perf_counter()
    fr = read_frame(path)
    det = extract(fr)
    try:
        # as the identify command: a refused frame re-extracted once, deeper
        res = identify_frame(det, fr.shape, radec=(ra, dec), scale_arcsec=scale,
                             reextract=lambda t: extract(fr, threshold=t))
    except SolveError as exc:
        return exc, time.perf_counter() - t0
    return res, time.perf_counter() - t0
