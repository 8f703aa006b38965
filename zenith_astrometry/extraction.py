"""Star extraction with per-star centroid uncertainties (sep by default, photutils as an option).

The result is the *detections* table of ``docs/architecture.md``: ``x``, ``y`` (0-based pixels,
x the column, the centre of the first pixel at (0, 0)), ``sigma_x``, ``sigma_y`` (px),
``flux`` (data units, background subtracted), ``snr``, ``fwhm`` (px) and ``flags`` (bit mask,
:data:`FLAGS`); extra columns ``a``, ``b`` (px, PSF second-moment semi-axes), ``theta`` (deg,
from +x toward +y), ``elongation`` (a/b), ``peak`` and ``npix``. Rows are sorted by flux,
brightest first.

Detection threshold
    sep's background mesh (``sep.Background``) is subtracted; the frame is matched-filtered
    once (a Gaussian of the PSF's FWHM, separable: two 1-D passes in blocks of rows, into
    an array reused from frame to frame) and ``sep.extract`` segments the filtered frame
    (no filter of its own) where it is ``threshold`` (default 5) σ above the background,
    σ being the noise of the *filtered* frame: its white-noise value rms·sqrt(Σk²) times a
    ratio measured on the filtered frame itself (its 3σ-clipped rms in units of the
    background rms on sampled tiles), so correlated noise of debayered or compressed
    images is included. Where the filtered background is off zero (a skewed or quantised
    frame whose mode-based background is not its mean: ≥ 0.1 σ of the filtered noise),
    ``detection="auto"`` thresholds each pixel at the filtered frame's own local level and
    noise instead, from sep's background mesh of its values every 6 px, bilinear between
    the cells (``detection="sampled"``: the filtered frame divided by that level in
    place, no threshold map); where that offset exceeds 1 σ (8-bit skies clipped at their
    dark level) the filtered frame gets a full background mesh of its own
    (``detection="measured"``). ``benchmarks/bench_extraction_detection.py`` (completeness
    and false detections against the simulator's truth) puts the three on one curve
    (docs/benchmarks.md); ``bench_extraction.py --detection both``: the same centroid
    accuracy for all three. Nothing is tuned to a particular camera: a frame's own noise
    sets the threshold, and the PSF width is estimated from the frame when not given (the
    whole frame's detection with a guess, kept where the guess stands, else one detection
    more with the measured width). Pixels are float32 (what sep computes in); the caller's
    array is never modified.

Single-pixel events
    Hot pixels and cosmic-ray hits are flagged ``sharp`` (:func:`sharp_events`: the 8
    neighbours' excess consistent with zero and inconsistent with the frame's own PSF at
    the frame's noise); they never set the frame's PSF width, and identification never
    pairs them.

Centroids (sep)
    Windowed centroids (``sep.winpos``, SExtractor's XWIN/YWIN) with a Gaussian window of
    σ_w = k·σ_PSF, σ_PSF = 2·r50/2.3548 (r50 the half-flux radius; the frame's median for
    faint stars) and k from :func:`optimal_window_factor` (the minimum-variance window for
    the star's flux and the local noise: k = 1, the matched filter and maximum-likelihood
    estimate, for background-limited stars; wider for photon-limited ones). Only the
    detections that are not ``sharp`` (told first, from their peak pixels) are measured
    with the window; a ``sharp`` row keeps sep's isophotal barycentre and shape.

Centroid uncertainty (sep)
    Linear error propagation of the windowed-centroid equation
    ``Σ w_i I_i (x_i − x) = 0`` (w_i the window at the solution):
    ``σ_x² = Σ w_i² (x_i − x)² σ_i² / D_x²`` with
    ``D_x = Σ w_i I_i − Σ w_i I_i (x_i − x)²/σ_w²`` and the per-pixel variance
    σ_i² = c²·(background rms)² + max(I_i, 0)/gain (c ≥ 1 the measured noise-correlation
    factor; the photon term only where the gain is known). For a Gaussian star with
    σ_w = σ_PSF it reduces to the Cramér–Rao bound ``8π σ⁴ b / F²`` in the
    background-limited regime. Validated against simulations in
    ``tests/test_extraction.py`` and ``benchmarks/bench_extraction.py``.

photutils
    Segmentation of the matched-filtered frame (``detect_sources``, ``deblend_sources``),
    the frame's PSF width from its bright stars (``photutils.psf.fit_fwhm``) and a weighted
    circular-Gaussian PSF fit per star (``photutils.psf.fit_2dgaussian``, width fixed);
    centroid errors from the fit covariance.

Trailed stars
    A zenith camera does not track; every star is trailed along the diurnal motion. The
    ``elongated`` flag (a/b > :data:`ELONGATED_RATIO`) is informative only and never a reason
    to reject a star.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import warnings

import numpy as np
from astropy.table import Table
from scipy import ndimage
from scipy.special import erf

from zenith_astrometry.exceptions import InputError

log = logging.getLogger(__name__)

__all__ = [
    "ELONGATED_RATIO",
    "FLAGS",
    "centroid_crb",
    "clipped_sky_sigma",
    "extract",
    "flag_names",
    "optimal_window_factor",
    "release_workspace",
    "sharp_events",
]

#: detection flag bits (the ``flags`` column)
FLAGS: dict[str, int] = {
    "saturated": 1,    # a pixel of the star reaches the saturation level
    "edge": 2,         # the centroid window (4 σ_w) or the isophote touches the frame edge
    "blended": 4,      # deblended from, or overlapping with, a neighbour
    "elongated": 8,    # a/b > ELONGATED_RATIO: normal for a trailed zenith-camera star
    "centroid": 16,    # the windowed centroid failed or ran away; isophotal position kept
    "sharp": 32,       # a single-pixel event (hot pixel, cosmic-ray hit): not the frame's PSF
}

#: a/b above which a star is flagged ``elongated`` (informative only)
ELONGATED_RATIO = 1.5

_COLUMNS = ("x", "y", "sigma_x", "sigma_y", "flux", "snr", "fwhm", "flags")
FWHM_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))


def flag_names(value: int) -> list[str]:
    """Names of the :data:`FLAGS` bits set in ``value``."""
    return [k for k, bit in FLAGS.items() if int(value) & bit]


def _empty_table():
    t = Table(names=(*_COLUMNS, "a", "b", "theta", "elongation", "peak", "npix"),
              dtype=(float,) * 7 + (np.int32,) + (float,) * 5 + (np.int32,))
    return t


def _background(data, mask, box):
    import sep

    h, w = data.shape
    box = int(min(box, max(16, min(h, w) // 4)))
    return sep.Background(data, mask=mask, bw=box, bh=box, fw=3, fh=3)


def _detection_image(sub, fwhm, mask, box):
    """photutils engine: the matched-filtered frame in units of its own local noise.

    The noise is measured on the filtered frame itself (sigma-clipped rms in a background
    mesh), so spatially correlated noise (debayered colour, compression, banding) and its
    variation over the frame set the threshold, not a white-noise assumption.
    """
    from astropy.stats import SigmaClip
    from photutils.background import Background2D, MedianBackground, StdBackgroundRMS

    sig = max(fwhm / FWHM_SIGMA, 0.5)
    filt = np.empty(sub.shape, dtype=np.float32)
    ndimage.gaussian_filter(sub, sig, truncate=3.0, mode="nearest", output=filt)
    h, w = filt.shape
    bx = int(min(box, max(16, min(h, w) // 4)))
    kw = dict(filter_size=3, mask=mask, sigma_clip=SigmaClip(3.0),
              bkg_estimator=MedianBackground(), bkg_rms_estimator=StdBackgroundRMS())
    try:
        b = Background2D(filt, bx, **kw)
    except ValueError:  # crowded boxes: keep every box (sigma clipping still applies)
        b = Background2D(filt, bx, exclude_percentile=100.0, **kw)
    back, rms = b.background, b.background_rms
    good = rms > 0
    if not good.any():
        raise InputError("the frame has no measurable noise (constant or empty image)")
    rms = np.where(good, rms, np.median(rms[good]))
    return np.ascontiguousarray((filt - back) / rms), rms


def _noise_correlation(rms_raw, rms_filt, fwhm):
    """Ratio of the measured filtered-frame noise to its white-noise prediction (≥ 1).

    For independent pixels the matched filter k reduces the rms by sqrt(Σ k²). A larger
    measured ratio means spatially correlated noise (debayering, compression, banding); the
    centroid variances, which assume independent pixels, are inflated by its square.
    """
    sig = max(fwhm / FWHM_SIGMA, 0.5)
    n = math.ceil(3 * sig) * 2 + 1
    delta = np.zeros((n, n))
    delta[n // 2, n // 2] = 1.0
    k = ndimage.gaussian_filter(delta, sig, truncate=3.0, mode="constant")
    # the rms maps are smooth meshes: a sparse sample gives their medians
    pred = float(np.median(rms_raw[::8, ::8])) * math.sqrt((k * k).sum())
    return max(1.0, float(np.median(rms_filt[::8, ::8])) / pred)


def noise_floor(data, mask=None, quantisation_var=None):
    """(σ_sky, q): the floor of a pixel's variance for the centroid σ of either engine —
    σ_sky the noise of a sky clipped at the frame's minimum (:func:`clipped_sky_sigma`, 0 if
    it is not clipped: the rms of clipped values is far too small) and q the rounding
    variance of integer data (``FrameData.quantisation_var``, 0 if none)."""
    return (clipped_sky_sigma(data, mask) or 0.0, float(quantisation_var or 0.0))


def pixel_variance(rms, corr=1.0, floor=None):
    """The sky part of a pixel's variance, max((c·rms)², σ_sky², q) (float64; ``floor`` =
    (σ_sky, q) from :func:`noise_floor`, None for none), to which the star's photon term
    signal/gain is added where the gain is known: the one noise model of the centroid σ
    (both engines) and of :func:`sharp_events`."""
    v = (corr * np.asarray(rms, dtype=np.float64)) ** 2
    if floor is not None:
        v = np.maximum(v, max(floor[0] ** 2, floor[1]))
    return v


#: pixels of the stacked cutouts of one pass of :func:`_window_sigma_and_moments`
WINDOW_CHUNK = 1 << 18


def _window_sigma_and_moments(sub, rms, x, y, sw, corr=1.0, gain=None, floor=None):
    """Error propagation of the windowed centroid and windowed second moments.

    ``floor`` = (σ_sky, q): the per-pixel variance is max((c·rms)², σ_sky², q) (+ the
    photon term), σ_sky the clipped sky's noise measured from its lowest levels
    (:func:`clipped_sky_sigma`, 0 if none; a per-pixel σ itself: the correlation factor c
    of a clipped frame is measured against the clipped rms and mostly undoes its bias) and
    q the rounding variance of integer data (``FrameData.quantisation_var``, 0 if none).

    Each star's box of ±⌈4σ_w⌉ px about its rounded position (the pixels within 4σ_w of
    it weighted, those beyond the frame left out). Stars of one box size are measured
    together, their boxes stacked (at most :data:`WINDOW_CHUNK` pixels a pass): one numpy
    pass for all, no loop over stars.

    Returns sigma_x, sigma_y, and the PSF second moments (cxx, cyy, cxy) corrected for the
    window (Gaussian approximation), all per star.
    """
    h, w = sub.shape
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    sw = np.asarray(sw, dtype=np.float64)
    n = len(x)
    sx = np.full(n, np.nan)
    sy = np.full(n, np.nan)
    mom = np.full((n, 3), np.nan)
    if n == 0:
        return sx, sy, mom
    rad = np.ceil(4.0 * sw).astype(int)
    xi = np.rint(x).astype(int)  # halves to even, as round()
    yi = np.rint(y).astype(int)
    for r in np.unique(rad):
        idx = np.flatnonzero(rad == r)
        side = 2 * r + 1
        o = np.arange(-r, r + 1)
        for c0 in range(0, len(idx), max(1, WINDOW_CHUNK // (side * side))):
            k = idx[c0:c0 + max(1, WINDOW_CHUNK // (side * side))]
            px = xi[k][:, None] + o[None, :]          # (m, side) columns
            py = yi[k][:, None] + o[None, :]          # (m, side) rows
            inx = (px >= 0) & (px < w)
            iny = (py >= 0) & (py < h)
            pxc = np.clip(px, 0, w - 1)
            pyc = np.clip(py, 0, h - 1)
            img = sub[pyc[:, :, None], pxc[:, None, :]].astype(np.float64)
            v = pixel_variance(rms[pyc[:, :, None], pxc[:, None, :]], corr, floor)
            if gain:
                v = v + np.maximum(img, 0.0) / gain
            dx = (px - x[k][:, None])[:, None, :]     # (m, 1, side)
            dy = (py - y[k][:, None])[:, :, None]     # (m, side, 1)
            s2 = (sw[k] ** 2)[:, None, None]
            r2 = dx * dx + dy * dy
            inside = (r2 <= (4.0 * sw[k])[:, None, None] ** 2) & iny[:, :, None] & \
                inx[:, None, :]
            wgt = np.exp(-0.5 * r2 / s2) * inside
            wi = wgt * img
            swi = wi.sum(axis=(1, 2))
            wxx = (wi * dx * dx).sum(axis=(1, 2))
            wyy = (wi * dy * dy).sum(axis=(1, 2))
            wxy = (wi * dx * dy).sum(axis=(1, 2))
            s2 = s2[:, 0, 0]
            good = swi > 0
            ww = wgt * wgt * v
            with np.errstate(divide="ignore", invalid="ignore"):
                dxx = swi - wxx / s2
                dyy = swi - wyy / s2
                ex = good & (dxx > 0)
                ey = good & (dyy > 0)
                sx[k[ex]] = np.sqrt((ww * dx * dx).sum(axis=(1, 2))[ex]) / dxx[ex]
                sy[k[ey]] = np.sqrt((ww * dy * dy).sum(axis=(1, 2))[ey]) / dyy[ey]
                # windowed moments m of a Gaussian source of covariance C under a window
                # s²·I: m = C s² (C + s² I)⁻¹  =>  C = m s² (s² I − m)⁻¹
                mxx, myy, mxy = wxx / swi, wyy / swi, wxy / swi
                ax, ay = s2 - mxx, s2 - myy
                det = ax * ay - mxy * mxy
                ok = good & (det != 0) & np.isfinite(det)
                f = s2 / det
                # (s² I − m)⁻¹ = [[ay, mxy], [mxy, ax]] / det
                cxx = (mxx * ay + mxy * mxy) * f
                cyy = (mxy * mxy + myy * ax) * f
                cxy = (mxx * mxy + mxy * ax) * f
            mom[k[ok], 0] = cxx[ok]
            mom[k[ok], 1] = cyy[ok]
            mom[k[ok], 2] = cxy[ok]
    return sx, sy, mom


def _shape_from_moments(mom):
    cxx, cyy, cxy = mom[:, 0], mom[:, 1], mom[:, 2]
    tr = 0.5 * (cxx + cyy)
    d = np.sqrt(np.maximum(0.25 * (cxx - cyy) ** 2 + cxy**2, 0.0))
    l1, l2 = tr + d, tr - d
    with np.errstate(invalid="ignore"):
        a = np.sqrt(np.where(l1 > 0, l1, np.nan))
        b = np.sqrt(np.where(l2 > 0, l2, np.nan))
    theta = 0.5 * np.degrees(np.arctan2(2 * cxy, cxx - cyy))
    return a, b, theta


def centroid_crb(flux, background, sigma_x, sigma_y=None, theta_deg=0.0, *, read_noise=0.0,
                 gain=1.0, x0=0.0, y0=0.0, half=None):
    """Cramér–Rao bound of the centroid of a pixelised elliptical Gaussian star.

    The expected counts in pixel i are ``μ_i = B + F·∫_pixel PSF`` (electrons); the noise is
    Poisson plus Gaussian read noise, so ``Var_i = μ_i + RN²``. The Fisher information of
    (x0, y0) (flux and background treated as known; freeing them changes little for a
    symmetric PSF) is ``I = Σ ∇μ_i ∇μ_iᵀ / Var_i``; the bound is ``sqrt(diag(I⁻¹))``.

    Parameters
    ----------
    flux : total star flux F (data units; multiplied by ``gain`` to electrons).
    background : sky level per pixel B (data units).
    sigma_x, sigma_y : PSF Gaussian σ along its axes (px) before pixelisation.
    theta_deg : orientation of the σ_x axis from +x toward +y (deg).
    read_noise : read noise (electrons).
    gain : electrons per data unit.
    x0, y0 : sub-pixel position of the star relative to a pixel centre.

    Returns
    -------
    (sigma_x_crb, sigma_y_crb) in pixels.
    """
    sigma_y = sigma_x if sigma_y is None else sigma_y
    fe, be = flux * gain, background * gain
    if half is None:
        half = math.ceil(6 * max(sigma_x, sigma_y)) + 2
    # Oversample each pixel to integrate a rotated Gaussian: 5×5 sub-pixels per pixel,
    # exact erf integration when the PSF is axis-aligned.
    t = math.radians(theta_deg)
    pix = np.arange(-half, half + 1, dtype=float)
    if abs(math.sin(2 * t)) < 1e-12:
        sx, sy = (sigma_x, sigma_y) if abs(math.cos(t)) > 0.5 else (sigma_y, sigma_x)

        def prof(c, s):
            e0 = erf((pix - 0.5 - c) / (math.sqrt(2) * s))
            e1 = erf((pix + 0.5 - c) / (math.sqrt(2) * s))
            g0 = np.exp(-0.5 * ((pix - 0.5 - c) / s) ** 2)
            g1 = np.exp(-0.5 * ((pix + 0.5 - c) / s) ** 2)
            p = 0.5 * (e1 - e0)
            dp = -(g1 - g0) / (math.sqrt(2 * math.pi) * s)  # d p / d c
            return p, dp

        px, dpx = prof(x0, sx)
        py, dpy = prof(y0, sy)
        mu = be + fe * py[:, None] * px[None, :]
        gx = fe * py[:, None] * dpx[None, :]
        gy = fe * dpy[:, None] * px[None, :]
    else:
        k = 7
        sub = (np.arange(k) + 0.5) / k - 0.5
        xx = (pix[None, :, None, None] + sub[None, None, None, :]) - x0
        yy = (pix[:, None, None, None] + sub[None, None, :, None]) - y0
        c, s = math.cos(t), math.sin(t)
        u = c * xx + s * yy
        v = -s * xx + c * yy
        g = np.exp(-0.5 * (u**2 / sigma_x**2 + v**2 / sigma_y**2)) / (
            2 * math.pi * sigma_x * sigma_y * k * k)
        # u = c·(X − x0) + s·(Y − y0), v = −s·(X − x0) + c·(Y − y0)
        dgx = g * (u * c / sigma_x**2 - v * s / sigma_y**2)
        dgy = g * (u * s / sigma_x**2 + v * c / sigma_y**2)
        mu = be + fe * g.sum(axis=(2, 3))
        gx = fe * dgx.sum(axis=(2, 3))
        gy = fe * dgy.sum(axis=(2, 3))
    var = mu + read_noise**2
    fisher = np.array([[(gx * gx / var).sum(), (gx * gy / var).sum()],
                       [(gx * gy / var).sum(), (gy * gy / var).sum()]])
    cov = np.linalg.inv(fisher)
    return float(math.sqrt(cov[0, 0])), float(math.sqrt(cov[1, 1]))


def optimal_window_factor(flux, var_pix, sigma_psf, gain=None):
    """Window width σ_w / σ_PSF that minimises the windowed-centroid variance.

    For a Gaussian star (flux F, width s) on a background of per-pixel variance v, a
    Gaussian window of width t gives (continuous limit, per axis)

        Var = [v·π t⁴/2 + (F/g)·a⁴/s²] / [F c²/s² · (1 − c²/t²)]²,
        1/a² = 2/t² + 1/s²,  1/c² = 1/t² + 1/s²,

    (the second numerator term is the star's own photon noise, present when the gain g is
    known). Background-limited stars want t = s (the matched filter); photon-limited ones
    a wider window (t → ∞ is the plain first moment). Searched over t/s in [0.8, 3].
    """
    k = np.linspace(0.8, 3.0, 45)[:, None]
    F = np.maximum(np.asarray(flux, float), 1e-9)[None, :]
    v = np.maximum(np.asarray(var_pix, float), 1e-30)[None, :]
    s = np.asarray(sigma_psf, float)[None, :]
    t = k * s
    a2 = 1.0 / (2.0 / t**2 + 1.0 / s**2)
    c2 = 1.0 / (1.0 / t**2 + 1.0 / s**2)
    photon = (F / gain) * a2**2 / s**2 if gain else 0.0
    var = (v * math.pi * t**4 / 2.0 + photon) / (F * c2 / s**2 * (1.0 - c2 / t**2)) ** 2
    return k[np.argmin(var, axis=0), 0]


#: the expected number of real stars per frame that the sharpness test may flag
#: (:func:`sharp_events`: the per-detection bound is k = max(3, Φ⁻¹(1 − α/n)) σ)
SHARP_ALPHA = 0.01
#: neighbourhood SNR above which a detection that is not single-pixel-consistent measures
#: the frame's PSF for :func:`sharp_events` (its neighbour/peak ratio to ≈ 10 %)
SHARP_REF_SNR = 10.0
#: Gaussian σ (px) grid on which the neighbour/peak ratio is inverted
_SHARP_S = np.geomspace(0.15, 10.0, 160)


def _neighbour_ratio(s, dx, dy):
    """Expected Σ(8 neighbours)/peak of a pixel-integrated Gaussian of σ ``s`` whose centre
    is offset by (dx, dy) (|d| ≤ ½) from the centre of its peak pixel; broadcasts."""
    from scipy.special import ndtr

    def frac(d):  # fractions in the pixels −1, 0, +1 along one axis
        lo = [ndtr((k - 0.5 - d) / s) for k in (-1, 0, 1)]
        hi = [ndtr((k + 0.5 - d) / s) for k in (-1, 0, 1)]
        return [b - a for a, b in zip(lo, hi)]

    fx, fy = frac(dx), frac(dy)
    return (fx[0] + fx[1] + fx[2]) * (fy[0] + fy[1] + fy[2]) / (fx[1] * fy[1]) - 1.0


def _ring2_ratio(s, dx, dy):
    """Expected Σ(the 16 pixels at Chebyshev distance 2)/Σ(the 3×3) of a pixel-integrated
    Gaussian of σ ``s`` offset by (dx, dy) (|d| ≤ ½) from the centre of its peak pixel."""
    from scipy.special import ndtr

    def frac(d):  # fractions in the pixels −2 … +2 along one axis
        return [ndtr((k + 0.5 - d) / s) - ndtr((k - 0.5 - d) / s) for k in (-2, -1, 0, 1, 2)]

    fx, fy = frac(dx), frac(dy)
    c3 = (fx[1] + fx[2] + fx[3]) * (fy[1] + fy[2] + fy[3])
    c5 = sum(fx) * sum(fy)
    return (c5 - c3) / c3


def sharp_events(sub, x, y, rms, *, corr=1.0, gain=None, floor=None, mask=None,
                 saturated=None, ring=3, alpha=SHARP_ALPHA):
    """Detections that are single-pixel events (hot pixels, cosmic-ray hits), not stars.

    Each detection's peak pixel (the brightest of the 3×3 pixels at its position) and its 8
    neighbours are measured above the local sky m (the median of the square ring of pixels
    at Chebyshev distance ``ring`` from the peak: ``sub`` is background-subtracted, but a
    mesh background need not follow the sky at every pixel): P = peak − m, S = Σ neighbours
    − 8m. They are compared with two hypotheses at the frame's own per-pixel noise
    v = max((c·rms)², σ_sky², q) (+ the photon term signal/gain where the gain is known;
    ``floor`` = (σ_sky, q) as in the centroid σ), the ring median's own variance
    u = (π/2)·v/n_ring included:

    * a single-pixel event: S = 0. *Consistent* when S < k·sqrt(8v + 64u) (k below).
    * the frame's PSF: S = ρ·P, ρ the neighbour/peak ratio of a pixel-integrated Gaussian
      of width s centred on the peak pixel (the sharpest sub-pixel phase: the ratio only
      grows off-centre). s is measured on the frame: every detection that is not
      single-pixel-consistent, unsaturated and unmasked, with S above
      :data:`SHARP_REF_SNR` σ, gives its own s from its ratio at its own centroid phase;
      the PSF's lower bound s_ref = median − 3 robust σ of those (the PSF's spread over the
      frame and the ratios' noise) with ≥ 5 such stars; with 1–4 (a sparse frame) the
      smallest of their widths less 3 × its own measurement error (the ratio's noise at
      the frame's per-pixel noise, through the ratio curve) — their spread over the frame
      cannot be measured, so a star sharper than every PSF star by more than that could be
      flagged; with none, nothing is tested. *Inconsistent* when
      S − ρ_ref·P < −k·σ, σ² = 8v + ρ_ref·P/g + ρ_ref²(v + P/g) + (8 − ρ_ref)²u,
      k = max(3, Φ⁻¹(1 − α/n)) for n detections tested: at most α real stars per frame
      flagged in expectation.

    A detection both consistent with a single pixel and inconsistent with the PSF is
    sharp. Where the PSF is so undersampled (ρ_ref small) that the two cannot be told
    apart at a detection's SNR the second test fails and nothing is flagged; with no PSF
    star nothing is flagged. A single saturated pixel is tested as any other
    (its clipped P only weakens the test); detections whose ring leaves the frame or with a
    masked pixel in the 3×3 are not tested (masked ring pixels are left out of m).

    **Clusters of 2–4 pixels** (a cosmic ray's short track, a hot pixel pair) are not
    single-pixel events; the same two tests one ring out catch those that fit inside a
    3×3 (of the nine holding the peak, the one of largest sum: a star's is centred on its
    peak pixel): C = Σ 3×3 − 9m, T = Σ(the 16 pixels around it) − 16m; *compact* when
    T < k·sqrt(16v + 256u), *inconsistent with the PSF* when T − τ_ref·C < −k·σ_T, τ_ref
    the ring/core ratio of the pixel-integrated Gaussian of width s_ref at its sharpest
    (centred) phase, σ_T² = 16v + T⁺/g + τ_ref²(9v + C⁺/g) + (16 − 9τ_ref)²u; tested where
    the sky ring lies outside the 5×5 and the detection is unsaturated (no masked pixel in
    the 5×5). A star of width ≥ s_ref has T ≥ τ_ref·C on average, so the same k bounds the
    real stars flagged; a PSF so sharp that τ_ref·C is within the noise (undersampled)
    flags nothing.

    Parameters
    ----------
    sub : 2-D array
        Background-subtracted frame, ``sub[y, x]``.
    x, y : arrays
        Detection positions (0-based px, x the column).
    rms : 2-D array
        The background rms map (same shape as ``sub``).
    corr : float
        Noise-correlation factor c (≥ 1) of the frame.
    gain : float, optional
        Electrons per data unit (photon term); unknown → sky noise only.
    floor : (float, float), optional
        (σ_sky of a clipped sky, rounding variance q of integer data).
    mask, saturated : bool arrays, optional
        Bad pixels (not tested) and saturated pixels (not used as PSF stars).
    ring : int
        Chebyshev radius (px, ≥ 2) of the local-sky ring: outside the PSF's core (the
        caller gives ≈ 1.5 FWHM).
    alpha : float
        Expected number of real stars flagged per frame.

    Returns
    -------
    sharp : bool array
        True for the single-pixel events.
    info : dict
        ``psf_sigma_ref`` (s_ref, px, or None), ``psf_sigma_median``, ``n_psf_stars``,
        ``k_sigma``, ``n_tested``, ``n_sharp`` (all sharp detections), ``n_cluster``
        (those of them that are 2–4-pixel clusters), ``ring``.
    """
    from scipy.special import ndtri  # Φ⁻¹ (scipy.stats is 0.9 s to import)

    x = np.asarray(x, float)
    y = np.asarray(y, float)
    n = len(x)
    R = max(2, int(ring))
    sharp = np.zeros(n, dtype=bool)
    info = dict(psf_sigma_ref=None, psf_sigma_median=None, n_psf_stars=0, k_sigma=None,
                n_tested=0, n_sharp=0, n_cluster=0, ring=R)
    if n == 0:
        return sharp, info
    h, w = sub.shape
    ix = np.rint(np.nan_to_num(x, nan=-1e6)).astype(int)
    iy = np.rint(np.nan_to_num(y, nan=-1e6)).astype(int)
    ok = (ix >= R + 1) & (ix < w - R - 1) & (iy >= R + 1) & (iy < h - R - 1)
    ix, iy = np.where(ok, ix, R + 1), np.where(ok, iy, R + 1)
    o = np.arange(-1, 2)
    oy, ox = (a.ravel() for a in np.meshgrid(o, o, indexing="ij"))
    # the peak pixel among the 3×3 at the position, then the 3×3 about the peak
    j = np.argmax(sub[iy[:, None] + oy, ix[:, None] + ox], axis=1)
    py, px = iy + oy[j], ix + ox[j]
    n9 = sub[py[:, None] + oy, px[:, None] + ox].astype(np.float64)
    g = np.arange(-R, R + 1)
    gy, gx = (a.ravel() for a in np.meshgrid(g, g, indexing="ij"))
    edge = np.maximum(np.abs(gy), np.abs(gx)) == R
    ry, rx = py[:, None] + gy[edge], px[:, None] + gx[edge]
    rv = sub[ry, rx].astype(np.float64)
    if mask is not None:
        ok &= ~mask[py[:, None] + oy, px[:, None] + ox].any(axis=1)
        rv = np.where(mask[ry, rx], np.nan, rv)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-masked ring
        m = np.nanmedian(rv, axis=1)
    n_ring = np.maximum(np.isfinite(rv).sum(axis=1), 1)
    ok &= np.isfinite(m)
    m = np.nan_to_num(m)
    peak = n9[:, 4] - m
    nsum = n9.sum(axis=1) - n9[:, 4] - 8.0 * m
    sat = np.zeros(n, dtype=bool)
    if saturated is not None:
        sat = saturated[py[:, None] + oy, px[:, None] + ox].any(axis=1)
    v = pixel_variance(rms[py, px], corr, floor)
    u = 0.5 * math.pi * v / n_ring
    ph = 1.0 / gain if gain else 0.0
    k = max(3.0, -float(ndtri(alpha / max(int(ok.sum()), 1))))
    single = nsum < k * np.sqrt(8.0 * v + 64.0 * u)
    snr_n = nsum / np.sqrt(8.0 * v + 64.0 * u + ph * np.maximum(nsum, 0.0))
    ref = ok & ~single & ~sat & (peak > 0) & (snr_n > SHARP_REF_SNR)
    info["n_tested"] = int(ok.sum())
    info["n_psf_stars"] = int(ref.sum())
    if ref.sum() < 1:
        return sharp, info
    # each PSF star's Gaussian width from its ratio at its own centroid phase
    dx = np.clip(x[ref] - px[ref], -0.5, 0.5)[:, None]
    dy = np.clip(y[ref] - py[ref], -0.5, 0.5)[:, None]
    grid = _neighbour_ratio(_SHARP_S[None, :], dx, dy)  # increasing in s
    r = (nsum[ref] / peak[ref])[:, None]
    j_s = np.clip((grid < r).sum(axis=1), 0, len(_SHARP_S) - 1)
    si = _SHARP_S[j_s]
    med = float(np.median(si))
    if ref.sum() >= 5:
        spread = 1.4826 * float(np.median(np.abs(si - med)))
        s_ref = med - 3.0 * spread
    else:
        # 1–4 PSF stars: their spread cannot be measured; the bound is the smallest width
        # less 3 × its own measurement error (the ratio's noise through the ratio curve)
        vr, pr, sr = v[ref], peak[ref], nsum[ref]
        ur = u[ref]
        rr = sr / pr
        var_s = 8.0 * vr + 64.0 * ur + ph * np.maximum(sr, 0.0)
        var_p = vr + ur + ph * np.maximum(pr, 0.0)
        var_r = (var_s - 2.0 * rr * 8.0 * ur + rr * rr * var_p) / (pr * pr)
        lo_j, hi_j = np.maximum(j_s - 1, 0), np.minimum(j_s + 1, len(_SHARP_S) - 1)
        rows = np.arange(len(j_s))
        slope = (grid[rows, hi_j] - grid[rows, lo_j]) / np.maximum(
            _SHARP_S[hi_j] - _SHARP_S[lo_j], 1e-12)
        sig_s = np.sqrt(np.maximum(var_r, 0.0)) / np.maximum(slope, 1e-12)
        s_ref = float(np.min(si - 3.0 * sig_s))
    info["psf_sigma_median"] = med
    if not s_ref > _SHARP_S[0]:
        return sharp, info
    info["psf_sigma_ref"] = s_ref
    rho = float(_neighbour_ratio(s_ref, 0.0, 0.0))
    info["k_sigma"] = k
    pp = np.maximum(peak, 0.0)
    var = 8.0 * v + ph * rho * pp + rho * rho * (v + ph * pp) + (8.0 - rho) ** 2 * u
    z = (nsum - rho * peak) / np.sqrt(var)
    sharp = ok & single & (z < -k)
    if R >= 3:  # clusters of 2–4 px inside a 3×3 (the sky ring beyond its 5×5)
        # the 3×3 with the largest sum among those holding the peak: a star's is centred
        # on its peak pixel (the sharpest phase), a 3-px-long track's on its middle
        b9 = np.stack([sub[(py + dy)[:, None] + oy, (px + dx)[:, None] + ox].sum(axis=1)
                       for dy, dx in zip(oy, ox)], axis=1)
        jc = np.argmax(b9, axis=1)
        cy_, cx_ = py + oy[jc], px + ox[jc]
        g5 = np.arange(-2, 3)
        qy, qx = (a.ravel() for a in np.meshgrid(g5, g5, indexing="ij"))
        ring2 = np.maximum(np.abs(qy), np.abs(qx)) == 2
        n25 = sub[cy_[:, None] + qy, cx_[:, None] + qx].astype(np.float64)
        core = n25[:, ~ring2].sum(axis=1) - 9.0 * m
        t2 = n25[:, ring2].sum(axis=1) - 16.0 * m
        inside = np.maximum(np.abs(cy_ - py), np.abs(cx_ - px)) + 2 < R
        tau = float(_ring2_ratio(s_ref, 0.0, 0.0))
        compact = t2 < k * np.sqrt(16.0 * v + 256.0 * u)
        cp, tp = np.maximum(core, 0.0), np.maximum(t2, 0.0)
        var2 = 16.0 * v + ph * tp + tau * tau * (9.0 * v + ph * cp) + (16.0 - 9.0 * tau) ** 2 * u
        z2 = (t2 - tau * core) / np.sqrt(var2)
        cluster = ok & inside & ~single & ~sat & compact & (z2 < -k)
        if mask is not None:
            cluster &= ~mask[cy_[:, None] + qy, cx_[:, None] + qx].any(axis=1)
        info["n_cluster"] = int(cluster.sum())
        sharp |= cluster
    info["n_sharp"] = int(sharp.sum())
    return sharp, info


def _flags_common(n, x, y, sw, shape, seg, sat_mask, nlabels_idx, elong, blended):
    h, w = shape
    flags = np.zeros(n, dtype=np.int32)
    r = 4.0 * sw
    edge = (x - r < -0.5) | (y - r < -0.5) | (x + r > w - 0.5) | (y + r > h - 0.5)
    flags[edge] |= FLAGS["edge"]
    if sat_mask is not None and seg is not None:
        counts = np.bincount(seg[sat_mask].ravel(), minlength=seg.max() + 1)
        flags[counts[nlabels_idx] > 0] |= FLAGS["saturated"]
    flags[np.nan_to_num(elong, nan=1.0) > ELONGATED_RATIO] |= FLAGS["elongated"]
    flags[blended] |= FLAGS["blended"]
    return flags


def extract(data, method="sep", *, threshold=5.0, fwhm=None, minarea=3, mask=None,
            saturation=None, saturated=None, gain=None, background_box=64,
            deblend=True, max_sources=None, detection="auto", overwrite=False,
            quantisation_var=None) -> Table:
    """Detect stars and measure centroids, fluxes and centroid uncertainties.

    Parameters
    ----------
    data : 2-D array or :class:`~zenith_astrometry.frames.FrameData`
        The frame, ``data[y, x]``. A FrameData supplies ``saturated``/``saturation``,
        ``gain``, ``quantisation_var`` and its bad pixels as ``mask`` (the instrument
        file's mask, its dark already subtracted by :mod:`~zenith_astrometry.frames`)
        unless they are given here.
    method : {'sep', 'photutils'}
        Extraction engine (see the module docstring).
    threshold : float
        Detection threshold in σ of the matched-filtered frame's own noise.
    fwhm : float, optional
        PSF FWHM (px) for the matched filter; estimated from the frame when omitted.
    minarea : int
        Minimum number of connected pixels above threshold in the filtered frame.
    mask : bool array, optional
        True where pixels are bad (ignored by background and detection).
    saturation : float, optional
        Saturation level (data units); pixels at or above it flag their star.
    saturated : bool array, optional
        Saturated-pixel mask (instead of ``saturation``).
    gain : float, optional
        Electrons per data unit for the photon noise of the stars; unknown → background
        noise only.
    background_box : int
        Background mesh size (px).
    deblend : bool
        Deblend touching sources.
    max_sources : int, optional
        Keep only the brightest ``max_sources``.
    detection : {'auto', 'sep', 'measured'}
        sep engine: how the matched-filtered frame is thresholded (module docstring,
        "Detection threshold"); ``meta["detection"]`` says which ran.
    quantisation_var : float, optional
        Rounding variance of integer pixels (data units² per pixel; a FrameData supplies
        ``quantisation_var``): the floor of a pixel's variance in the centroid σ (sep).
    overwrite : bool
        The caller gives the pixels up (the chain drops them after extraction): a
        C-contiguous float32 array is background-subtracted in place, without a copy
        (sep engine). Otherwise the caller's array is never modified.

    Returns
    -------
    astropy.table.Table
        Detections (0-based pixels, x the column), brightest first; ``meta`` holds
        ``method``, ``threshold``, ``fwhm_filter``, ``background``, ``background_rms``.
    """
    frame = None
    if hasattr(data, "data") and hasattr(data, "header"):
        frame = data
        data = frame.data
        if saturated is None and saturation is None:
            saturated = frame.saturated
            saturation = frame.saturation
        if gain is None:
            gain = frame.gain
        if quantisation_var is None:
            quantisation_var = getattr(frame, "quantisation_var", None)
        if mask is None:  # the instrument file's bad pixels (filled by frames.py)
            mask = getattr(frame, "bad_pixels", None)
    data = np.asarray(data)
    if data.ndim != 2:
        raise InputError(f"extract needs a 2-D image, got shape {data.shape}")
    if min(data.shape) < 16:
        raise InputError(f"image {data.shape} is too small for star extraction")
    if method not in ("sep", "photutils"):
        raise InputError(f"extraction method must be 'sep' or 'photutils', not {method!r}")
    if saturated is None and saturation is not None:
        saturated = data >= saturation
    if mask is not None:
        mask = np.ascontiguousarray(np.asarray(mask, dtype=bool))

    est = fwhm is None
    fwhm_f = 3.0 if fwhm is None else float(fwhm)
    # the floor of a pixel's noise in the centroid σ (both engines): a sky clipped at the
    # frame's minimum (its measured rms is that of the clipped values) and the rounding of
    # integer data
    floor = noise_floor(data, mask, quantisation_var)
    if method == "sep":
        # float32 is what sep computes in; one copy, background-subtracted in place (the
        # caller's array is never modified)
        if overwrite and data.dtype == np.float32 and data.flags.c_contiguous and \
                data.flags.writeable:
            work = data
        else:
            work = np.array(data, dtype=np.float32, order="C", copy=True)
        table, fwhm_f = _extract_sep(work, threshold, fwhm_f, minarea, mask, saturated, gain,
                                     background_box, deblend, est, detection, floor)
        del work
    else:
        data = np.ascontiguousarray(data, dtype=np.float64)
        h, w = data.shape
        bkg = _photutils_background(data, int(min(background_box, max(16, min(h, w) // 4))),
                                    mask)
        if est:  # the FWHM pilot: the segmentation catalogue with the guess, no PSF fits
            pilot = _extract_photutils(data, threshold, fwhm_f, minarea, mask, saturated,
                                       gain, background_box, deblend, floor, fit=False,
                                       bkg=bkg)
            width = _frame_fwhm(pilot)
            if width is not None and not 0.75 < width / fwhm_f < 1.33:
                fwhm_f = float(np.clip(width, 1.0, 30.0))
        table = _extract_photutils(data, threshold, fwhm_f, minarea, mask, saturated,
                                   gain, background_box, deblend, floor, bkg=bkg)
    if max_sources is not None:
        table = table[:max_sources]
    table.meta["method"] = method
    table.meta["threshold"] = float(threshold)
    table.meta["fwhm_filter"] = fwhm_f
    if "fwhm_psf_fit" not in table.meta:
        table.meta["fwhm_psf_fit"] = None
    return table


#: a sky is taken as clipped when at least this fraction of the frame sits at its minimum:
#: Φ(−1), the clip at or above the sky's −1σ point, where the measured (clipped) rms of the
#: background is biased low
CLIPPED_FRACTION = 0.1587
#: pixels sampled for :func:`clipped_sky_sigma`
CLIP_SAMPLE = 1_000_000


def clipped_sky_sigma(data, mask=None):
    """σ of the sky noise before the clipping, for a frame whose sky is clipped at its
    minimum (8-bit frames whose dark level is at 0), else None.

    A sky of Gaussian noise (μ, σ) rounded to a step Δ and clipped at m₀ puts
    F₀ = Φ((m₀ + Δ/2 − μ)/σ) of the pixels at m₀ and F₁ = Φ((m₀ + 3Δ/2 − μ)/σ) at or below
    m₀ + Δ, so σ = Δ / (Φ⁻¹(F₁) − Φ⁻¹(F₀)) — from the two lowest levels, where star light
    is negligible. Used where F₀ ≥ :data:`CLIPPED_FRACTION` (below, the clipped rms is
    close to the sky's). Δ is the frame's own smallest step above its minimum.
    """
    from scipy.special import ndtri  # Φ⁻¹ (scipy.stats' norm.ppf; 0.9 s lighter to import)

    v = np.asarray(data).ravel()
    if mask is not None:
        v = v[~np.asarray(mask, bool).ravel()]
    if v.size > CLIP_SAMPLE:
        v = v[:: v.size // CLIP_SAMPLE + 1]
    v = v[np.isfinite(v)]
    if v.size < 100:
        return None
    m0 = float(v.min())
    at0 = v == m0
    f0 = float(at0.mean())
    if f0 < CLIPPED_FRACTION or f0 >= 1.0:
        return None
    step = float(v[~at0].min()) - m0
    f1 = float((v <= m0 + step * 1.5).mean())
    if not f0 < f1 < 1.0:
        return None
    gap = float(ndtri(f1) - ndtri(f0))
    return step / gap if gap > 0 else None


def _finish(table, order_by="flux"):
    table.sort(order_by, reverse=True)
    return table


def _gaussian_profile(fwhm):
    """The 1-D matched filter for a PSF of this FWHM: a sampled Gaussian, ±⌈3σ⌉ px
    (σ ≥ 0.5 px), unit sum, float32."""
    sig = max(fwhm / FWHM_SIGMA, 0.5)
    r = math.ceil(3.0 * sig)
    g = np.exp(-0.5 * (np.arange(-r, r + 1, dtype=np.float64) / sig) ** 2)
    return (g / g.sum()).astype(np.float32)


def _gaussian_kernel(fwhm):
    """The matched filter for a PSF of this FWHM: the separable sampled Gaussian
    g gᵀ of :func:`_gaussian_profile` (unit sum)."""
    g = _gaussian_profile(fwhm).astype(np.float64)
    return np.outer(g, g).astype(np.float32)


def _clipped_rms(v):
    """Iterated 3σ-clipped (centre, rms) of ``v``, the rms corrected to the σ of a Gaussian
    (None if too few values)."""
    v = v[np.isfinite(v)].astype(np.float64)
    if v.size < 50:
        return None
    c = float(np.median(v))
    s = float(np.median(np.abs(v - c))) * 1.4826
    for _ in range(10):
        sel = v[np.abs(v - c) < 3.0 * s]
        if sel.size < 50 or not s > 0:
            return None
        c, s_new = float(sel.mean()), float(sel.std())
        if abs(s_new - s) < 1e-4 * s:
            s = s_new
            break
        s = s_new
    return c, s / 0.9848  # the fixed point of iterated 3σ clipping of a Gaussian


def _kernel_norm(kernel):
    """sqrt(Σ k²) of the kernel normalised to unit sum: the white-noise rms ratio."""
    k = kernel.astype(np.float64)
    return math.sqrt(float((k * k).sum())) / float(k.sum())


#: rows of a block of the separable matched filter (:func:`_matched_filter`) and of the
#: in-place scaling (:func:`_scale_by_cells`): a block stays in the processor's cache
#: between the passes (16: the fastest of 8–64 on a 4096² frame)
FILTER_BLOCK = 16

_WORKSPACE = threading.local()


def _workspace(shape):
    """The float32 array of this shape that holds the matched-filtered frame, kept per
    thread from one frame to the next: a fresh 4096² array a frame costs more in page
    faults than the filter's arithmetic on a virtual machine that returns freed memory to
    its host. One array per thread (a frame of another shape replaces it);
    :func:`release_workspace` frees it."""
    shape = tuple(int(n) for n in shape)
    buf = getattr(_WORKSPACE, "filtered", None)
    if buf is None or buf.shape != shape:
        _WORKSPACE.filtered = None  # the old one first: never two at a time
        buf = _WORKSPACE.filtered = np.empty(shape, dtype=np.float32)
    return buf


def release_workspace():
    """Free this thread's matched-filter array (:func:`extract` keeps it between frames)."""
    _WORKSPACE.filtered = None


_BLAS_LOCK = threading.Lock()
_BLAS_STATE = {"users": 0, "limits": None}


@contextlib.contextmanager
def _one_blas_thread():
    """BLAS on the calling thread only while the block is run (``threadpoolctl``): the
    filter's small products are faster on one core than split between threads (and a
    library caller's thread pools must not oversubscribe the chain's processes). Threads
    extracting at once share one limit: the first in sets it, the last out restores the
    caller's pools."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - a dependency
        yield
        return
    with _BLAS_LOCK:
        if _BLAS_STATE["users"] == 0:
            _BLAS_STATE["limits"] = threadpool_limits(limits=1, user_api="blas")
        _BLAS_STATE["users"] += 1
    try:
        yield
    finally:
        with _BLAS_LOCK:
            _BLAS_STATE["users"] -= 1
            if _BLAS_STATE["users"] == 0:
                _BLAS_STATE["limits"].restore_original_limits()
                _BLAS_STATE["limits"] = None


def _matched_filter(sub, g, out, block=FILTER_BLOCK):
    """``out`` ← ``sub`` correlated with the separable kernel g gᵀ (zero beyond the
    frame), block of rows by block of rows: along y first, as the product of a banded
    matrix (``block`` × ``block`` + 2r, the weights g on its diagonals) with the block's
    rows and ``r`` rows either side (the rows beyond the frame left out: zero), one BLAS
    call (float32) into a zero-bordered buffer in the cache; then along x as the symmetric
    sum g_r·p_0 + Σ g_k (p_{−k} + p_{+k}) of its float32 rows. No row is filtered twice
    (no halo along x); a 9 × 9 filter at ≈ 0.2× sep's own 2-D convolution."""
    h, w = sub.shape
    r = len(g) // 2
    band = np.zeros((block, block + 2 * r), dtype=np.float32)
    for i in range(block):
        band[i, i:i + 2 * r + 1] = g
    pad = np.zeros((block, w + 2 * r), dtype=np.float32)  # zero columns each side
    tmp = np.empty((block, w), dtype=np.float32)
    with _one_blas_thread():
        for y0 in range(0, h, block):
            y1 = min(y0 + block, h)
            n = y1 - y0
            a, e = max(y0 - r, 0), min(y1 + r, h)
            o = a - (y0 - r)  # the halo's rows beyond the frame: columns of band left out
            np.matmul(band[:n, o:o + e - a], sub[a:e], out=pad[:n, r:r + w])
            acc, t = out[y0:y1], tmp[:n]
            np.multiply(pad[:n, r:r + w], g[r], out=acc)
            for k in range(r):
                np.add(pad[:n, k:k + w], pad[:n, 2 * r - k:2 * r - k + w], out=t)
                t *= g[k]
                acc += t
    return out


def _filtered_noise(filt, rms, mask, r, white, tile=64, max_tiles=64):
    """Noise of the matched-filtered frame ``filt``, measured on sampled tiles: (ratio,
    offset, spread).

    On up to ``max_tiles`` tiles of ``tile``² px spread over the frame (all tiles of a
    small frame; none within ``r`` px of the frame's edge or of a masked pixel) the
    filtered values in units of the background rms, per tile their 3σ-clipped centre and
    rms (stars clipped away), the medians over tiles (tiles crowded with stars outvoted,
    as in a background mesh).

    ``ratio`` (≥ 1) is the measured rms against its white-noise value ``white`` =
    sqrt(Σ k²): spatially correlated noise (debayering, compression, banding) or a
    background rms biased low. The threshold and the centroid variances, which assume
    independent pixels of that rms, are scaled by it. ``offset`` is the filtered frame's
    background level in units of the rms: non-zero where the background estimate (sep's
    mode) is not the mean that filtering averages to (skewed, quantised, low-count noise);
    detection is relative to it. ``spread`` is the robust scatter of that level between
    tiles, in σ of the filtered noise (reported).
    """
    h, w = filt.shape
    size = tile + 2 * r
    ny, nx = max(1, (h - 2 * r) // tile), max(1, (w - 2 * r) // tile)
    if ny * nx > max_tiles:
        ny = nx = int(math.sqrt(max_tiles))
    ys = np.linspace(0, max(h - size, 0), ny).astype(int)
    xs = np.linspace(0, max(w - size, 0), nx).astype(int)
    foot = np.ones((2 * r + 1, 2 * r + 1), bool)
    centres, sigmas = [], []
    for y0 in ys:
        for x0 in xs:
            inner = (slice(y0 + r, y0 + size - r), slice(x0 + r, x0 + size - r))
            z = filt[inner] / rms[inner]
            if mask is not None:
                near = ndimage.binary_dilation(mask[y0:y0 + size, x0:x0 + size], foot)
                z = z[~near[r:size - r, r:size - r]]
            cs = _clipped_rms(z.ravel())
            if cs is not None:
                centres.append(cs[0])
                sigmas.append(cs[1])
    if not sigmas:
        return 1.0, 0.0, 0.0
    ratio = max(1.0, float(np.median(sigmas)) / white)
    c = np.asarray(centres)
    offset = float(np.median(c))
    spread = float(1.4826 * np.median(np.abs(c - offset))) if len(c) >= 4 else 0.0
    return ratio, offset, spread / (ratio * white)


def _extract_sep(data, threshold, fwhm, minarea, mask, saturated, gain, box, deblend,
                 estimate_fwhm, detection="auto", floor=(0.0, 0.0)):
    """sep engine: sep's background, the matched filter; windowed centroids (see module).

    ``data`` (float32, owned by the caller of this function) becomes the
    background-subtracted frame in place; ``floor`` = (σ_sky, q), :func:`noise_floor`.
    """
    import sep

    sky_sigma = floor[0] or None
    quantisation_var = floor[1] or None
    bkg = _background(data, mask, box)
    bkg.subfrom(data)  # in place: data is our own float32 copy
    sub = data
    rms = bkg.rms()
    if float(rms.min()) <= 0:
        if not float(rms.max()) > 0:
            raise InputError("the frame has no measurable noise (constant or empty image)")
        rms = np.where(rms > 0, rms, np.float32(np.median(rms[rms > 0])))
    meta = dict(background=float(bkg.globalback), background_rms=float(bkg.globalrms),
                clipped_sky_sigma=sky_sigma, quantisation_var=quantisation_var)
    del bkg
    sep.set_sub_object_limit(4096)
    want_seg = saturated is not None and bool(np.any(saturated))
    if estimate_fwhm:
        fwhm, t = _pilot_fwhm(sub, rms, mask, saturated, gain, fwhm, threshold, minarea,
                              deblend, box, detection, floor)
        if t is not None:  # the pilot's detection with its FWHM stands
            t.meta.update(meta)
            return t, fwhm
    obj, seg, det_meta = _detect(sub, rms, mask, fwhm, threshold, minarea, deblend, want_seg,
                                 box, detection)
    t = _measure_sep(sub, rms, obj, seg, fwhm, mask, saturated, gain,
                     det_meta["noise_correlation"], floor)
    del seg
    t.meta.update(meta, **det_meta)
    return t, fwhm


#: offset of the filtered background (σ of the filtered noise) above which
#: ``detection="auto"`` measures the filtered frame's background everywhere
MAX_OFFSET = 0.1
#: offset of the filtered background (σ of the filtered noise) from which
#: ``detection="auto"`` gives the filtered frame a background mesh of its own
#: (``"measured"``) instead of sampling it: a sky whose mode-based background is off the
#: filtered frame's by more than the filtered noise itself is far from Gaussian (8-bit
#: skies clipped at their dark level, quantised low counts), where a mesh of ≈ 110
#: samples per cell no longer pins its level
MAX_SAMPLED_OFFSET = 1.0
#: sep's pixel stack (pixels above the threshold at once) of a first extraction: sep's
#: default; :func:`_detect` extracts again with a tenth of the frame where it overflows
PIXSTACK = 300_000

#: detection modes of the sep engine (``extract(detection=...)``)
DETECTIONS = ("auto", "sep", "sampled", "measured")


def _detect(sub, rms, mask, fwhm, threshold, minarea, deblend, want_seg, box, detection):
    """Detected objects (sep structured array), segmentation map or None, and the meta.

    The background-subtracted frame is matched-filtered once (:func:`_matched_filter`,
    the separable Gaussian of the FWHM, into the thread's reused array) and its noise
    measured on sampled tiles (:func:`_filtered_noise`); ``sep.extract`` segments the
    filtered frame (no filter of its own) against a threshold that depends on the mode:

    ``"sep"``: one level for the frame, ``threshold`` σ of the filtered noise (its
    white-noise value rms·sqrt(Σk²) times the measured noise-correlation ratio) above the
    filtered background level measured on the tiles, times the rms map (the filtered
    frame divided by the rms map in place: sep thresholds it at one level, without an
    error map). ``"sampled"``: the level per mesh cell, the filtered frame's own local
    background level and ``threshold`` × its local noise, measured on a grid of its values
    every :data:`MESH_STEP` px (:func:`_sampled_mesh`, bilinear between cell centres; the
    filtered frame is divided by it and by the rms map in place, block by block of rows,
    so no threshold map is made and sep thresholds at 1).
    ``"measured"``: the filtered frame gets its own background mesh (level and rms per
    mesh) — the filtered noise measured at every pixel. ``"auto"``: ``"sep"`` unless the
    tiles' offset exceeds :data:`MAX_OFFSET` σ of the filtered noise — a background
    estimate that is not the mean: skewed, quantised, low-count frames, whose offset
    varies over the frame —, then ``"sampled"``, whose per-cell levels follow it, and
    ``"measured"`` where the offset exceeds :data:`MAX_SAMPLED_OFFSET` σ.
    ``benchmarks/bench_extraction_detection.py``: the three on one completeness /
    false-detection curve.

    sep's isophotal shapes of the objects are of the filtered frame; the filter's
    variance is taken out of them (the windowed moments, used where they exist, are of
    the unfiltered frame).
    """
    if detection not in DETECTIONS:
        raise InputError(f"detection must be one of {', '.join(DETECTIONS)}, not "
                         f"{detection!r}")
    import sep

    g = _gaussian_profile(fwhm)
    r = len(g) // 2
    white = _kernel_norm(np.outer(g.astype(np.float64), g))
    filt = _matched_filter(sub, g, _workspace(sub.shape))
    corr, offset, spread = _filtered_noise(filt, rms, mask, r, white)
    rel = offset / (corr * white)  # in σ of the filtered noise
    if abs(rel) < 0.1:
        offset = 0.0  # a shift of the threshold by < 2 %
    if detection == "auto":
        detection = ("sep" if abs(rel) < MAX_OFFSET else
                     "sampled" if abs(rel) < MAX_SAMPLED_OFFSET else "measured")
    meta = dict(noise_correlation=corr, filtered_offset=offset,
                filtered_offset_spread=spread, detection=detection)
    if detection == "measured":
        b = _background(filt, mask, box)
        b.subfrom(filt)
        rms_f = b.rms()
        del b
        good = rms_f > 0
        if not good.any():
            raise InputError("the frame has no measurable noise (constant or empty image)")
        if not good.all():
            rms_f = np.where(good, rms_f, np.float32(np.median(rms_f[good])))
        meta["noise_correlation"] = max(1.0, float(np.median(rms_f[::8, ::8])) / (
            float(np.median(rms[::8, ::8])) * white))
        err, thresh = rms_f, float(threshold)
    elif detection == "sampled":
        off, sg, yc, xc = _sampled_mesh(filt, rms, mask, r, box)
        meta["noise_correlation"] = max(1.0, float(np.median(sg)) / white)
        level = np.maximum(off + threshold * sg, 1e-6 * threshold * float(np.median(sg)))
        # filt / (level · rms), in place: the threshold is 1 everywhere (no err map)
        _scale_by_cells(filt, level, yc, xc, inverse=True, times=rms)
        lv = float(np.median(off))
        meta["filtered_offset"] = lv
        meta["filtered_offset_spread"] = (1.4826 * float(np.median(np.abs(off - lv)))
                                          / float(np.median(sg)))
        err, thresh = None, 1.0
    else:
        np.divide(filt, rms, out=filt)  # in units of the rms: one threshold, no err map
        err, thresh = None, threshold * corr * white + offset
    res = None
    for stack in (PIXSTACK, max(PIXSTACK, filt.size // 10)):
        # sep's stack of the pixels above the threshold: the default first (sep allocates
        # and touches all of it at every call: 1.7 M pixels of a 4096² frame were 53 MB
        # of page faults a frame, up to 0.5 s of system time in a fresh process); a
        # tenth of the frame only where the default overflows (the same objects)
        sep.set_extract_pixstack(stack)
        try:
            res = sep.extract(filt, thresh, err=err, mask=mask, minarea=minarea,
                              filter_kernel=None, deblend_cont=0.005 if deblend else 1.0,
                              segmentation_map=want_seg, clean=True)
            break
        except Exception as exc:  # sep raises plain Exceptions on pixel-stack overflow
            if "pixel buffer full" not in str(exc) or stack >= filt.size // 10:
                raise InputError(f"source extraction failed: {exc}") from None
    obj, seg = res if want_seg else (res, None)
    # the isophotal shapes are of the filtered frame: the filter's variance taken out
    obj = obj.copy()
    sk2 = float(max(fwhm / FWHM_SIGMA, 0.5)) ** 2
    obj["a"] = np.sqrt(np.maximum(obj["a"] ** 2 - sk2, 0.25))
    obj["b"] = np.sqrt(np.maximum(obj["b"] ** 2 - sk2, 0.25))
    return obj, seg, meta


#: spacing (px) of the filtered values sampled by the ``"sampled"`` detection
#: (:func:`_sampled_mesh`): beyond the correlation length of the filtered noise for
#: FWHM ≲ 4 px (its correlation at 6 px: exp(−36/(4σ²)) = 0.4 % for σ = 1.3 px), so the
#: ≈ 110 samples of a 64² cell are nearly independent (the cell level to ≈ 0.1 σ)
MESH_STEP = 6


def _sampled_mesh(filt, rms, mask, r, box):
    """The matched-filtered frame's background level and noise as the ``"measured"``
    detection measures them (sep's background mesh of the filtered frame, in units of the
    background rms) but on a grid of its values every :data:`MESH_STEP` px:
    ``sep.Background`` of the grid with a mesh of ≈ ``box`` px (its mode estimator, 3σ
    clipping, 3 × 3 median filter); grid points within ``r`` px (the filter's half-width)
    of the frame's edge or of a masked pixel left out. Returns (offset, sigma, yc, xc):
    per mesh cell the level of the filtered background (≠ 0 where sep's mode-based
    background of the raw frame is not the filtered frame's: a skewed, quantised or
    low-count sky) and the filtered noise (its ratio to the white-noise value sqrt(Σk²) is
    the local noise-correlation factor), both in units of the background rms, and the pixel
    rows / columns of the cell centres.
    """
    import sep

    h, w = filt.shape
    st = MESH_STEP
    nxs = max(1, (w - 2 * r - 1) // st + 1)
    nys = max(1, (h - 2 * r - 1) // st + 1)
    ys = r + st * np.arange(nys)
    xs = r + st * np.arange(nxs)
    grid = (slice(r, r + st * nys, st), slice(r, r + st * nxs, st))
    z = filt[grid] / rms[grid]
    bad = ~np.isfinite(z)
    if mask is not None:
        bad |= _near_mask(mask, r, st, nys, nxs)
    z[bad] = 0.0
    bw = max(4, round(box / st))
    bw = min(bw, max(2, min(nys, nxs) // 2))
    b = sep.Background(np.ascontiguousarray(z, dtype=np.float32),
                       mask=bad if bad.any() else None, bw=bw, bh=bw, fw=3, fh=3)
    iy = np.minimum(np.arange(bw // 2, nys, bw), nys - 1)
    ix = np.minimum(np.arange(bw // 2, nxs, bw), nxs - 1)
    off = b.back()[np.ix_(iy, ix)].astype(np.float64)
    sg = b.rms()[np.ix_(iy, ix)].astype(np.float64)
    good = sg > 0
    if not good.any():
        raise InputError("the frame has no measurable noise (constant or empty image)")
    sg = np.where(good, sg, np.median(sg[good]))
    return off, sg, ys[iy].astype(float), xs[ix].astype(float)


def _near_mask(mask, r, st, nys, nxs):
    """Grid points (rows r + st·j, columns r + st·i, j < nys, i < nxs) within ``r`` px
    (Chebyshev) of a masked pixel: the mask dilated by a (2r + 1)² box, read at the grid
    points, from the masked pixels' coordinates (each marks the few grid points around
    it) — no full-frame dilation."""
    near = np.zeros((nys, nxs), dtype=bool)
    py, px = np.nonzero(mask)
    if len(py) == 0:
        return near

    def span(p, n):  # the grid indices j with |r + st·j − p| ≤ r: ⌈(p − 2r)/st⌉ … ⌊p/st⌋
        return np.maximum(-((2 * r - p) // st), 0), np.minimum(p // st, n - 1)

    jy0, jy1 = span(py, nys)
    jx0, jx1 = span(px, nxs)
    for dy in range(int((jy1 - jy0).max(initial=0)) + 1):
        for dx in range(int((jx1 - jx0).max(initial=0)) + 1):
            jy, jx = jy0 + dy, jx0 + dx
            ok = (jy <= jy1) & (jx <= jx1)
            near[jy[ok], jx[ok]] = True
    return near


def _scale_by_cells(arr, cells, yc, xc, inverse=False, block=FILTER_BLOCK, times=None):
    """``arr`` multiplied (``inverse``: divided) in place, pixel by pixel, by a map given
    at cell centres (rows ``yc``, columns ``xc``, px), bilinear between the centres
    (constant beyond the outer ones), times the array ``times`` (of ``arr``'s shape) where
    given, block of rows by block of rows: no full-size map."""
    h, w = arr.shape

    def weights(centre, size):
        n = len(centre)
        pos = np.interp(np.arange(size), centre, np.arange(n))
        i0 = np.minimum(np.floor(pos).astype(int), max(n - 2, 0))
        return i0, np.minimum(i0 + 1, n - 1), (pos - i0).astype(np.float32)

    jx0, jx1, tx = weights(xc, w)
    c = cells.astype(np.float32)
    cols = c[:, jx0] * (1.0 - tx) + c[:, jx1] * tx  # (rows of cells, w): along x first
    # along y: the map's row is cols[i0] + t·(cols[i0 + 1] − cols[i0])
    step = cols[1:] - cols[:-1] if len(cols) > 1 else np.zeros_like(cols)
    iy0, _iy1, ty = weights(yc, h)
    m = np.empty((block, w), dtype=np.float32)
    for y0 in range(0, h, block):
        sl = slice(y0, min(y0 + block, h))
        n = sl.stop - y0
        i = iy0[sl]
        if i[0] == i[-1]:  # the block between two rows of cell centres (broadcast)
            np.multiply(ty[sl][:, None], step[i[0]], out=m[:n])
            m[:n] += cols[i[0]]
        else:
            np.multiply(ty[sl][:, None], step[i], out=m[:n])
            m[:n] += cols[i]
        if times is not None:
            m[:n] *= times[sl]
        if inverse:
            arr[sl] /= m[:n]
        else:
            arr[sl] *= m[:n]


def _pilot_fwhm(sub, rms, mask, saturated, gain, fwhm, threshold, minarea, deblend, box,
                detection, floor=None):
    """The frame's FWHM: detection and measurement of the whole frame with the guess
    ``fwhm``, the width re-estimated from the bright clean stars. Returns (fwhm, table):
    the table when the guess stands (within [0.75, 1.33] of the width: it is the frame's
    detection, nothing runs twice), else the width and None (the caller detects once
    more with it).

    (A pilot on a central band of rows of a large frame, then the whole frame, cost a
    quarter of a detection more on every frame whose guess stands — the usual case — and
    ran :func:`sharp_events` twice; it saved three quarters of one only where it does not.)
    """
    obj, seg, det_meta = _detect(sub, rms, mask, fwhm, threshold, minarea, deblend,
                                 saturated is not None and bool(np.any(saturated)), box,
                                 detection)
    t = _measure_sep(sub, rms, obj, seg, fwhm, mask, saturated, gain,
                     det_meta["noise_correlation"], floor)
    del seg
    t.meta.update(det_meta)
    width = _frame_fwhm(t)
    if width is None or 0.75 < width / fwhm < 1.33:
        return fwhm, t
    return float(np.clip(width, 1.0, 30.0)), None


def _frame_fwhm(table):
    """The frame's FWHM (px) from its clean, bright stars, or None."""
    if len(table) < 5:
        return None
    good = (table["flags"] & (FLAGS["saturated"] | FLAGS["edge"] | FLAGS["blended"]
                              | FLAGS["sharp"]) == 0)
    good &= table["snr"] > 20
    if good.sum() < 5:
        return None
    width = float(np.nanmedian(table["fwhm"][good]))
    return width if np.isfinite(width) else None


def _measure_sep(sub, rms, obj, seg, fwhm, mask, saturated, gain, corr, floor=None):
    """Windowed centroids, their uncertainties, shapes, photometry and flags per object.

    Single-pixel events are told first, from the statistics of each detection's peak pixel
    and its neighbours (:func:`sharp_events`); only the other detections — the ones
    identification pairs — get the half-flux radius, the windowed centroid, its σ and the
    windowed moments. A ``sharp`` row keeps sep's isophotal barycentre (of the filtered
    frame: the event's pixel), the isophotal shape, the frame's PSF radius and window and
    the Gaussian fall-back σ; its flux is that of the same aperture as a star's.
    """
    import sep

    t = _empty_table()
    if len(obj) == 0:
        return t
    shape = sub.shape
    n = len(obj)
    x0, y0 = obj["x"].astype(float), obj["y"].astype(float)
    iy = np.clip(np.rint(y0).astype(int), 0, shape[0] - 1)
    ix = np.clip(np.rint(x0).astype(int), 0, shape[1] - 1)
    rms0 = rms[iy, ix].astype(float)
    # single-pixel events (hot pixels, cosmic-ray hits): never measured as stars, never
    # the frame's PSF radius
    sharp, sharp_info = sharp_events(sub, x0, y0, rms, corr=corr, gain=gain, floor=floor,
                                     mask=mask, saturated=saturated,
                                     ring=math.ceil(1.5 * fwhm))
    star = np.flatnonzero(~sharp)
    xs, ys = x0[star], y0[star]
    # half-flux radius on the unfiltered frame, for the window width
    rmax = np.clip(6.0 * np.sqrt(obj["a"][star] * obj["b"][star]) + 2.0, 4.0, 60.0)
    r50 = np.full(n, np.nan)
    if len(star):
        r50[star], _rflag = sep.flux_radius(sub, xs, ys, rmax, 0.5, normflux=None, subpix=5)
    ok = np.isfinite(r50) & (r50 > 0)
    # a first aperture flux (3 half-flux radii) and its background-limited SNR: the bright
    # stars that set the frame's PSF radius, and each star's window
    rap0 = np.clip(3.0 * np.where(ok[star], r50[star], fwhm / 2.0), 3.0, 50.0)
    f0 = np.zeros(n)
    snr0 = np.zeros(n)
    if len(star):
        f0[star], _fe0, _pf0 = sep.sum_circle(sub, xs, ys, rap0, subpix=1)
        snr0[star] = f0[star] / np.maximum(corr * rms0[star] * math.sqrt(math.pi) * rap0,
                                           1e-30)
    bright = ok & (snr0 > 20) & ~sharp
    ref = np.median(r50[bright]) if bright.sum() >= 3 else (
        np.median(r50[ok & ~sharp]) if (ok & ~sharp).any() else fwhm / 2.0)
    # one PSF for the frame: per-star radii only within [0.7, 1.5] × the frame's median
    # (a neighbour inside rmax must not inflate a window and drag the centroid)
    r50 = np.where(bright, np.clip(r50, 0.7 * ref, 1.5 * ref), ref)
    spsf = np.clip(2.0 * r50 / FWHM_SIGMA, 2.0 / FWHM_SIGMA * 0.5, 20.0)
    # minimum-variance Gaussian window for each star's flux and the local noise (a sharp
    # row: the frame's PSF window, for its edge flag)
    v0 = (corr * rms0[star]) ** 2
    sw = spsf.copy()
    sw[star] = spsf[star] * optimal_window_factor(np.maximum(f0[star], 0.0), v0,
                                                  spsf[star], gain)
    xw, yw = x0.copy(), y0.copy()
    cflag = np.zeros(n, dtype=np.int32)
    sx, sy, mom = np.full(n, np.nan), np.full(n, np.nan), np.full((n, 3), np.nan)
    if len(star):
        xa, ya, wflag = sep.winpos(sub, xs, ys, sw[star], mask=mask)
        bad = (wflag != 0) | ~np.isfinite(xa) | ~np.isfinite(ya) | (
            np.hypot(xa - xs, ya - ys) > np.maximum(sw[star], 1.0))
        cflag[star[bad]] = FLAGS["centroid"]
        xw[star] = np.where(bad, xs, xa)
        yw[star] = np.where(bad, ys, ya)
        sx[star], sy[star], mom[star] = _window_sigma_and_moments(
            sub, rms, xw[star], yw[star], sw[star], corr, gain, floor)
    a, b, theta = _shape_from_moments(mom)
    # isophotal shape as a fall-back (of the unfiltered pixels of the isophote)
    a = np.where(np.isfinite(a), a, np.maximum(obj["a"], 0.5))
    b = np.where(np.isfinite(b), b, np.maximum(obj["b"], 0.5))
    theta = np.where(np.isfinite(theta), theta, np.degrees(obj["theta"]))
    # photometry: circular aperture of 3·r50 (≥ 3 px) on the unfiltered frame
    rap = np.clip(3.0 * r50, 3.0, 50.0)
    flux, ferr, _pflag = sep.sum_circle(sub, xw, yw, rap, err=rms, gain=gain, mask=mask,
                                       subpix=5)
    ferr = ferr * corr  # correlated noise (see _filtered_noise)
    with np.errstate(divide="ignore", invalid="ignore"):
        snr = np.where(ferr > 0, flux / ferr, 0.0)
    # fall-back where the propagation failed (or did not run): the background-limited
    # Gaussian bound σ = √2·σ_PSF / SNR (conservative with an aperture SNR)
    s_fallback = math.sqrt(2.0) * np.sqrt(a * b) / np.maximum(snr, 1.0)
    sx = np.where(np.isfinite(sx), sx, s_fallback)
    sy = np.where(np.isfinite(sy), sy, s_fallback)
    elong = a / b
    blended = (obj["flag"] & sep.OBJ_MERGED) != 0
    labels = np.arange(1, n + 1)
    flags = _flags_common(n, xw, yw, sw, shape, seg, saturated, labels, elong, blended)
    flags[(obj["flag"] & sep.OBJ_TRUNC) != 0] |= FLAGS["edge"]
    flags[sharp] |= FLAGS["sharp"]
    flags |= cflag
    t.meta["sharp"] = sharp_info
    t = Table({"x": xw, "y": yw, "sigma_x": sx, "sigma_y": sy, "flux": flux, "snr": snr,
               "fwhm": 2.0 * r50, "flags": flags, "a": a, "b": b, "theta": theta,
               "elongation": elong, "peak": _peaks(sub, xw, yw),
               "npix": obj["npix"].astype(np.int32)}, meta=t.meta)
    keep = np.isfinite(t["x"]) & np.isfinite(t["y"]) & (t["flux"] > 0)
    return _finish(t[keep])


def _peaks(sub, x, y):
    h, w = sub.shape
    xi = np.clip(np.rint(x).astype(int), 0, w - 1)
    yi = np.clip(np.rint(y).astype(int), 0, h - 1)
    return sub[yi, xi]


def _cat(obj, new, old):
    """Attribute under its photutils ≥ 3 name, or its older name."""
    return getattr(obj, new) if hasattr(type(obj), new) else getattr(obj, old)


def _photutils_shapes(sub, segm_d, rms):
    """a, b, θ, elongation of the sources: the second moments of the frame itself (not of
    the matched-filtered frame) over each segment, floored at 0.3 px.

    (The moments of the filtered frame less the filter's σ² collapse for the faint sources,
    whose segments truncate the filtered profile: on feb16/2 the median a and b both sat at
    the floor, the median elongation at 1, and a bright star's 2.2 read as a trail.)"""
    from photutils.segmentation import SourceCatalog

    raw = SourceCatalog(sub, segm_d, error=rms)
    a = np.asarray(_cat(raw, "semimajor_axis", "semimajor_sigma").value, dtype=float)
    b = np.asarray(_cat(raw, "semiminor_axis", "semiminor_sigma").value, dtype=float)
    a = np.where(np.isfinite(a), np.maximum(a, 0.3), 0.3)
    b = np.where(np.isfinite(b), np.maximum(b, 0.3), 0.3)
    theta = np.asarray(raw.orientation.value, dtype=float)
    return a, b, theta, a / b


def _photutils_blended(segm, segm_d, xc, yc, shape):
    """True where the parent segment was split by deblending."""
    h, w = shape
    blended = np.zeros(len(xc), dtype=bool)
    if segm_d is not segm:
        parent = segm.data[np.clip(np.rint(yc).astype(int), 0, h - 1),
                           np.clip(np.rint(xc).astype(int), 0, w - 1)]
        counts = np.bincount(parent, minlength=segm.max_label + 1)
        blended = (parent > 0) & (counts[parent] > 1)
    return blended


def _photutils_catalogue_only(t, cat, segm, segm_d, xc, yc, good, seg_snr, sharp,
                              sharp_info, fwhm, sub, saturated, shape, rms):
    """The photutils engine's table without PSF fits (its FWHM pilot): catalogue centroids,
    segment fluxes and SNR, half-light FWHM, the flags."""
    n = len(xc)
    a, b, theta, elong = _photutils_shapes(sub, segm_d, rms)
    blended = _photutils_blended(segm, segm_d, xc, yc, shape)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r50 = np.asarray(cat.flux_radius(0.5).value, dtype=float)
    fwhm_hl = np.where(np.isfinite(r50) & (r50 > 0), 2.0 * r50, fwhm)
    sw = np.full(n, fwhm / FWHM_SIGMA)
    flags = _flags_common(n, xc, yc, sw, shape, segm_d.data, saturated,
                          np.asarray(cat.labels), elong, blended)
    flags[sharp] |= FLAGS["sharp"]
    flags[~good] |= FLAGS["centroid"]
    flux = np.asarray(cat.segment_flux, float)
    s_fb = math.sqrt(2.0) * fwhm / FWHM_SIGMA / np.maximum(seg_snr, 1.0)
    t.meta["sharp"] = sharp_info
    tt = Table({"x": xc, "y": yc, "sigma_x": s_fb, "sigma_y": s_fb, "flux": flux,
                "snr": seg_snr, "fwhm": fwhm_hl, "flags": flags, "a": a, "b": b,
                "theta": theta, "elongation": elong, "peak": _peaks(sub, xc, yc),
                "npix": np.asarray(cat.area.value, dtype=np.int32)}, meta=t.meta)
    tt.meta["fwhm_psf_fit"] = None
    keep = np.isfinite(tt["x"]) & np.isfinite(tt["y"]) & (tt["flux"] > 0)
    return _finish(tt[keep])


def _photutils_background(data, box, mask):
    """photutils' Background2D of the frame (``box`` already fitted to its size)."""
    from astropy.stats import SigmaClip
    from photutils.background import Background2D, MedianBackground

    try:
        return Background2D(data, box, filter_size=3, mask=mask, sigma_clip=SigmaClip(3.0),
                            bkg_estimator=MedianBackground())
    except ValueError:  # crowded boxes: keep every box (sigma clipping still applies)
        return Background2D(data, box, filter_size=3, mask=mask, sigma_clip=SigmaClip(3.0),
                            bkg_estimator=MedianBackground(), exclude_percentile=100.0)


def _extract_photutils(data, threshold, fwhm, minarea, mask, saturated, gain, box, deblend,
                       floor=None, fit=True, bkg=None):
    """photutils engine: Background2D, segmentation on the matched-filtered frame, then a
    weighted circular-Gaussian PSF fit per star (``photutils.psf.fit_2dgaussian``) whose
    width is fitted once for the frame on its bright stars (``fit_fwhm``); centroid errors
    from the fit covariance, the per-pixel variance that of the sep engine
    (:func:`pixel_variance`: the clipped-sky and rounding floor ``floor``, the photon
    term); single-pixel events flagged by :func:`sharp_events`.

    ``bkg``: the frame's Background2D (it does not depend on the FWHM: the pilot's is
    reused). ``fit=False`` (the FWHM pilot of :func:`extract`): the segmentation catalogue
    only —
    its centroids, segment fluxes and SNR, half-light widths and flags —, no PSF fits: the
    pilot's detections with the guessed filter are mostly noise peaks and fragments (1,584
    on feb16/2 with the 3-px guess against 124 with its own width), and fitting every one
    cost 24 of the 41 s the engine took there."""
    from photutils.psf import fit_2dgaussian, fit_fwhm
    from photutils.segmentation import SourceCatalog, deblend_sources, detect_sources

    h, w = data.shape
    box = int(min(box, max(16, min(h, w) // 4)))
    if bkg is None:
        bkg = _photutils_background(data, box, mask)
    sub = data - bkg.background
    rms = np.where(bkg.background_rms > 0, bkg.background_rms,
                   np.nanmax(bkg.background_rms) or 1.0)
    z, rms_f = _detection_image(sub, fwhm, mask, box)
    corr = _noise_correlation(rms, rms_f, fwhm)
    filt = ndimage.gaussian_filter(sub, max(fwhm / FWHM_SIGMA, 0.5), truncate=3.0)
    if mask is not None:
        z = np.where(mask, 0.0, z)
    segm = detect_sources(z, threshold, n_pixels=minarea)
    t = _empty_table()
    t.meta.update(background=float(bkg.background_median),
                  background_rms=float(bkg.background_rms_median), noise_correlation=corr)
    if segm is None:
        return t
    nlab0 = _cat(segm, "n_labels", "nlabels")
    if deblend and nlab0 > 0:
        import inspect

        params = inspect.signature(deblend_sources).parameters
        levels = "n_levels" if "n_levels" in params else "nlevels"  # photutils 3 renamed it
        segm_d = deblend_sources(z, segm, n_pixels=max(minarea, 5), contrast=0.005,
                                 progress_bar=False, **{levels: 32})
    else:
        segm_d = segm
    cat = SourceCatalog(sub, segm_d, convolved_data=filt, error=rms)
    xc = np.asarray(_cat(cat, "x_centroid", "xcentroid"), dtype=float)
    yc = np.asarray(_cat(cat, "y_centroid", "ycentroid"), dtype=float)
    n = len(xc)
    good = np.isfinite(xc) & np.isfinite(yc)
    xc, yc = np.where(good, xc, 0.0), np.where(good, yc, 0.0)
    var = pixel_variance(rms, corr, floor) + (np.maximum(sub, 0.0) / gain if gain else 0.0)
    err = np.sqrt(var)
    seg_snr = np.asarray(cat.segment_flux, float) / np.maximum(
        np.asarray(cat.segment_flux_err, float), 1e-30)
    # single-pixel events (hot pixels, cosmic-ray hits) never set the frame's PSF width
    sharp, sharp_info = sharp_events(sub, np.where(good, xc, np.nan),
                                     np.where(good, yc, np.nan), rms, corr=corr, gain=gain,
                                     floor=floor, mask=mask, saturated=saturated,
                                     ring=math.ceil(1.5 * fwhm))
    if not fit:
        # the segment SNR with the per-pixel variance of the fits (the floor of a clipped
        # sky included: the clipped rms makes every noise clump look significant)
        labels = np.asarray(cat.labels)
        seg_var = np.asarray(ndimage.sum(var, labels=segm_d.data, index=labels), float)
        snr_v = np.asarray(cat.segment_flux, float) / np.sqrt(np.maximum(seg_var, 1e-30))
        return _photutils_catalogue_only(t, cat, segm, segm_d, xc, yc, good, snr_v, sharp,
                                         sharp_info, fwhm, sub, saturated, data.shape, rms)
    # the frame's PSF width from its bright, isolated stars
    half = max(2, math.ceil(1.5 * fwhm))
    shape_fit = 2 * half + 1
    inner = (xc > half) & (xc < w - 1 - half) & (yc > half) & (yc < h - 1 - half) & good
    inner &= ~sharp
    bright = np.flatnonzero(inner & (seg_snr > 20))
    bright = bright[np.argsort(-seg_snr[bright])][:50]
    fwhm_frame = float(fwhm)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # non-converged fits of single stars
        if len(bright) >= 3:
            try:
                fw = np.asarray(fit_fwhm(sub, xypos=np.column_stack([xc[bright], yc[bright]]),
                                         fit_shape=shape_fit, error=err), float)
                fw = fw[np.isfinite(fw) & (fw > 0.5)]
                if len(fw) >= 3:
                    fwhm_frame = float(np.median(fw))
            except Exception as exc:  # photutils raises on degenerate input
                log.debug("fit_fwhm failed: %s", exc)
        half = max(2, math.ceil(1.5 * fwhm_frame))
        shape_fit = 2 * half + 1
        res = fit_2dgaussian(sub, xypos=np.column_stack([xc, yc]), fwhm=fwhm_frame,
                             fix_fwhm=True, fit_shape=shape_fit, error=err).results
    xf = np.asarray(res["x_fit"], float)
    yf = np.asarray(res["y_fit"], float)
    sxa = np.asarray(res["x_err"], float)
    sya = np.asarray(res["y_err"], float)
    flux = np.asarray(res["flux_fit"], float)
    ferr = np.asarray(res["flux_err"], float)
    with np.errstate(divide="ignore", invalid="ignore"):
        snr = np.where(ferr > 0, flux / ferr, 0.0)
    cflag = np.zeros(n, dtype=np.int32)
    ran = ~good | ~np.isfinite(xf) | ~np.isfinite(yf) | (
        np.hypot(xf - xc, yf - yc) > max(2.0, fwhm_frame))
    ran |= np.asarray(res["flags"], int) & ~1 != 0  # bit 1: fit region was truncated
    cflag[ran] = FLAGS["centroid"]
    xf = np.where(ran & good, xc, xf)
    yf = np.where(ran & good, yc, yf)
    s_fb = math.sqrt(2.0) * fwhm_frame / FWHM_SIGMA / np.maximum(snr, 1.0)
    sxa = np.where(np.isfinite(sxa) & (sxa > 0) & ~ran, sxa, s_fb)
    sya = np.where(np.isfinite(sya) & (sya > 0) & ~ran, sya, s_fb)
    a, b, theta, elong = _photutils_shapes(sub, segm_d, rms)
    labels = np.asarray(cat.labels)
    # blended: the parent segment was split by deblending
    blended = _photutils_blended(segm, segm_d, xc, yc, data.shape)
    # FWHM as in the sep engine: twice the half-light radius (exact for a Gaussian, robust
    # for other profiles); the Gaussian-fit width (fwhm_frame) follows the core only
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r50 = np.asarray(cat.flux_radius(0.5).value, dtype=float)
    fwhm_hl = np.where(np.isfinite(r50) & (r50 > 0), 2.0 * r50, fwhm_frame)
    sw = np.full(n, fwhm_frame / FWHM_SIGMA)
    flags = _flags_common(n, xf, yf, sw, data.shape, segm_d.data, saturated, labels, elong,
                          blended)
    flags[sharp] |= FLAGS["sharp"]
    flags |= cflag
    t.meta["sharp"] = sharp_info
    tt = Table({"x": xf, "y": yf, "sigma_x": sxa, "sigma_y": sya, "flux": flux, "snr": snr,
                "fwhm": fwhm_hl, "flags": flags, "a": a, "b": b,
                "theta": theta, "elongation": elong, "peak": _peaks(sub, xf, yf),
                "npix": np.asarray(cat.area.value, dtype=np.int32)}, meta=t.meta)
    tt.meta["fwhm_psf_fit"] = fwhm_frame
    keep = np.isfinite(tt["x"]) & np.isfinite(tt["y"]) & (tt["flux"] > 0)
    return _finish(tt[keep])
