"""Rendering the simulated images: PSF, sky, detector (part of
:mod:`zenith_astrometry.simulate`, which re-exports every name).

A Moffat PSF integrated over sub-pixels along the star's trail, sky background with a
gradient, Poisson and read noise, gain and bias, 16-bit saturation, hot pixels and cosmic
rays; one frame's rendering job (run in a worker process) and the atomic FITS write.
Pixels 0-based, x the column; the centre of the first pixel is (0, 0).
"""

from __future__ import annotations

import math
import os
import tempfile

import numpy as np

from zenith_astrometry.simulate.scenarios import Scenario


def _moffat_alpha(fwhm, beta):
    return fwhm / (2.0 * math.sqrt(2.0 ** (1.0 / beta) - 1.0))


def render_stars(shape, x, y, flux, fwhm_px, beta=3.0, oversample=3, half_size=None,
                 stamp_fwhm=5.0, batch=24):
    """Render trailed Moffat stars into an image of expected electrons.

    Parameters
    ----------
    shape : (ny, nx)
        Image shape (rows, columns).
    x, y : arrays (n_star, n_sub)
        Pixel positions (0-based, x = column) of each star at equally weighted sub-steps of
        the exposure (the trail); a 1-D array is a single, untrailed position.
    flux : array (n_star,)
        Total electrons of each star (before the stamp truncation).
    fwhm_px, beta : float
        Moffat FWHM (px) and index; the profile integrates to 1 over the plane.
    oversample : int
        Sub-pixel samples per axis: the profile is integrated over each pixel's area.
    half_size : int or None
        Stamp half-size (px); default ``stamp_fwhm``·FWHM plus the longest trail half-length.

    Returns
    -------
    float32 array ``shape``: expected electrons from the stars (no noise).
    """
    ny, nx = shape
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if x.ndim == 1:
        x, y = x[:, None], y[:, None]
    flux = np.asarray(flux, dtype=float)
    img = np.zeros((ny, nx), dtype=np.float64)
    ok = np.all(np.isfinite(x) & np.isfinite(y), axis=1) & np.isfinite(flux) & (flux > 0)
    x, y, flux = x[ok], y[ok], flux[ok]
    if len(flux) == 0:
        return img.astype(np.float32)
    xc = np.round(np.mean(x, axis=1)).astype(int)
    yc = np.round(np.mean(y, axis=1)).astype(int)
    if half_size is None:
        ext = np.max(np.maximum(np.ptp(x, axis=1), np.ptp(y, axis=1))) / 2.0
        half_size = math.ceil(stamp_fwhm * fwhm_px + ext) + 1
    r = int(half_size)
    # keep stars whose stamp touches the image
    vis = (xc + r >= 0) & (xc - r < nx) & (yc + r >= 0) & (yc - r < ny)
    x, y, flux, xc, yc = x[vis], y[vis], flux[vis], xc[vis], yc[vis]
    alpha2 = _moffat_alpha(fwhm_px, beta) ** 2
    norm = (beta - 1.0) / (math.pi * alpha2)
    os_ = int(max(1, oversample))
    sub = (np.arange(os_) + 0.5) / os_ - 0.5          # sub-pixel sample offsets
    grid = np.arange(-r, r + 1)
    # sample coordinates relative to the stamp centre: (S·os,)
    g = (grid[:, None] + sub[None, :]).ravel()
    n_sub = x.shape[1]
    w_sample = 1.0 / (os_ * os_ * n_sub)
    s = 2 * r + 1
    for i0 in range(0, len(flux), batch):
        sl = slice(i0, i0 + batch)
        dx = g[None, None, :] - (x[sl] - xc[sl, None])[:, :, None]     # (b, n_sub, S·os)
        dy = g[None, None, :] - (y[sl] - yc[sl, None])[:, :, None]
        r2 = dy[:, :, :, None] ** 2 + dx[:, :, None, :] ** 2          # (b, n_sub, Sy, Sx)
        q = 1.0 + r2 * (1.0 / alpha2)
        if beta == 3.0:
            prof = 1.0 / (q * q * q)
        elif beta == 2.5:
            prof = 1.0 / (q * q * np.sqrt(q))
        else:
            prof = q ** (-beta)
        prof = prof.sum(axis=1).reshape(-1, s, os_, s, os_).sum(axis=(2, 4))
        stamps = prof * (norm * w_sample) * flux[sl, None, None]
        for k in range(stamps.shape[0]):
            x0, y0 = xc[i0 + k] - r, yc[i0 + k] - r
            xa, xb = max(0, x0), min(nx, x0 + s)
            ya, yb = max(0, y0), min(ny, y0 + s)
            if xa >= xb or ya >= yb:
                continue
            img[ya:yb, xa:xb] += stamps[k, ya - y0:yb - y0, xa - x0:xb - x0]
    return img.astype(np.float32)


def _render_frame_job(job):
    """Worker: expected image → noise → ADU → FITS file (atomic). Returns the path."""
    sc = job["scenario"]
    rng = np.random.default_rng(job["seed"])
    ny, nx = sc.height, sc.width
    expected = render_stars((ny, nx), job["x"], job["y"], job["flux"], job["fwhm"],
                            beta=sc.moffat_beta, oversample=sc.oversample,
                            stamp_fwhm=sc.stamp_fwhm)
    adu = expose(expected, sc, rng, job["hot_idx"], job["hot_e_s"])
    _write_fits(job["path"], adu, job["header"])
    return job["path"]


