"""Fitting TAN and TAN-SIP world coordinate systems to points, by linear least squares.

One home for the WCS fits of the package (the TAN comparison of :mod:`zenith_astrometry.tanfit`,
the sky solution of identification). Given pixel positions (0-based, x the column) and
directions (lon, lat in degrees: ICRS RA/Dec, or the Earth-fixed (L, B) of a zenith camera),
the gnomonic standard coordinates (ξ, η) about a tangent point T are polynomials of the pixel
offsets (u, v) = pixel − p₀ from a reference pixel p₀ (the frame centre by default):

    ξ = Σ a_pq u^p v^q,   η = Σ b_pq u^p v^q,   p + q ≤ order

(order 1: a TAN with its CD matrix; order ≥ 2: TAN-SIP). With T fixed this is linear least
squares, weighted by 1/σ² of the centroids (residuals are in pixels through the local plate
scale). The tangent pixel (CRPIX) is where the polynomial vanishes; the polynomial is
re-expanded exactly about it, its linear part is CD and its higher terms, multiplied by CD⁻¹,
are the SIP ``A``/``B`` (inverse ``AP``/``BP`` fitted on a grid).

The tangent point is *fitted* for a TAN (as astrometry.net and SCAMP do): T is the non-linear
part of the problem, two angles, updated by Gauss–Newton on the residuals with the linear
parameters re-fitted at every step (variable projection), a few iterations. A TAN about the
wrong tangent point misses by ≈ ε·r² (ε the offset, r the field radius, radians): about 1 px
for ε = 1° on a 3.5° field of 3.1″ pixels. For TAN-SIP the quadratic terms absorb a tangent
point offset to first order (they are nearly degenerate with it), so a TAN-SIP fit keeps the
tangent point of the TAN fit of the same stars (or a given one).

Outliers: the 2-D residuals normalised by σ and a robust scale (τ² = median(d²)/(2 ln 2), the
χ²₂ median), stars beyond ``clip`` τ rejected and the fit repeated until the set is stable
(stars may come back). The covariance of every parameter (the linear coefficients and the
tangent point) is (Jᵀ W J)⁻¹ scaled by the reduced χ² (``covariance``) with the names in
``parameter_names``; ``chi2_reduced`` says how far the given σ are from the scatter.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np

from zenith_astrometry.camera import enu_matrix, unit_vector, vector_to_lonlat, wrap_lon
from zenith_astrometry.exceptions import SolveError

__all__ = ["WcsFit", "fit_wcs", "gnomonic", "inverse_gnomonic", "n_terms"]

ARCSEC = math.pi / 180.0 / 3600.0


def gnomonic(lon, lat, lon0, lat0):
    """Gnomonic standard coordinates (ξ east, η north; radians) about (lon0, lat0) (deg).

    Directions on the far hemisphere get NaN.
    """
    m = enu_matrix(lon0, lat0)
    c = unit_vector(lon, lat) @ m.T
    with np.errstate(divide="ignore", invalid="ignore"):
        bad = c[..., 2] <= 0
        xi = np.where(bad, np.nan, c[..., 0] / c[..., 2])
        eta = np.where(bad, np.nan, c[..., 1] / c[..., 2])
    return xi, eta


def inverse_gnomonic(xi, eta, lon0, lat0):
    """(lon, lat) in degrees of standard coordinates (ξ, η) (radians) about (lon0, lat0)."""
    m = enu_matrix(lon0, lat0)
    xi, eta = np.asarray(xi, float), np.asarray(eta, float)
    v = xi[..., None] * m[0] + eta[..., None] * m[1] + m[2]
    return vector_to_lonlat(v)


def n_terms(order):
    """Number of polynomial terms u^p v^q with p + q ≤ order."""
    return (order + 1) * (order + 2) // 2


def _exponents(order):
    """(p, q) of the terms, by total degree, u first: 1, u, v, u², uv, v², …"""
    return [(n - j, j) for n in range(order + 1) for j in range(n + 1)]


def _design(u, v, order):
    return np.stack([u**p * v**q for p, q in _exponents(order)], axis=1)


@dataclass
class WcsFit:
    """Result of :func:`fit_wcs`.

    ``wcs``: astropy WCS (CRPIX 1-based as FITS wants; use ``origin=0`` for 0-based
    pixels); ``tangent``: the tangent point (lon, lat) in degrees (CRVAL); ``crpix``: its
    pixel (0-based); ``dx``, ``dy``: residuals observed − WCS(world) of every input star (px),
    ``rejected``: boolean mask of the clipped stars; ``rms_px``: per-axis RMS
    √(mean((dx² + dy²)/2)) of the kept stars; ``chi2_reduced``: Σ w·r² / (2n − n_par) of the
    kept stars (w = 1/σ²); ``covariance``: of ``parameter_names`` (the tangent-point offsets
    east and north in arcsec on the sky, then the coefficients a_pq, b_pq in degrees per
    px^(p+q) about ``reference_pixel``), scaled by ``chi2_reduced``.
    """

    wcs: object
    order: int
    tangent: tuple
    crpix: tuple
    dx: np.ndarray
    dy: np.ndarray
    rejected: np.ndarray
    rms_px: float
    chi2_reduced: float
    n_iter: int
    fit_tangent: bool
    reference_pixel: tuple
    parameter_names: list = field(default_factory=list)
    covariance: np.ndarray | None = None
    notes: list = field(default_factory=list)

    @property
    def n_used(self) -> int:
        return int((~self.rejected).sum())

    def tangent_sigma_arcsec(self) -> tuple | None:
        """σ of the tangent point east (on the sky) and north (arcsec), or None if held."""
        if not self.fit_tangent or self.covariance is None:
            return None
        return (float(math.sqrt(self.covariance[0, 0])),
                float(math.sqrt(self.covariance[1, 1])))


def _solve(A, rhs_xi, rhs_eta, w):
    """Weighted least squares of both coordinates on one design matrix."""
    sw = np.sqrt(w)[:, None]
    Aw = A * sw
    coef, *_ = np.linalg.lstsq(Aw, np.column_stack([rhs_xi, rhs_eta]) * sw, rcond=None)
    return coef[:, 0], coef[:, 1]


def _linear_scale(ca, cb):
    """The 2×2 linear part (rad per px) of the polynomial (coefficient rows 1, 2)."""
    return np.array([[ca[1], ca[2]], [cb[1], cb[2]]])


def _pixel_residuals(A, ca, cb, xi, eta):
    """Residuals (observed − model) of ξ, η turned into pixels with the local scale."""
    M = _linear_scale(ca, cb)
    rxi = xi - A @ ca
    reta = eta - A @ cb
    return np.linalg.solve(M, np.vstack([rxi, reta]))


def fit_wcs(x, y, lon, lat, *, order=1, sigma=None, tangent=None, fit_tangent=None,
            reference_pixel=None, shape=None, clip=4.0, max_iter=10, ctype=("RA", "DEC"),
            min_stars=None) -> WcsFit:
    """Fit a TAN (``order=1``) or TAN-SIP (``order`` ≥ 2) WCS to stars by least squares.

    Parameters
    ----------
    x, y : 0-based pixel positions (x the column).
    lon, lat : directions (deg); ``ctype`` names them (``("RA", "DEC")`` for ICRS,
        ``("TLON", "TLAT")`` for the Earth-fixed frame of a zenith camera).
    order : polynomial order (1 = TAN, 2 and 3 = TAN-SIP).
    sigma : centroid σ per star (px; weights 1/σ²); None for equal weights.
    tangent : start (or, when not fitted, the value) of the tangent point (lon, lat) deg;
        default the sky position of the reference pixel from a first fit about the stars'
        mean direction.
    fit_tangent : fit the tangent point (default: True for a TAN, False for TAN-SIP).
    reference_pixel : p₀ of the polynomial (default the centre of ``shape``, else of the
        stars' extent).
    shape : (height, width) of the frame, for the SIP inverse grid and ``pixel_shape``.
    clip : rejection threshold in robust σ (None: no rejection).
    max_iter : Gauss–Newton iterations of the tangent point per rejection round.

    Raises
    ------
    SolveError
        Too few stars for the parameters, or a degenerate star distribution.
    """
    x, y = np.asarray(x, float), np.asarray(y, float)
    lon, lat = wrap_lon(np.asarray(lon, float)), np.asarray(lat, float)
    n = len(x)
    order = int(order)
    if order < 1:
        raise SolveError(f"WCS polynomial order must be ≥ 1, not {order}")
    if fit_tangent is None:
        fit_tangent = order == 1
    npar = 2 * n_terms(order) + (2 if fit_tangent else 0)
    need = max(npar // 2 + 1, 3) if min_stars is None else min_stars
    if n < need:
        raise SolveError(f"{n} stars cannot determine a TAN{'-SIP' if order > 1 else ''} of "
                         f"order {order} ({npar} parameters)")
    if sigma is None:
        w = np.ones(n)
    else:
        s = np.asarray(sigma, float)
        ok = np.isfinite(s) & (s > 0)
        s = np.where(ok, s, np.median(s[ok]) if ok.any() else 1.0)
        w = 1.0 / s**2
    if reference_pixel is None:
        if shape is not None:
            reference_pixel = ((shape[1] - 1) / 2.0, (shape[0] - 1) / 2.0)
        else:
            reference_pixel = ((x.min() + x.max()) / 2.0, (y.min() + y.max()) / 2.0)
    p0 = (float(reference_pixel[0]), float(reference_pixel[1]))
    u, v = x - p0[0], y - p0[1]
    A = _design(u, v, order)
    notes = []

    if tangent is None:
        m = unit_vector(lon, lat).mean(axis=0)
        t_lon, t_lat = (float(c) for c in vector_to_lonlat(m))
        xi, eta = gnomonic(lon, lat, t_lon, t_lat)
        ca, cb = _solve(A, xi, eta, w)
        t_lon, t_lat = (float(c) for c in inverse_gnomonic(ca[0], cb[0], t_lon, t_lat))
    else:
        t_lon, t_lat = float(wrap_lon(tangent[0])), float(tangent[1])

    keep = np.ones(n, bool)
    total_iter = 0
    for _round in range(10):
        idx = np.flatnonzero(keep)
        if len(idx) < need:
            raise SolveError(f"only {len(idx)} stars left after rejection; {need} needed")
        (t_lon, t_lat), ca, cb, it = _fit_tangent(A[idx], lon[idx], lat[idx], w[idx],
                                                  t_lon, t_lat, fit_tangent, max_iter)
        total_iter += it
        if clip is None:
            break
        xi, eta = gnomonic(lon, lat, t_lon, t_lat)
        r = _pixel_residuals(A, ca, cb, xi, eta)
        d2 = (r[0] ** 2 + r[1] ** 2) * w
        tau2 = float(np.median(d2[keep])) / (2.0 * math.log(2.0))
        new = ~(d2 > clip**2 * tau2) & np.isfinite(d2)
        if new.sum() < need or np.array_equal(new, keep):
            break
        keep = new
    xi, eta = gnomonic(lon, lat, t_lon, t_lat)
    if not np.all(np.isfinite(xi[keep])):
        raise SolveError("stars on the far side of the tangent point")
    # covariance of (tangent east, north [arcsec], a_pq, b_pq) at the solution
    idx = np.flatnonzero(keep)
    r_fit = _pixel_residuals(A[idx], ca, cb, xi[idx], eta[idx])
    dof = max(2 * len(idx) - npar, 1)
    chi2 = float(np.sum((r_fit[0] ** 2 + r_fit[1] ** 2) * w[idx])) / dof
    names = (["tangent_east_arcsec", "tangent_north_arcsec"] if fit_tangent else [])
    names += [f"a_{p}_{q}" for p, q in _exponents(order)]
    names += [f"b_{p}_{q}" for p, q in _exponents(order)]
    cov = _covariance(A[idx], lon[idx], lat[idx], w[idx], t_lon, t_lat, ca, cb, fit_tangent,
                      chi2)
    wcs, crpix = _build_wcs(ca, cb, order, p0, t_lon, t_lat, ctype, shape, x, y)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        xm, ym = wcs.all_world2pix(lon, lat, 0, quiet=True) if order > 1 else \
            wcs.wcs_world2pix(lon, lat, 0)
    dx, dy = x - xm, y - ym
    rms = float(math.sqrt(np.mean((dx[keep] ** 2 + dy[keep] ** 2) / 2.0)))
    if (~keep).any():
        notes.append(f"{int((~keep).sum())} star(s) rejected beyond {clip} robust σ")
    return WcsFit(wcs=wcs, order=order, tangent=(t_lon, t_lat), crpix=crpix, dx=dx, dy=dy,
                  rejected=~keep, rms_px=rms, chi2_reduced=chi2, n_iter=total_iter,
                  fit_tangent=bool(fit_tangent), reference_pixel=p0, parameter_names=names,
                  covariance=cov, notes=notes)


def _profiled(A, lon, lat, w, t_lon, t_lat):
    """Linear fit about the tangent point and its weighted pixel residual vector."""
    xi, eta = gnomonic(lon, lat, t_lon, t_lat)
    ca, cb = _solve(A, xi, eta, w)
    r = _pixel_residuals(A, ca, cb, xi, eta)
    return ca, cb, (r * np.sqrt(w)).ravel()


def _moved(t_lon, t_lat, de, dn):
    """The tangent point moved by (de, dn) radians east and north on the sky."""
    lo, la = inverse_gnomonic(de, dn, t_lon, t_lat)
    return float(lo), float(la)


def _fit_tangent(A, lon, lat, w, t_lon, t_lat, fit, max_iter):
    """Variable projection: Gauss–Newton in the tangent point, linear fit at each step."""
    ca, cb, r = _profiled(A, lon, lat, w, t_lon, t_lat)
    if not fit:
        return (t_lon, t_lat), ca, cb, 0
    h = 10.0 * ARCSEC
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007
        cols = []
        for de, dn in ((h, 0.0), (0.0, h)):
            _a, _b, rr = _profiled(A, lon, lat, w, *_moved(t_lon, t_lat, de, dn))
            cols.append((rr - r) / h)
        J = np.column_stack(cols)
        step, *_ = np.linalg.lstsq(J, -r, rcond=None)
        # damped: accept the step only if it lowers the residual, else halve it
        s0 = float(r @ r)
        for _half in range(8):
            cand = _moved(t_lon, t_lat, float(step[0]), float(step[1]))
            ca2, cb2, r2 = _profiled(A, lon, lat, w, *cand)
            if float(r2 @ r2) <= s0:
                break
            step = step / 2.0
        else:
            break
        t_lon, t_lat, ca, cb, r = cand[0], cand[1], ca2, cb2, r2
        if math.hypot(step[0], step[1]) < 1e-4 * ARCSEC:
            break
    return (t_lon, t_lat), ca, cb, it


def _covariance(A, lon, lat, w, t_lon, t_lat, ca, cb, fit_tangent, chi2):
    """(Jᵀ W J)⁻¹ · χ²_red of all parameters (tangent offsets in arcsec, coefficients)."""
    xi, eta = gnomonic(lon, lat, t_lon, t_lat)
    M = _linear_scale(ca, cb)
    Minv = np.linalg.inv(M)
    nt = A.shape[1]
    n = len(lon)
    # model residual in ξη: r = (ξ, η)(T) − A·(a, b); in pixels Minv·r
    cols = []
    if fit_tangent:
        h = 1.0 * ARCSEC
        for de, dn in ((h, 0.0), (0.0, h)):
            x2, e2 = gnomonic(lon, lat, *_moved(t_lon, t_lat, de, dn))
            cols.append(np.vstack([(x2 - xi) / h, (e2 - eta) / h]) * ARCSEC)  # per arcsec
    for k in range(nt):
        cols.append(np.vstack([-A[:, k], np.zeros(n)]))
    for k in range(nt):
        cols.append(np.vstack([np.zeros(n), -A[:, k]]))
    sw = np.sqrt(w)
    J = np.column_stack([(Minv @ c * sw).ravel() for c in cols])
    # coefficients in degrees (the fit is in radians)
    scale = np.ones(J.shape[1])
    off = 2 if fit_tangent else 0
    scale[off:] = math.pi / 180.0
    J = J * scale
    try:
        return np.linalg.inv(J.T @ J) * chi2
    except np.linalg.LinAlgError:
        return None


def _tangent_pixel(ca, cb, order):
    """Offset (u, v) from p₀ where the polynomial vanishes (Newton from the linear zero)."""
    M = _linear_scale(ca, cb)
    uv = -np.linalg.solve(M, np.array([ca[0], cb[0]]))
    for _ in range(20):
        A = _design(np.array([uv[0]]), np.array([uv[1]]), order)[0]
        f = np.array([A @ ca, A @ cb])
        # Jacobian of the polynomial at uv
        J = np.zeros((2, 2))
        for k, (p, q) in enumerate(_exponents(order)):
            du = p * uv[0] ** (p - 1) * uv[1] ** q if p > 0 else 0.0
            dv = q * uv[0] ** p * uv[1] ** (q - 1) if q > 0 else 0.0
            J[0] += ca[k] * np.array([du, dv])
            J[1] += cb[k] * np.array([du, dv])
        step = np.linalg.solve(J, f)
        uv = uv - step
        if np.hypot(*step) < 1e-10:
            break
    return uv


def _reexpand(ca, cb, order, duv):
    """The polynomial's coefficients about the new origin p₀ + duv (exact binomial
    re-expansion: c·(u + du)^p (v + dv)^q = c·Σ C(p,i) C(q,j) du^(p−i) dv^(q−j) u^i v^j)."""
    ex = _exponents(order)
    pos = {e: k for k, e in enumerate(ex)}
    na, nb = np.zeros(len(ex)), np.zeros(len(ex))
    for k, (p, q) in enumerate(ex):
        for i in range(p + 1):
            for j in range(q + 1):
                f = math.comb(p, i) * math.comb(q, j) * duv[0] ** (p - i) * duv[1] ** (q - j)
                na[pos[(i, j)]] += ca[k] * f
                nb[pos[(i, j)]] += cb[k] * f
    return na, nb


def _build_wcs(ca, cb, order, p0, t_lon, t_lat, ctype, shape, x, y):
    from astropy.wcs import WCS, Sip

    duv = _tangent_pixel(ca, cb, order)
    if order > 1:
        ca, cb = _reexpand(ca, cb, order, duv)
    crpix = (p0[0] + float(duv[0]), p0[1] + float(duv[1]))
    cd = np.degrees(_linear_scale(ca, cb))
    wcs = WCS(naxis=2)
    sfx = "-TAN-SIP" if order > 1 else "-TAN"
    wcs.wcs.ctype = [f"{ctype[0]:-<4}{sfx}", f"{ctype[1]:-<4}{sfx}"]
    wcs.wcs.cunit = ["deg", "deg"]
    wcs.wcs.crval = [t_lon % 360.0 if ctype[0] == "RA" else t_lon, t_lat]
    wcs.wcs.crpix = [crpix[0] + 1.0, crpix[1] + 1.0]
    wcs.wcs.cd = cd
    if ctype[0] != "RA":
        wcs.wcs.radesys = ""
        wcs.wcs.equinox = np.nan
    if shape is not None:
        wcs.pixel_shape = (int(shape[1]), int(shape[0]))
    if order > 1:
        cdi = np.linalg.inv(cd)
        a = np.zeros((order + 1, order + 1))
        b = np.zeros((order + 1, order + 1))
        for k, (p, q) in enumerate(_exponents(order)):
            if p + q >= 2:
                a[p, q], b[p, q] = cdi @ np.degrees(np.array([ca[k], cb[k]]))
        # inverse polynomials (AP, BP) on a grid over the frame (or the stars' extent)
        if shape is not None:
            gx, gy = np.meshgrid(np.linspace(0, shape[1] - 1, 25),
                                 np.linspace(0, shape[0] - 1, 25))
        else:
            gx, gy = np.meshgrid(np.linspace(x.min(), x.max(), 25),
                                 np.linspace(y.min(), y.max(), 25))
        gu, gv = gx.ravel() - crpix[0], gy.ravel() - crpix[1]
        fu = gu + sum(a[p, q] * gu**p * gv**q for p, q in _exponents(order))
        fv = gv + sum(b[p, q] * gu**p * gv**q for p, q in _exponents(order))
        inv_order = order + 1
        G = _design(fu, fv, inv_order)
        cap = np.linalg.lstsq(G, gu - fu, rcond=None)[0]
        cbp = np.linalg.lstsq(G, gv - fv, rcond=None)[0]
        ap = np.zeros((inv_order + 1, inv_order + 1))
        bp = np.zeros((inv_order + 1, inv_order + 1))
        for k, (p, q) in enumerate(_exponents(inv_order)):
            ap[p, q], bp[p, q] = cap[k], cbp[k]
        wcs.sip = Sip(a, b, ap, bp, wcs.wcs.crpix)
    wcs.wcs.set()
    return wcs, crpix