def sky_electrons_per_px(sc: Scenario) -> float:
    """Mean sky + dark electrons per pixel in one exposure."""
    pix_area = sc.plate_scale_arcsec ** 2
    sky_rate = 10.0 ** (-0.4 * (sc.sky_mag_arcsec2 - sc.zeropoint_mag)) * pix_area
    return (sky_rate + sc.dark_e_s) * sc.exptime_s


def sky_rows(sc: Scenario, ny: int):
    """Expected sky + dark electrons per pixel for each row (the gradient runs along y).

    The linear gradient (total ``sky_gradient`` across the frame) is applied in 64 equal
    row blocks (steps of ``sky_gradient``/64 of the sky), so that each block draws its
    Poisson noise with one scalar mean.
    """
    sky = sky_electrons_per_px(sc)
    nblk = min(64, ny)
    blk = np.minimum((np.arange(ny) * nblk) // ny, nblk - 1)
    frac = (blk + 0.5) / nblk - 0.5
    return sky * (1.0 + sc.sky_gradient * frac), blk


def expose(expected_stars_e, sc: Scenario, rng, hot_idx=None, hot_e_s=None):
    """Noise model: photon (Poisson) noise, read noise, gain, bias, saturation.

    ``expected_stars_e`` are the expected electrons from the stars; the sky (with a
    gradient along y, :func:`sky_rows`) and dark current, hot pixels (flat indices
    ``hot_idx`` with dark rates ``hot_e_s`` in e⁻/s) and cosmic rays are added here.
    The photon counts are exact Poisson draws: Poisson(sky) per row block plus
    Poisson(stars + hot pixels) where those are non-zero (the sum of independent Poisson
    variables is Poisson). Returns uint16 ADU: ``ADU = bias + e⁻ / gain``, rounded, clipped
    to [0, 65535], and every pixel whose charge exceeds the full well is set to the
    saturation level.
    """
    ny, nx = expected_stars_e.shape
    rows, blk = sky_rows(sc, ny)
    e = np.empty((ny, nx), dtype=np.float32)
    for b in np.unique(blk):
        sel = np.nonzero(blk == b)[0]
        e[sel[0]:sel[-1] + 1] = rng.poisson(rows[sel[0]], size=(len(sel), nx))
    extra = np.asarray(expected_stars_e, dtype=np.float32).reshape(-1).copy()
    if hot_idx is not None and len(hot_idx):
        extra[hot_idx] += np.asarray(hot_e_s, np.float32) * np.float32(sc.exptime_s)
    nz = np.flatnonzero(extra > 0)
    ef = e.reshape(-1)
    ef[nz] += rng.poisson(extra[nz].astype(np.float64))
    del extra
    _add_cosmics(e, sc, rng)
    sat_mask = e > sc.full_well_e
    e += rng.standard_normal(e.shape, dtype=np.float32) * np.float32(sc.read_noise_e)
    adu = e / np.float32(sc.gain_e_adu) + np.float32(sc.bias_adu)
    del e
    np.rint(adu, out=adu)
    np.clip(adu, 0, 65535, out=adu)
    adu = adu.astype(np.uint16)
    adu[sat_mask] = saturation_adu(sc)
    return adu


def saturation_adu(sc: Scenario) -> int:
    """The ADU of a saturated pixel (full well or the 16-bit ceiling, whichever is lower)."""
    return int(min(65535, round(sc.bias_adu + sc.full_well_e / sc.gain_e_adu)))


def _add_cosmics(e, sc: Scenario, rng):
    """Cosmic-ray hits: short straight tracks of 1–8 px depositing 300–3000 e⁻ per px."""
    ny, nx = e.shape
    area_cm2 = nx * ny * (sc.pixel_um * 1e-4) ** 2
    n = int(rng.poisson(sc.cosmic_rate_cm2_s * area_cm2 * sc.exptime_s))
    for _ in range(n):
        x0, y0 = rng.uniform(0, nx), rng.uniform(0, ny)
        length = rng.uniform(0.5, 8.0)
        ang = rng.uniform(0, 2 * math.pi)
        m = max(2, int(length * 3))
        t = np.linspace(0, length, m)
        xs = np.clip((x0 + t * math.cos(ang)).astype(int), 0, nx - 1)
        ys = np.clip((y0 + t * math.sin(ang)).astype(int), 0, ny - 1)
        dep = rng.uniform(300, 3000) / 3.0
        np.add.at(e, (ys, xs), dep)


def _publish(tmp, path):
    """Give a finished temp file the usual permissions and move it into place."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


def _write_fits(path, data, header):
    """Write a primary HDU atomically (temp file in the same folder, then os.replace)."""
    from astropy.io import fits

    hdu = fits.PrimaryHDU(data=data, header=header)
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".fits", dir=d)
    os.close(fd)
    try:
        hdu.writeto(tmp, overwrite=True)
        _publish(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
