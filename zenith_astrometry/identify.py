"""Identification: matching detections to catalogue stars, robustly, then refining.

Pixel coordinates are 0-based with x the column (the centre of the first pixel at (0, 0)).

How it works
------------
1. **Reference plane.** Catalogue stars are carried to a plane in *nominal pixels*:
   (a) from an RA/Dec hint and a plate scale, by the gnomonic projection about the hint
   (ξ, η)·F with F = 1/scale (orientation and parity unknown); (b) from a WCS hint, by
   that WCS (``all_world2pix``); (c) from site, time and a nominal camera, by
   :func:`zenith_astrometry.apparent.apparent_places` and
   :class:`zenith_astrometry.camera.CameraModel` (predicted pixels).
2. **Hypotheses** (:mod:`zenith_astrometry.matching`): star triangles of the frame and of
   the reference plane, hashed by their side ratios and size; each agreeing pair is a
   candidate similarity for either parity; the best-voted ones are scored.
3. **Decision** (:func:`verify_match`, :func:`match_reference`): the odds of the match
   against chance, astrometry.net-style, from every detection other than the hypothesis's
   own (flux order, each predicted from the pairs before it, with its centroid σ and the
   fit's leverage). The hypotheses come from nested sets of the brightest detections
   (:func:`hypothesis_stages`), smallest first; set k is accepted iff
   ln odds − ln(trials_k) − ln K ≥ ln 1e9, trials_k = every candidate hypothesis of the
   set, K the sets; else :class:`SolveError`. Reported in
   :attr:`Identification.decision`.
4. **Refinement** (:func:`refine_match`): the match grown from the centre out — from the
   verified pairs nearest the hypothesis's anchor that agree on one similarity — with a
   polynomial map whose order the data choose (BIC), refitted before each growth of the
   matched region; every pair (verified or new) re-decided at each step, a detection
   paired only when the posterior of its nearest catalogue star is ≥ 0.95 (loose
   predictions far from the matched stars, and two candidates, stay unmatched).
5. **Sky solution** (:func:`fit_sky`): a robust weighted TAN-SIP fit
   (:func:`zenith_astrometry.wcsfit.fit_wcs`; order by held-out residuals, each star's
   variance from its stated σ and the fit's own residuals, :func:`noise_model`) of the matched
   stars' ICRS positions gives a FITS WCS and the per-star residuals.

docs/frames.md ("Identification") states the rules and the figures on real frames.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
from astropy.table import Table
from scipy.spatial import cKDTree

from zenith_astrometry.exceptions import InputError, SolveError
from zenith_astrometry.matching import (
    REF_INDEX_STARS,
    Hypothesis,
    PolyMap,
    Transform,
    fit_poly,
    fit_similarity,
    hypotheses,
    inside_convex,
    poly_terms,
    polygon_area,
)
from zenith_astrometry.wcsfit import gnomonic as _wcsfit_gnomonic
from zenith_astrometry.wcsfit import inverse_gnomonic as _wcsfit_inverse_gnomonic

log = logging.getLogger(__name__)

__all__ = [
    "Identification",
    "MatchResult",
    "Verification",
    "attempt_penalty",
    "choose_sip_order",
    "decision_summary",
    "expected_noise_peaks",
    "fit_sky",
    "gnomonic",
    "hypothesis_stages",
    "identify_frame",
    "match_reference",
    "merge_depths",
    "noise_model",
    "plot_identification",
    "propagate",
    "refine_match",
    "retry_threshold",
    "scale_in_range",
    "verify_match",
]


# --- small geometry helpers ------------------------------------------------------------

gnomonic = _wcsfit_gnomonic  # one home: zenith_astrometry.wcsfit


def inverse_gnomonic(xi, eta, ra0_deg, dec0_deg):
    """(ra, dec) in degrees, RA in [0, 360), of standard coordinates (ξ, η) (radians) about
    (ra0, dec0) (:func:`zenith_astrometry.wcsfit.inverse_gnomonic`)."""
    ra, dec = _wcsfit_inverse_gnomonic(xi, eta, ra0_deg, dec0_deg)
    return np.asarray(ra) % 360.0, dec


def propagate(stars, epoch):
    """Catalogue positions moved linearly by proper motion to ``epoch`` (Julian year).

    Good to mas over decades away from the poles, enough for identification; the solver
    uses :mod:`zenith_astrometry.apparent` for the rigorous chain.
    """
    ra = np.asarray(stars["ra"], float)
    dec = np.asarray(stars["dec"], float)
    if epoch is None or "pmra" not in stars.colnames:
        return ra, dec
    dt = float(epoch) - float(stars.meta.get("epoch", 2016.0))
    pmra = np.nan_to_num(np.asarray(stars["pmra"], float))
    pmdec = np.nan_to_num(np.asarray(stars["pmdec"], float))
    cosd = np.maximum(np.cos(np.radians(dec)), 1e-6)
    return (ra + pmra * dt / 3.6e6 / cosd) % 360.0, dec + pmdec * dt / 3.6e6


# --- verification: the odds of a match against chance -----------------------------------

#: slack on the searched scale range (as the triangle hypotheses have it): a verified or
#: refined model whose scale leaves (lo / SCALE_SLACK, hi · SCALE_SLACK) is refused
SCALE_SLACK = 1.01

#: odds against chance a match must reach after the trials factor (astrometry.net's
#: ``odds_to_solve`` default): accept iff ln Λ − ln(trials) ≥ ln 1e9
ODDS_TO_ACCEPT = 1e9
#: star fractions q of the mixture (each weighted equally; a mixture of test martingales
#: is one, so the bound P(Λ ≥ K | chance) ≤ 1/K holds for the mixture)
Q_GRID = (0.05, 0.1, 0.2, 0.35, 0.5, 0.7, 0.9)
#: reference depths of the mixture: the brightest d·N_det catalogue stars on the footprint
DEPTH_FACTORS = (1.0, 2.0, 4.0)
#: stars a hypothesis must match beyond its own 3 (a guard besides the odds: never accept
#: on a single coincident star, however precise)
MIN_VERIFIED = 2
#: centroid σ assumed where a source list gives none (astrometry.net's default pixel error)
DEFAULT_SIGMA_PX = 1.0
#: floor of a centroid σ (px): catalogue positions, proper motions, unmodelled optics
SIGMA_FLOOR_PX = 0.05


@dataclass
class Verification:
    """The evidence for one hypothesis (:func:`verify_match`)."""

    #: ln Λ: natural log of the odds of the match against chance (mixture over the star
    #: fraction and the reference depth, best flux-ordered prefix)
    log_odds: float
    n_scored: int            # detections scored (hypothesis stars left out)
    n_matched: int           # detections matched in the best prefix, beyond the hypothesis
    det_index: np.ndarray    # matched detection rows, hypothesis first
    ref_index: np.ndarray    # their reference rows
    q: float                 # most probable star fraction
    n_reference: int         # reference stars on the footprint at the most probable depth
    area: float              # footprint area in the reference plane (nominal px²)
    mapping: object          # the last sequential model (pixels → reference plane)
    parity: int


class _SimilarityModel:
    """Weighted similarity with the leverage of its predictions (per-axis variance)."""

    def __init__(self, src, dst, w, parity, prior_var=None, base=None):
        self.parity = parity
        if base is not None:  # a given transform, no fitted stars yet
            self.T = base
            self.var0 = float(prior_var)
            self.zm, self.W, self.S, self.f = 0j, np.inf, np.inf, 1.0
            return
        self.T = fit_similarity(src, dst, parity, w)
        z = src[:, 0] + 1j * src[:, 1] * parity
        self.W = float(w.sum())
        self.zm = complex((w * z).sum() / self.W)
        self.S = float((w * np.abs(z - self.zm) ** 2).sum())
        r = self.T.apply(src) - dst
        dof = 2 * len(src) - 4
        chi2 = float(np.sum(w[:, None] * r**2))
        self.f = max(chi2 / dof, 1.0) if dof > 0 else 1.0
        self.var0 = 0.0

    def apply(self, xy):
        return self.T.apply(xy)

    def leverage(self, xy):
        if not np.isfinite(self.W):
            return np.full(len(xy), self.var0)
        z = xy[:, 0] + 1j * xy[:, 1] * self.parity
        return self.f * (1.0 / self.W + np.abs(z - self.zm) ** 2 * (
            abs(self.T.a) ** 2) / max(self.S, 1e-300))

    @property
    def scale(self):
        return self.T.scale


def _sequential_model(P, R, W, parity, cx, cy, s, base=None, prior_var=None):
    """The prediction model after n fitted pairs: similarity below 6, affine below 12,
    quadratic below 30, cubic from 30 (degrees of freedom ≥ the parameters)."""
    n = len(P)
    if n < 3:
        return _SimilarityModel(None, None, None, parity, prior_var=prior_var, base=base)
    if n < 6:
        return _SimilarityModel(P, R, W, parity)
    order = 1 if n < 12 else (2 if n < 30 else 3)
    return fit_poly(P, R, order, W, cx, cy, s)


def _inflation(model):
    """max(1, reduced χ²) of a fitted model: the factor on a new star's own variance."""
    if isinstance(model, _SimilarityModel):
        return model.f
    return max(float(getattr(model, "chi2_red", 1.0)), 1.0)


def _model_scale(model):
    if isinstance(model, _SimilarityModel):
        return model.scale
    # |det| of the linear part per pixel (normalised coordinates ÷ s)
    j = np.array([[model.cx[1], model.cx[2]], [model.cy[1], model.cy[2]]]) / model.s
    return math.sqrt(abs(np.linalg.det(j)))


def _det_sigma(det_sigma, n):
    """Per-axis centroid σ (px) with the floor; NaN → the median, none → the default."""
    if det_sigma is None:
        return np.full(n, DEFAULT_SIGMA_PX)
    s = np.asarray(det_sigma, float).copy()
    ok = np.isfinite(s) & (s > 0)
    if not ok.any():
        return np.full(n, DEFAULT_SIGMA_PX)
    s[~ok] = np.median(s[ok])
    return np.sqrt(s**2 + SIGMA_FLOOR_PX**2)


def _zp_stats(zp_list):
    """(zp, s) of the pairs' magnitude–flux relation: the median and the robust scatter
    (≥ 0.3 mag, widened for few pairs)."""
    zp = np.asarray(zp_list, float)
    z0 = float(np.median(zp))
    s = max(1.4826 * float(np.median(np.abs(zp - z0))), 0.3)
    return z0, math.sqrt(s**2 * (1.0 + 1.0 / len(zp)) + 0.25 / len(zp))


def _brightness_ratio(m, flux, zp_list, kern_m, bw, stats=None):
    """p(m | flux) / p(m) for candidate magnitudes m: the numerator 0.8 N(m; zp − 2.5 log f,
    s²) + 0.2 p(m), (zp, s) = :func:`_zp_stats` of the pairs so far (``stats`` if given);
    p(m) the kernel density of the footprint's magnitudes."""
    z0, s = _zp_stats(zp_list) if stats is None else stats
    m = np.asarray(m, float)
    pred = z0 - 2.5 * math.log10(flux)
    p1 = np.exp(-0.5 * ((m - pred) / s) ** 2) / (s * math.sqrt(2 * math.pi))
    p0 = np.exp(-0.5 * ((m[:, None] - kern_m[None, :]) / bw) ** 2).sum(axis=1) / (
        len(kern_m) * bw * math.sqrt(2 * math.pi))
    p0 = np.maximum(p0, 1e-12)
    r = 0.8 * p1 / p0 + 0.2
    return np.where(np.isfinite(m), r, 1.0)


def verify_match(det_xy, ref_xy, shape, transform, *, det_sigma=None, hyp_det=(),
                 hyp_ref=(), prior_sigma=None, ref_sigma=0.0, max_det=200,
                 q_grid=Q_GRID, depth_factors=DEPTH_FACTORS, det_flux=None,
                 ref_mag=None) -> Verification:
    """ln odds of a proposed match against chance (docs/frames.md, "The decision").

    The detections are scored one by one in flux order; each is predicted by a model
    fitted only to the pairs matched before it (the hypothesis stars first; similarity →
    affine → quadratic → cubic as pairs accrue), with the variance of that prediction
    (its centroid σ², the fit's leverage × max(1, reduced χ²), ``ref_sigma**2``). Its ratio
    of densities, match against chance, is

        λ_i = (1 − q) + q · (A / N_R) · Σ_j N₂(p_i; r_j, σ_i²)

    over the unclaimed reference stars within 5σ (A the frame's footprint in the
    reference plane, N_R the reference stars on it, cut to a depth of d × the detections);
    the best candidate is claimed (one-to-one) when its positional posterior at q = ½
    exceeds ½.
    Under chance E[λ_i] ≤ 1, so the running product is a non-negative supermartingale and
    P(max_k Π_{i≤k} λ_i ≥ K) ≤ 1/K (Ville). The returned ln Λ is the best prefix of the
    equal-weight mixture over ``q_grid`` × ``depth_factors`` — still a supermartingale, so
    the same bound holds with no penalty for having looked at several q or depths.

    Parameters
    ----------
    det_xy : (N, 2) detections (0-based px), brightest first.
    ref_xy : (M, 2) reference stars in the reference plane, brightest first.
    shape : (height, width) of the frame.
    transform : :class:`~zenith_astrometry.matching.Transform` from frame pixels to the
        reference plane (the hypothesis). With predicted pixels as the reference plane
        (the site + time + camera start) this is the identity ``Transform(1, 0, 1)``.
    det_sigma : per-axis centroid σ (px) per detection (NaN or None: 1 px).
    hyp_det, hyp_ref : rows of the detections and reference stars that made the
        hypothesis: left out of the score, fitted first.
    prior_sigma : σ (px) of the transform's predictions while fewer than 3 pairs are
        fitted (needed when no hypothesis stars are given).
    ref_sigma : extra σ of the reference positions (reference-plane units).
    max_det : detections scored at most.
    det_flux, ref_mag : the detections' fluxes and the reference stars' magnitudes: with
        both, each candidate's density also carries the brightness ordering, the ratio
        p(m_j | f_i) / p(m_j) of its magnitude under the frame's magnitude–flux relation
        (m ≈ zp − 2.5 log f, zp and its scatter from the pairs matched before, a fifth of
        the weight kept on p(m_j) against saturation and colour outliers) to the
        magnitude distribution of the reference stars on the footprint (its mean under
        chance is 1, so the bound is unchanged).

    Returns
    -------
    Verification
    """
    det_xy = np.asarray(det_xy, float)
    ref_xy = np.asarray(ref_xy, float)
    h, w = shape
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    s_norm = 0.5 * max(w, h)
    hyp_det = np.asarray(hyp_det, int)
    hyp_ref = np.asarray(hyp_ref, int)
    if len(hyp_det) != len(hyp_ref):
        raise ValueError("hyp_det and hyp_ref must pair up")
    if len(hyp_det) < 3 and prior_sigma is None:
        raise ValueError("verify_match needs 3 hypothesis pairs or prior_sigma")
    sig = _det_sigma(det_sigma, len(det_xy))
    parity = int(transform.parity)
    scale = transform.scale
    # the footprint of the frame in the reference plane (the border, 8 points an edge)
    t = np.linspace(0.0, 1.0, 9)[:-1]
    x0, x1, y0, y1 = -0.5, w - 0.5, -0.5, h - 0.5
    border = np.concatenate([
        np.column_stack([x0 + (x1 - x0) * t, np.full_like(t, y0)]),
        np.column_stack([np.full_like(t, x1), y0 + (y1 - y0) * t]),
        np.column_stack([x1 - (x1 - x0) * t, np.full_like(t, y1)]),
        np.column_stack([np.full_like(t, x0), y1 - (y1 - y0) * t])])
    if isinstance(transform, Transform):
        # a similarity maps the rectangle onto a parallelogram: its corners are the footprint
        border = border[::8]
    foot = transform.apply(border)
    area = polygon_area(foot)
    on = np.flatnonzero(inside_convex(foot, ref_xy))
    hyp_set = set(int(i) for i in hyp_det)
    order = [i for i in range(len(det_xy)) if i not in hyp_set][:max_det]
    n_scored = len(order)
    q = np.asarray(q_grid, float)
    n_det_all = n_scored + len(hyp_det)
    var_ref = float(ref_sigma) ** 2
    prior_var = None if prior_sigma is None else (float(prior_sigma) * scale) ** 2
    mags = None if ref_mag is None else np.asarray(ref_mag, float)
    fl = None if det_flux is None else np.asarray(det_flux, float)
    passes = []
    seen_depth = set()
    for dfac in depth_factors:
        n_keep = int(min(len(on), max(math.ceil(dfac * n_det_all), 5)))
        if n_keep in seen_depth:
            continue
        seen_depth.add(n_keep)
        rows = on[:n_keep]
        claimed = np.zeros(len(ref_xy), dtype=bool)
        claimed[hyp_ref] = True
        n_free = n_keep
        if n_keep == 0 or n_scored == 0:
            passes.append((np.zeros((len(q), n_scored)), [], [], n_keep))
            continue
        tree = cKDTree(ref_xy[rows])
        dens_norm = area / n_free
        use_mag = mags is not None and fl is not None
        if use_mag:
            mk = mags[rows]
            okm = np.isfinite(mk)
            # p(m | chance): the footprint's reference magnitudes, Gaussian kernel 0.25 mag
            kern_m = mk[okm]
            bw = 0.25
            zp_list = [mags[j] + 2.5 * math.log10(fl[i]) for i, j in zip(hyp_det, hyp_ref)
                       if np.isfinite(mags[j]) and np.isfinite(fl[i]) and fl[i] > 0]
        zp_stats = None  # (len(zp_list), its _zp_stats), recomputed when a pair is added
        P = [det_xy[i] for i in hyp_det]
        R = [ref_xy[j] for j in hyp_ref]
        Wt = [1.0 / ((sig[i] * scale) ** 2 + var_ref) for i in hyp_det]
        model = _sequential_model(np.array(P).reshape(-1, 2), np.array(R).reshape(-1, 2),
                                  np.array(Wt), parity, cx, cy, s_norm, base=transform,
                                  prior_var=prior_var)
        terms = np.zeros((len(q), n_scored))
        claims = []  # (rank, det row, ref row)
        last_fit = len(P)
        order_a = np.asarray(order, int)
        ratios = np.zeros(n_scored)
        pos = 0
        while pos < n_scored:
            # predictions of the remaining detections by the current model (it changes
            # only at a refit, so they are computed in one go)
            idx = order_a[pos:]
            pred = model.apply(det_xy[idx])
            var = model.leverage(det_xy[idx]) + _inflation(model) * (
                (sig[idx] * scale) ** 2 + var_ref)
            cands = tree.query_ball_point(pred, 5.0 * np.sqrt(var))
            refit_at = None
            for t in range(len(idx)):
                cand = cands[t]
                if not cand:
                    continue
                cand = np.asarray(cand, int)
                cand = cand[~claimed[rows[cand]]]
                if not len(cand):
                    continue
                v = var[t]
                d2 = np.sum((ref_xy[rows[cand]] - pred[t]) ** 2, axis=1)
                rj = dens_norm * np.exp(-0.5 * d2 / v) / (2.0 * math.pi * v)
                # the claim is decided on the positions alone; the score also weighs
                # the brightness ordering
                k = int(np.argmax(rj))
                claim = rj[k] > 0.5 * (1.0 + float(rj.sum()))
                if use_mag and len(zp_list) >= 3 and np.isfinite(fl[idx[t]]) and \
                        fl[idx[t]] > 0 and len(kern_m):
                    if zp_stats is None or zp_stats[0] != len(zp_list):
                        zp_stats = (len(zp_list), _zp_stats(zp_list))
                    rj = rj * _brightness_ratio(mags[rows[cand]], fl[idx[t]], zp_list,
                                                kern_m, bw, stats=zp_stats[1])
                ratio = float(rj.sum())
                ratios[pos + t] = ratio
                if claim:
                    i = int(idx[t])
                    j = int(rows[cand[k]])
                    claimed[j] = True
                    claims.append((pos + t, i, j))
                    if use_mag and np.isfinite(mags[j]) and np.isfinite(fl[i]) and fl[i] > 0:
                        zp_list.append(mags[j] + 2.5 * math.log10(fl[i]))
                    P.append(det_xy[i])
                    R.append(ref_xy[j])
                    Wt.append(1.0 / ((sig[i] * scale) ** 2 + var_ref))
                    n = len(P)
                    if n <= 6 or n >= 1.25 * last_fit:
                        model = _sequential_model(np.array(P), np.array(R), np.array(Wt),
                                                  parity, cx, cy, s_norm, base=transform,
                                                  prior_var=prior_var)
                        last_fit = n
                        refit_at = t
                        break
            pos = n_scored if refit_at is None else pos + refit_at + 1
        terms[:] = np.log((1.0 - q)[:, None] + q[:, None] * ratios[None, :])
        passes.append((terms, claims, model, n_keep))
    # the mixture over (depth, q), best prefix
    L = np.concatenate([np.cumsum(p[0], axis=1) for p in passes], axis=0)  # (C, n)
    L = np.concatenate([np.zeros((len(L), 1)), L], axis=1)                  # prefix 0
    mix = np.logaddexp.reduce(L, axis=0) - math.log(len(L))
    kbest = int(np.argmax(mix))
    cbest = int(np.argmax(L[:, kbest]))
    pbest = passes[cbest // len(q)]
    claims = [c for c in pbest[1] if c[0] < kbest]
    det_index = np.concatenate([hyp_det, np.array([c[1] for c in claims], int)])
    ref_index = np.concatenate([hyp_ref, np.array([c[2] for c in claims], int)])
    model = pbest[2] if claims or len(hyp_det) else None
    return Verification(log_odds=float(mix[kbest]), n_scored=n_scored,
                        n_matched=len(claims), det_index=det_index.astype(int),
                        ref_index=ref_index.astype(int), q=float(q[cbest % len(q)]),
                        n_reference=int(pbest[3]), area=float(area), mapping=model,
                        parity=parity)


# --- refinement: grow the match from the verified pairs ----------------------------------

@dataclass
class MatchResult:
    """Result of :func:`match_reference` / :func:`refine_match` (indices into the inputs)."""

    det_index: np.ndarray      # matched detection rows
    ref_index: np.ndarray      # their reference rows
    ambiguous: np.ndarray      # detection rows left ambiguous
    transform: Transform       # the accepted hypothesis
    mapping: PolyMap           # final polynomial map pixel → reference plane
    rms: float                 # robust per-axis residual σ in the reference plane
    tolerance: float           # typical matching radius (5 σ at the frame centre, px)
    votes: int = 0
    n_verify: int = 0
    expected_random: float = float("nan")
    notes: list = field(default_factory=list)
    verification: Verification | None = None
    decision: dict = field(default_factory=dict)
    plane: int = 0             # which reference plane (search tile) matched


def _choose_order(P, R, W, cx, cy, s, max_order):
    """Polynomial order (1…max_order) of the map with the least BIC,
    n·ln(RSS_w/n) + k·ln n (n = 2 × pairs, k = 2 × terms; the scale left free), among
    the orders with at least twice as many pairs as terms."""
    best = None
    n = len(P)
    for order in range(1, max_order + 1):
        nt = (order + 1) * (order + 2) // 2
        if n < 2 * nt:
            break
        m = fit_poly(P, R, order, W, cx, cy, s)
        r = m.apply(P) - R
        rss = float(np.sum(W[:, None] * r**2))
        bic = 2 * n * math.log(max(rss, 1e-300) / (2 * n)) + 2 * nt * math.log(2 * n)
        if best is None or bic < best[0]:
            best = (bic, m)
    return None if best is None else best[1]


def _robust_fit(det_xy, ref_xy, di, ri, sig, parity, cx, cy, s, max_order, scale, s_ex2):
    """Fit the map to the pairs with an excess variance s_ex² (unmodelled optics,
    catalogue errors: from the robust residual scatter beyond the centroid σ) and drop
    pairs beyond 4σ of it; repeated until no pair is dropped and the excess the weights
    used agrees with the one the residuals give (within a tenth of the total variance), so
    the returned model's reduced χ² is that of its own weights. Returns (model, di, ri,
    s_ex², scale)."""
    model = None
    for _ in range(8):
        W = 1.0 / ((sig[di] * scale) ** 2 + s_ex2)
        model = None
        if len(di) >= 6:
            model = _choose_order(det_xy[di], ref_xy[ri], W, cx, cy, s, max_order)
        if model is None:
            model = _SimilarityModel(det_xy[di], ref_xy[ri], W, parity)
        scale = _model_scale(model)
        r = model.apply(det_xy[di]) - ref_xy[ri]
        r2 = np.sum(r**2, axis=1)
        # per-axis robust variance from the median of the 2-D χ²₂ (median = 1.386 σ²)
        s_rob2 = float(np.median(r2)) / 1.386
        var_c = float(np.median((sig[di] * scale) ** 2))
        s_new = max(s_rob2 - var_c, 0.0)
        same = abs(s_new - s_ex2) <= 0.1 * (s_new + var_c)
        s_ex2 = s_new
        tot = (sig[di] * scale) ** 2 + s_ex2
        keep = r2 <= 32.0 * tot  # |r| ≤ 4σ per axis, 2-D
        if keep.sum() < 3 or (keep.all() and same):
            break
        di, ri = di[keep], ri[keep]
    return model, di, ri, s_ex2, scale


def _consistent_core(det_xy, ref_xy, di, ri, sig, parity, scale):
    """The pairs of (di, ri) consistent with one similarity, by least median of squares:
    every two pairs fix a similarity; the one with the least median squared residual over
    all pairs wins (robust to just under half the pairs being wrong), and the pairs within
    4σ of it are kept, σ² = the centroid variance plus the excess scatter of the median
    residual (per-axis variance median(r²)/1.386, small-sample factor (1 + 5/(n − 2))²)."""
    n = len(di)
    if n < 4:
        return di, ri
    zp = det_xy[di, 0] + 1j * parity * det_xy[di, 1]
    zr = ref_xy[ri, 0] + 1j * ref_xy[ri, 1]
    i, j = np.triu_indices(n, 1)
    dz = zp[j] - zp[i]
    ok = np.abs(dz) > 0
    i, j, dz = i[ok], j[ok], dz[ok]
    a = (zr[j] - zr[i]) / dz
    b = zr[i] - a * zp[i]
    r2 = np.abs(a[:, None] * zp[None, :] + b[:, None] - zr[None, :]) ** 2
    med = np.median(r2, axis=1)
    k = int(np.argmin(med))
    var_c = (sig[di] * scale) ** 2
    s2 = float(med[k]) / 1.386 * (1.0 + 5.0 / (n - 2)) ** 2
    tot = var_c + max(s2 - float(np.median(var_c)), 0.0)
    keep = r2[k] <= 32.0 * tot
    if keep.sum() < 3:
        return di, ri
    return di[keep], ri[keep]


def refine_match(det_xy, ref_xy, shape, det_index, ref_index, *, det_sigma=None,
                 parity=1, max_order=4, q=0.5, min_posterior=0.95, n_iter=60,
                 transform=None, anchor=None, growth=1.5, det_flux=None,
                 ref_mag=None) -> MatchResult:
    """Grow a verified match over the frame from its centre out, the model following the
    optics.

    The verified pairs (those of :func:`verify_match`) are a start, not a result: a pair
    claimed while the verification's model was still loose (a scale or rotation error of
    the hypothesis grows with the distance from where it is pinned) can be a chance
    neighbour, and a map fitted to it bends to keep it. So only the *core* — the half of
    the verified pairs nearest the ``anchor`` (at least 6) — starts the fit, and the matched
    region grows from there: repeatedly, fit the map pixels → reference plane robustly
    (order 1…``max_order`` chosen by BIC; a similarity while fewer than 6 pairs; pairs
    beyond 4σ of the fit's own residual scatter dropped), predict every detection within
    ``growth`` × the matched region's radius about the anchor with its σ (centroid ⊕
    leverage × max(1, reduced χ²) ⊕ the fit's excess scatter), and pair it with its
    nearest reference star when the posterior of that pairing, q·r₁ / ((1 − q) + q·Σr),
    r = (A/N_R)·N₂(d; σ²) over the candidates within 5σ, is at least ``min_posterior``.
    Every pair, verified or new, is re-decided at each step by the model refitted on the
    pairs inside the region so far, so a star beyond the region is never paired by a
    model that has not seen its neighbourhood: edge stars are matched right or left
    unmatched (loose predictions and two candidates stay unmatched). One-to-one: a
    reference star claimed twice goes to the more probable pairing.

    Parameters
    ----------
    anchor : (x, y) pixel where the hypothesis is pinned (default: the mean of the first
        three verified detections, the hypothesis stars of pattern matching; the
        prediction path gives the frame centre).
    growth : factor by which the matched region's radius may grow per step.
    det_flux, ref_mag : the detections' fluxes and the reference stars' magnitudes: with
        both, a reference star is a candidate for a detection only when its magnitude lies
        within the frame's magnitude–flux relation (mag ≈ zp − 2.5 log₁₀ flux, zp the
        median of the pairs so far) ± max(2 mag, 4 robust σ) — the rule the matches are
        held to afterwards —, and the density of candidates in the posterior is that of
        the footprint's reference stars in that window; verified pairs outside it are
        dropped before the core is chosen. With fewer than 6 pairs with both, positions
        alone.

    Returns
    -------
    MatchResult
    """
    det_xy = np.asarray(det_xy, float)
    ref_xy = np.asarray(ref_xy, float)
    h, w = shape
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    s_norm = 0.5 * max(w, h)
    sig = _det_sigma(det_sigma, len(det_xy))
    di = np.asarray(det_index, int)
    ri = np.asarray(ref_index, int)
    if len(di) < 3:
        raise SolveError(f"only {len(di)} verified pair(s): nothing to refine")
    if anchor is None:
        anchor = det_xy[di[:3]].mean(axis=0)
    use_mag = det_flux is not None and ref_mag is not None
    if use_mag:
        with np.errstate(divide="ignore", invalid="ignore"):
            inst = -2.5 * np.log10(np.asarray(det_flux, float))
        inst = np.where(np.isfinite(inst), inst, np.nan)
        mags = np.asarray(ref_mag, float)

    def photometry(di, ri):
        """(zp, window) of the pairs' magnitude–flux relation; None with < 6 usable."""
        if not use_mag:
            return None
        zp = mags[ri] - inst[di]
        ok = np.isfinite(zp)
        if ok.sum() < 6:
            return None
        z0 = float(np.median(zp[ok]))
        spread = 1.4826 * float(np.median(np.abs(zp[ok] - z0)))
        return z0, max(2.0, 4.0 * spread)

    phot = photometry(di, ri)
    if phot is not None:
        zp = mags[ri] - inst[di]
        plausible = ~np.isfinite(zp) | (np.abs(zp - phot[0]) <= phot[1])
        if plausible.sum() >= 3:
            di, ri = di[plausible], ri[plausible]
    rd = np.hypot(det_xy[:, 0] - anchor[0], det_xy[:, 1] - anchor[1])
    rd_max = float(rd.max())
    # the core: the verified pairs nearest the anchor
    n_core = min(len(di), max(6, math.ceil(0.5 * len(di))))
    core = np.argsort(rd[di], kind="stable")[:n_core]
    di, ri = _consistent_core(det_xy, ref_xy, di[core], ri[core], sig, parity,
                              transform.scale if transform is not None else 1.0)
    confirmed = False
    prev = None
    history = []
    reach = 0.0
    model = None
    n_all = len(ref_xy)
    scale = transform.scale if transform is not None else 1.0
    s_ex2 = 0.0
    amb = np.zeros(len(det_xy), dtype=bool)
    for _it in range(n_iter):
        model, di, ri, s_ex2, scale = _robust_fit(det_xy, ref_xy, di, ri, sig, parity,
                                                  cx, cy, s_norm, max_order, scale,
                                                  s_ex2)
        if len(di) < 3:
            break
        # reference stars as deep as the matched ones go (brightness order), 1.5 × the
        # deepest matched rank + 10: a faint catalogue star is not a candidate for a
        # detection while nothing near its depth has matched; with the photometry, the
        # magnitude window of each detection says it
        phot = photometry(di, ri)
        n_cut = n_all if phot is not None else int(min(n_all, 1.5 * (int(ri.max()) + 1)
                                                       + 10))
        tree = cKDTree(ref_xy[:n_cut])
        k_max = min(16 if phot is not None else 8, n_cut)
        # the region predicted this step: growth × the matched pairs' extent, at least
        # the last step's (widened by ``growth`` when the pairs inside stopped changing)
        reach = max(reach, growth * float(rd[di].max()))
        region = rd <= reach
        pred = model.apply(det_xy)
        var = model.leverage(det_xy) + _inflation(model) * ((sig * scale) ** 2 + s_ex2)
        sd = np.sqrt(var)
        # the footprint density of reference stars
        foot = model.apply(np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5],
                                     [-0.5, h - 0.5]]))
        area = polygon_area(foot)
        on_ref = inside_convex(foot, ref_xy[:n_cut])
        n_on = max(int(on_ref.sum()), 1)
        d, j = tree.query(pred, k=k_max, distance_upper_bound=float(5.0 * sd[region].max()))
        d = np.atleast_2d(d)
        j = np.atleast_2d(j)
        inside = (d <= 5.0 * sd[:, None]) & region[:, None]
        dn = area / n_on
        bright = np.ones(d.shape)
        if phot is not None:
            # the brightness ordering, as in verify_match: candidates within the magnitude
            # window of the detection's predicted magnitude, each weighted by
            # p(m | flux) / p(m) (the frame's magnitude–flux relation against the
            # footprint's magnitude distribution)
            z0, win = phot
            pm = z0 + inst
            jm = mags[np.minimum(j, n_cut - 1)]
            fin = np.isfinite(pm)[:, None] & np.isfinite(jm)
            inside &= ~fin | (np.abs(jm - pm[:, None]) <= win)
            zp = mags[ri] - inst[di]
            zp = zp[np.isfinite(zp)]
            s_m = max(1.4826 * float(np.median(np.abs(zp - z0))), 0.3)
            s_m = math.sqrt(s_m**2 * (1.0 + 1.0 / len(zp)) + 0.25 / len(zp))
            m_on = mags[:n_cut][on_ref]
            m_on = m_on[np.isfinite(m_on)]
            if len(m_on):
                bw = 0.25
                grid = np.arange(m_on.min() - 4 * bw, m_on.max() + 4 * bw + 0.02, 0.02)
                hist = np.bincount(np.clip(np.rint((m_on - grid[0]) / 0.02).astype(int), 0,
                                           len(grid) - 1), minlength=len(grid))
                kern = np.exp(-0.5 * (np.arange(-4 * bw, 4 * bw + 0.01, 0.02) / bw) ** 2)
                p0g = np.convolve(hist, kern, mode="same") / (len(m_on) * bw
                                                              * math.sqrt(2 * math.pi))
                with np.errstate(invalid="ignore"):
                    p0 = np.maximum(np.interp(jm, grid, p0g, left=0.0, right=0.0), 1e-12)
                    p1 = np.exp(-0.5 * ((jm - pm[:, None]) / s_m) ** 2) / (
                        s_m * math.sqrt(2 * math.pi))
                    bright = np.where(fin, 0.8 * p1 / p0 + 0.2, 1.0)
        # the nearest admissible candidate first
        dd = np.where(inside, d, np.inf)
        o = np.argsort(dd, axis=1, kind="stable")
        d = np.take_along_axis(d, o, axis=1)
        j = np.take_along_axis(j, o, axis=1)
        inside = np.take_along_axis(inside, o, axis=1)
        bright = np.take_along_axis(bright, o, axis=1)
        with np.errstate(over="ignore", invalid="ignore"):
            r = np.where(inside, dn * bright * np.exp(-0.5 * d**2 / var[:, None])
                         / (2 * math.pi * var[:, None]), 0.0)
        tot = r.sum(axis=1)
        post = q * r[:, 0] / ((1.0 - q) + q * tot)
        cand = np.where(inside[:, 0] & (post >= min_posterior), j[:, 0], -1)
        # one-to-one: the more probable pairing wins
        amb = inside[:, 0] & (post < min_posterior)
        order_ = np.argsort(-post)
        seen = set()
        for i in order_:
            if cand[i] < 0:
                continue
            if int(cand[i]) in seen:
                cand[i] = -1
                amb[i] = True
            else:
                seen.add(int(cand[i]))
        new_di = np.flatnonzero(cand >= 0)
        new_ri = cand[new_di]
        log.debug("refine: %d pairs in, %d out (reach %.0f of %.0f px); model %s order %s, "
                  "inflation %.2f, N_on %d", len(di), len(new_di), reach, rd_max,
                  type(model).__name__, getattr(model, "order", "sim"), _inflation(model),
                  n_on)
        if len(new_di) < 3:
            break
        confirmed = True
        key = (tuple(new_di), tuple(new_ri))
        di, ri = new_di, new_ri
        if key != prev and key in history:
            # a cycle (a pair the posterior admits and the robust fit drops): keep the
            # pairs every state of the cycle agrees on
            cyc = history[history.index(key):]
            common = set(zip(*key))
            for k_ in cyc:
                common &= set(zip(*k_))
            keep = np.array([(a, b) in common for a, b in zip(di, ri)], dtype=bool)
            if keep.sum() >= 3:
                di, ri = di[keep], ri[keep]
            key = (tuple(di), tuple(ri))
            history = []
            if reach >= rd_max:
                break
            reach *= growth
        elif key == prev:  # stable in this region: grow it, or done
            if reach >= rd_max:
                break
            reach *= growth
        history.append(key)
        prev = key
    if not confirmed:
        raise SolveError(f"the verified match did not survive its refinement: no 3 pairs "
                         f"unambiguous at the refitted model (of {len(det_index)} verified)")
    res_r = model.apply(det_xy[di]) - ref_xy[ri]
    rr = np.hypot(res_r[:, 0], res_r[:, 1])
    rms = float(1.4826 * np.median(rr) / 1.1774) if len(rr) else float("nan")
    lev0 = float(np.sqrt(model.leverage(np.array([[cx, cy]]))[0] + (
        np.median(sig) * _model_scale(model)) ** 2))
    return MatchResult(det_index=di, ref_index=ri, ambiguous=np.flatnonzero(amb),
                       transform=transform, mapping=model, rms=rms,
                       tolerance=5.0 * lev0 / max(_model_scale(model), 1e-12))


def _distinct(v1, v2, shape):
    """Whether two verified hypotheses are different solutions: another parity, or fewer
    than half of the smaller one's pairs (detection, reference star) in common."""
    if v1.parity != v2.parity:
        return True
    a = set(zip(v1.det_index.tolist(), v1.ref_index.tolist()))
    b = set(zip(v2.det_index.tolist(), v2.ref_index.tolist()))
    return len(a & b) < 0.5 * max(min(len(a), len(b)), 1)


def scale_in_range(model, scale_range) -> bool:
    """Whether a fitted model's plate scale (the square root of the determinant of its
    linear part, nominal units) lies in the searched range ``(lo, hi)`` widened by
    :data:`SCALE_SLACK`; True for no model. A hypothesis whose verified or refined
    model leaves it is not one of the hypotheses the trials count (its refits freed
    the scale): refused, whichever path (pattern matching or prediction) proposed it."""
    if model is None:
        return True
    sc = _model_scale(model)
    return scale_range[0] / SCALE_SLACK <= sc <= scale_range[1] * SCALE_SLACK


#: the keys of a decision as every output reports it (``identify --json``, the chain's
#: per-frame reports, fix.json, the star tables): docs/cli.md, ``decision``
DECISION_KEYS = ("method", "accepted", "log_odds", "threshold", "log_odds_to_accept",
                 "trials", "hypothesis_stage", "n_stages", "n_det_hypotheses",
                 "n_hypotheses_scored", "second_log_odds", "n_verified", "n_scored", "q",
                 "n_reference", "n_planes", "depth_attempt", "extraction_threshold",
                 "tolerance_px")


def decision_summary(decision) -> dict:
    """The accept/reject decision (:attr:`Identification.decision`) as it is reported:
    the :data:`DECISION_KEYS`, null where a start does not have one (``tolerance_px`` of
    pattern matching, the hypothesis sets of the prediction); {} for none."""
    if not decision:
        return {}
    return {k: decision.get(k) for k in DECISION_KEYS}


def attempt_penalty(attempt: int) -> float:
    """ln(attempt): what the ``attempt``-th extraction depth of a frame adds to the
    acceptance threshold (docs/frames.md, "Extraction depth"). A frame may be decided on
    at several depths; attempt k is accepted iff ln Λ ≥ ln 1e9 + ln trials + ln K + ln k
    (K the hypothesis sets, :func:`hypothesis_stages`), so the
    chance of a false accept over K depths is ≤ Σ_k 1/(k · 1e9) (1.5e-9 for the two
    depths :func:`identify_frame` tries)."""
    return math.log(max(int(attempt), 1))


#: the fewest detections a hypothesis set is made from (:func:`hypothesis_stages`)
FIRST_STAGE_DETECTIONS = 6


def hypothesis_stages(n_det: int) -> list:
    """The nested sets of brightest detections the hypotheses are made from, in turn.

    The hypotheses of set k are the triangle pairs of the brightest ``n_k`` detections
    (and the proportionally brightest reference stars); the sets grow geometrically by
    about 2 from :data:`FIRST_STAGE_DETECTIONS` to ``n_det`` (6, 13, 30 for 30; 6, 15
    for 15; one set below 9). Set k is accepted iff
    ln Λ ≥ ln 1e9 + ln trials_k + ln K (+ ln depth), K the number of sets: a Bonferroni
    split of the false-accept probability 1e-9 over the sets, so the bound holds over all
    of them, while a frame whose brightest few detections carry the solution pays the
    trials of those few rather than of every triangle its noise peaks make
    (docs/frames.md, "The decision")."""
    n_det = int(n_det)
    n0 = FIRST_STAGE_DETECTIONS
    k = round(math.log2(n_det / n0)) if n_det > n0 else 0
    if k < 1:
        return [max(n_det, 0)]
    sizes = [round(n0 * (n_det / n0) ** (i / k)) for i in range(k + 1)]
    out = []
    for v in sizes:
        if not out or v > out[-1]:
            out.append(v)
    out[-1] = n_det
    return out


def match_reference(det_xy, ref_xy, shape, *, scale_tolerance=0.03, scale_range=None,
                    max_offset=None, n_det=30, n_ref=None, det_weights=None,
                    det_sigma=None, max_hypotheses=12, odds_to_accept=ODDS_TO_ACCEPT,
                    max_order=4, min_matches=None, det_flux=None,
                    ref_mag=None, attempt=1, hyp_rows=None) -> MatchResult:
    """Match detections (pixels) to reference stars (nominal pixels), robustly.

    Hypotheses from star triangles (:func:`zenith_astrometry.matching.hypotheses`) of
    nested sets of the brightest detections (:func:`hypothesis_stages`: 6, …, ``n_det``),
    smallest first, each scored by :func:`verify_match`; the best of set k is accepted iff
    ln Λ − ln(trials_k) − ln K ≥ ln ``odds_to_accept`` (trials_k = every candidate
    hypothesis of the set that passed the search filters: both parities, the scale range,
    the search region; K the number of sets, a Bonferroni split of the false-accept
    probability) and it matches at least ``MIN_VERIFIED`` (2) stars beyond its own; the
    first set that accepts decides, and its hypothesis is grown by :func:`refine_match`.

    Parameters
    ----------
    det_xy : (N, 2) detections, brightest first (0-based px).
    ref_xy : (M, 2) reference stars in the reference plane (nominal px), brightest first;
        or a list of such planes (search tiles): every plane's candidates count as trials,
        the best hypothesis over all is decided on (``MatchResult.plane`` says which).
    shape : (height, width) of the frame.
    scale_tolerance : relative uncertainty of the nominal plate scale (default 3 %);
        or ``scale_range`` = (lo, hi) factors.
    max_offset : largest shift (px) of the frame centre in the reference plane.
    det_sigma : per-axis centroid σ per detection (px); ``det_weights`` (1/σ²) is the
        older spelling.
    det_flux, ref_mag : detection fluxes and reference magnitudes (one array per plane)
        for the brightness term of :func:`verify_match`.
    attempt : which extraction depth of the frame this is (1 the first): ln ``attempt``
        is added to the threshold (:func:`attempt_penalty`).
    hyp_rows : rows of ``det_xy`` (brightest first) that may make hypotheses (default
        all): at a deeper extraction depth the detections of the first depth, so the
        hypotheses (and their trials) are those of the first depth and the fainter
        detections only add evidence to them.

    Raises
    ------
    SolveError
        When the best hypothesis does not reach the odds (the message gives them).
    """
    det_xy = np.asarray(det_xy, float)
    if det_sigma is None and det_weights is not None:
        with np.errstate(divide="ignore", invalid="ignore"):
            det_sigma = 1.0 / np.sqrt(np.asarray(det_weights, float))
    if scale_range is None:
        scale_range = (1.0 / (1.0 + scale_tolerance), 1.0 + scale_tolerance)
    planes = ref_xy if isinstance(ref_xy, (list, tuple)) else [ref_xy]
    planes = [np.asarray(p, float) for p in planes]
    ref_mags = None
    if ref_mag is not None and det_flux is not None:
        ref_mags = ref_mag if isinstance(ref_mag, (list, tuple)) else [ref_mag]
        ref_mags = [np.asarray(m, float) for m in ref_mags]
    hyp_rows = None if hyp_rows is None else np.asarray(hyp_rows, int)
    det_hyp = det_xy if hyp_rows is None else det_xy[hyp_rows]
    if len(det_hyp) < 3:  # e.g. every first-depth detection a hot pixel or cosmic ray
        raise SolveError(f"no identification: {len(det_hyp)} detection(s) to make star "
                         "triangles from (at least 3 needed)")
    stages = hypothesis_stages(min(n_det, len(det_hyp)))
    n_stages = len(stages)
    cache = {}          # a hypothesis is a function of its triangle pair: verified once

    def in_range(v):
        # a hypothesis whose verified model left the searched scale range is not one of
        # the hypotheses the trials count (the sequential refits free the scale): refused
        return not v.n_matched or scale_in_range(v.mapping, scale_range)

    seen = []           # every (log_odds, hypothesis, verification, plane) verified
    results = []        # per stage: (margin, stage, scored, trials, threshold, off, all_off)
    errors = []
    def stage_refs(nd_s):
        return 3 * nd_s if n_ref is None else int(min(n_ref, max(3 * nd_s, math.ceil(
            n_ref * nd_s / stages[-1]))))

    # one triangle index of the reference stars for every set (the largest set's)
    n_index = min(30 * math.ceil(stage_refs(stages[-1]) / 30), REF_INDEX_STARS)
    for stage, nd_s in enumerate(stages, start=1):
        nr_s = stage_refs(nd_s)
        scored = []
        n_cand = 0
        for k, plane in enumerate(planes):
            try:
                hyps, nc = hypotheses(det_hyp, plane, shape, scale_range=scale_range,
                                      max_offset=max_offset, n_det=nd_s, n_ref=nr_s,
                                      max_hypotheses=max_hypotheses if stage == n_stages
                                      else max(1, max_hypotheses // 2),
                                      n_ref_index=max(n_index, nr_s))
            except SolveError as exc:
                errors.append(exc)
                continue
            n_cand += nc
            for hy in hyps:
                if hyp_rows is not None:
                    hy = Hypothesis(transform=hy.transform,
                                    det_index=hyp_rows[hy.det_index],
                                    ref_index=hy.ref_index, votes=hy.votes)
                key = (k, hy.transform.parity, tuple(hy.det_index.tolist()),
                       tuple(hy.ref_index.tolist()))
                if key not in cache:
                    v = verify_match(det_xy, plane, shape, hy.transform,
                                     det_sigma=det_sigma, hyp_det=hy.det_index,
                                     hyp_ref=hy.ref_index, det_flux=det_flux,
                                     ref_mag=None if ref_mags is None else ref_mags[k])
                    cache[key] = (v.log_odds, hy, v, k)
                    seen.append(cache[key])
                scored.append(cache[key])
        if not scored:
            continue
        n_scored = len(scored)
        eligible = [t for t in scored if in_range(t[2])]
        all_off = not eligible
        scored = sorted(eligible if eligible else scored, key=lambda t: -t[0])
        trials = max(n_cand, n_scored)
        threshold = (math.log(odds_to_accept) + math.log(trials) + math.log(n_stages)
                     + attempt_penalty(attempt))
        best = scored[0]
        ok = best[0] >= threshold and best[2].n_matched >= MIN_VERIFIED and not all_off
        results.append((best[0] - threshold if not all_off else -math.inf, stage, scored,
                        trials, threshold, n_scored - len(eligible), all_off, ok, nd_s))
        log.debug("hypothesis set %d (brightest %d): %d trials, best ln odds %.1f "
                  "(%d verified) against %.1f", stage, nd_s, trials, best[0],
                  best[2].n_matched, threshold)
        if ok:
            break
    if not results:
        raise errors[0]
    # the stage that decided: the first that accepts, else the one closest to accepting
    acc = [r for r in results if r[7]]
    _m, stage, scored, trials, threshold, off_scale, all_off, accepted, nd_s = (
        acc[0] if acc else max(results, key=lambda r: r[0]))
    best_L, best_h, best_v, best_k = scored[0]
    ref_xy = planes[best_k]
    second = next((s for s in sorted(seen, key=lambda t: -t[0])
                   if s[2] is not best_v and _distinct(s[2], best_v, shape)), None)
    decision = {
        "method": "pattern",
        "accepted": bool(accepted),
        "log_odds": float(best_L),
        "threshold": float(threshold),
        "log_odds_to_accept": float(math.log(odds_to_accept)),
        "trials": int(trials),
        "hypothesis_stage": int(stage),
        "n_stages": int(n_stages),
        "n_det_hypotheses": int(nd_s),
        "n_hypotheses_scored": len(seen),
        "second_log_odds": None if second is None else float(second[0]),
        "n_verified": int(best_v.n_matched),
        "n_scored": int(best_v.n_scored),
        "q": float(best_v.q),
        "n_reference": int(best_v.n_reference),
        "votes": int(best_h.votes),
        "n_planes": len(planes),
        "n_off_scale": off_scale,
        "depth_attempt": int(attempt),
    }
    if not accepted:
        why = ("; every hypothesis's verified model left the searched scale range "
               "(a wrong scale hint?)" if all_off else
               "" if best_v.n_matched >= MIN_VERIFIED else
               f"; only {best_v.n_matched} star(s) beyond the hypothesis")
        extra = f" + ln {attempt} depths" if attempt > 1 else ""
        sets = (f" + ln {n_stages} hypothesis sets; the best from the brightest {nd_s} "
                "detections" if n_stages > 1 else "")
        err = SolveError(f"no identification: the best hypothesis has ln odds "
                         f"{best_L:.1f} against chance, {threshold:.1f} needed "
                         f"(ln {odds_to_accept:.0e} + ln {trials} trials{sets}{extra}){why}")
        err.decision = decision
        raise err
    res = refine_match(det_xy, ref_xy, shape, best_v.det_index, best_v.ref_index,
                       det_sigma=det_sigma, parity=best_h.transform.parity,
                       max_order=max_order, q=max(best_v.q, 0.05),
                       transform=best_h.transform, det_flux=det_flux,
                       ref_mag=None if ref_mags is None else ref_mags[best_k])
    sc = _model_scale(res.mapping)
    if not scale_in_range(res.mapping, scale_range):
        decision["accepted"] = False
        err = SolveError(f"no identification: the refined match has a plate scale "
                         f"{sc:.3f} × the nominal one, outside the searched "
                         f"{scale_range[0]:.3f}–{scale_range[1]:.3f} (a wrong scale hint?)")
        err.decision = decision
        raise err
    res.votes = best_h.votes
    res.n_verify = best_v.n_scored
    res.verification = best_v
    res.decision = decision
    res.plane = best_k
    return res


# --- the sky fit (TAN-SIP through zenith_astrometry.wcsfit) ------------------------------

def _tan_sip(x, y, ra, dec, shape, order, var):
    """One TAN(-SIP) fit of order ``order`` (:func:`zenith_astrometry.wcsfit.fit_wcs`,
    weights 1/var, no clipping: :func:`fit_sky` rejects by the noise model); (WCS,
    residuals (N, 2) observed − WCS(star) in px)."""
    from zenith_astrometry.wcsfit import fit_wcs, n_terms

    f = fit_wcs(x, y, ra, dec, order=order, sigma=np.sqrt(var), shape=shape, clip=None,
                min_stars=n_terms(order) + 1)
    return f.wcs, np.column_stack([f.dx, f.dy])


def choose_sip_order(x, y, ra, dec, shape, weights=None, max_order=4):
    """TAN-SIP order (1…``max_order``) chosen by the data: the least leave-one-out
    (held-out) weighted residual of the linear fit in standard coordinates, among the orders
    with at least twice as many stars as terms per axis.

    The held-out residual of star i is its fitted residual / (1 − h_ii) (h the hat
    matrix), so an order that fits noise (large leverage) loses. The standard coordinates
    are about the tangent point of the TAN fit (:func:`zenith_astrometry.wcsfit.fit_wcs`).
    """
    from zenith_astrometry.wcsfit import fit_wcs

    x, y = np.asarray(x, float), np.asarray(y, float)
    n = len(x)
    h, w = shape
    wts = np.ones(n) if weights is None else np.asarray(weights, float)
    if n < 6:
        return 1
    t = fit_wcs(x, y, ra, dec, order=1, sigma=1.0 / np.sqrt(wts), shape=shape,
                clip=None).tangent
    xi, eta = gnomonic(ra, dec, t[0], t[1])
    crx, cry = (w - 1) / 2.0, (h - 1) / 2.0
    s = 0.5 * max(w, h)
    best = (np.inf, 1)
    for order in range(1, max_order + 1):
        nt = (order + 1) * (order + 2) // 2
        if n < 2 * nt:
            break
        A = poly_terms((x - crx) / s, (y - cry) / s, order)
        sw = np.sqrt(wts)[:, None]
        Aw = A * sw
        pinv = np.linalg.pinv(Aw)
        hat = np.einsum("ij,ji->i", Aw, pinv)
        r2 = 0.0
        for comp in (xi, eta):
            bw = comp * sw[:, 0]
            rw = bw - Aw @ (pinv @ bw)
            r2 = r2 + (rw / np.maximum(1.0 - hat, 1e-6)) ** 2
        loo = float(np.mean(r2))
        if loo < best[0]:
            best = (loo, order)
    return best[1]


def noise_model(r2, s2, dof):
    """The centroid variance per axis of every matched star, from the fit's own residuals:
    vᵢ = e + k²·s²ᵢ (s²ᵢ the stated per-axis σ², r²ᵢ the 2-D residual), by maximum
    likelihood (the residuals scaled by 2n/dof for the fitted parameters).

    e ≥ 0 is the scatter beyond the stated σ that no star's photon noise explains
    (unmodelled optics, PSF changes across a wide lens, catalogue errors); k the factor by
    which the stated σ are off (a frame whose noise the extraction misjudged: a sky clipped
    to 0, 8-bit quantisation, correlated noise). k is kept at 1 (e alone) unless freeing it
    raises the likelihood by more than ½·ln(2n) (BIC), so the stated σ stand when they
    explain the scatter. Returns (e, k²).
    """
    from scipy.optimize import minimize

    r2 = np.asarray(r2, float)
    s2 = np.maximum(np.asarray(s2, float), 1e-12)
    n = len(r2)
    if dof <= 0 or n < 2:
        return 0.0, 1.0
    c = 2.0 * n / dof

    def nll(e, k2):
        v = e + k2 * s2
        return float(np.sum(c * r2 / (2.0 * v) + np.log(v)))

    e1 = _excess_variance(r2, s2, dof)
    best1 = nll(max(e1, 1e-12), 1.0)
    if n < 6:
        return e1, 1.0
    scale = float(np.median(r2)) + 1e-12

    def f(p):
        return nll(np.exp(p[0]) * scale, np.exp(p[1]))

    out = None
    for p0 in ([math.log(max(e1, 1e-6 * scale) / scale), 0.0],
               [math.log(1e-3), math.log(max(np.sum(r2 / s2) / (2.0 * n), 1e-6))]):
        r = minimize(f, p0, method="Nelder-Mead", options={"xatol": 1e-4, "fatol": 1e-6})
        if out is None or r.fun < out.fun:
            out = r
    if best1 - out.fun > 0.5 * math.log(2 * n):
        return float(np.exp(out.x[0]) * scale), float(np.exp(out.x[1]))
    return e1, 1.0


def _excess_variance(r2, s2, dof):
    """e ≥ 0 with Σ r²ᵢ/(s²ᵢ + e) = dof (r² 2-D, s² per axis): the scatter beyond the
    stated centroid σ (unmodelled optics, catalogue errors, σ too small for saturated
    stars), from the frame's own residuals."""
    r2 = np.asarray(r2, float)
    s2 = np.asarray(s2, float)
    if dof <= 0 or np.sum(r2 / s2) <= dof:
        return 0.0
    lo, hi = 0.0, float(np.max(r2)) + 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if np.sum(r2 / (s2 + mid)) > dof:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def fit_sky(x, y, ra, dec, shape, sigma, order=None, max_order=4, clip=5.0):
    """Robust weighted TAN-SIP fit of matched stars (:func:`zenith_astrometry.wcsfit.fit_wcs`).

    Weights 1/vᵢ, vᵢ = e + k²·σᵢ² the noise model of the fit's own residuals
    (:func:`noise_model`); the order chosen by held-out residuals
    (:func:`choose_sip_order`) unless given; matches beyond ``clip`` √vᵢ (2-D) are
    rejected and the fit is repeated (at most a fifth of the stars, at least 6 kept).

    Returns
    -------
    (wcs, residuals (N, 2) with NaN rows for rejected stars, order, (e px², k²),
    n_rejected)
    """
    x, y = np.asarray(x, float), np.asarray(y, float)
    ra, dec = np.asarray(ra, float), np.asarray(dec, float)
    s2 = np.maximum(np.asarray(sigma, float) ** 2, SIGMA_FLOOR_PX**2)
    n = len(x)
    keep = np.ones(n, dtype=bool)
    e, k2 = 0.0, 1.0
    for it in range(9):
        k = np.flatnonzero(keep)
        var = e + k2 * s2[k]
        # the first pass is a plain TAN: its residuals give the noise model (e, k²) the
        # order is then chosen with, so that stars with a tiny stated σ (bright stars of
        # unknown gain: no photon noise in their σ) do not pull a high order through
        # themselves before the scatter beyond their σ is known
        o = order if order is not None else 1 if it == 0 else choose_sip_order(
            x[k], y[k], ra[k], dec[k], shape, weights=1.0 / var, max_order=max_order)
        while (o + 1) * (o + 2) // 2 + 2 > len(k) and o > 1:
            o -= 1
        wcs, r = _tan_sip(x[k], y[k], ra[k], dec[k], shape, o, var)
        nt = (o + 1) * (o + 2) // 2
        r2 = np.sum(r**2, axis=1)
        e_new, k2_new = noise_model(r2, s2[k], 2 * (len(k) - nt))
        var_new = e_new + k2_new * s2[k]
        bad = r2 > clip**2 * var_new
        converged = np.all(np.abs(var_new - var) <= 0.05 * var)
        e, k2 = e_new, k2_new
        # never more than a fifth of the stars, never below 6
        if it == 0 and order is None:
            continue
        if bad.any() and keep.sum() - bad.sum() >= 6 and (~keep).sum() + bad.sum() <= n / 5:
            keep[k[bad]] = False
            continue
        if converged:
            break
    resid = np.full((n, 2), np.nan)
    resid[k] = r
    return wcs, resid, o, (e, k2), int((~keep).sum())


def wcs_summary(wcs) -> dict:
    """Centre, scale, rotation and parity of a celestial WCS (for reports and JSON).

    ``rotation_deg`` is the position angle of the frame's +y axis, east of north
    (astrometry.net's "up is … degrees E of N"), ``scale_arcsec`` the plate scale, both at
    the frame centre (the local Jacobian of the WCS there, not the CD matrix at CRPIX: the
    north direction turns by Δα·sin δ between the two); ``parity`` is +1 when the image
    shows the sky as seen (north up → east left) and −1 when mirrored.
    """
    cd = wcs.pixel_scale_matrix
    h, w = (wcs.pixel_shape[1], wcs.pixel_shape[0]) if wcs.pixel_shape else (0, 0)
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    cra, cdec = (float(v) for v in wcs.all_pix2world(cx, cy, 0))
    # the Jacobian d(ξ, η)/d(x, y) at the centre, by central differences of ±0.5 px
    px = np.array([cx + 0.5, cx - 0.5, cx, cx])
    py = np.array([cy, cy, cy + 0.5, cy - 0.5])
    r, d = wcs.all_pix2world(px, py, 0)
    xi, eta = gnomonic(r, d, cra, cdec)
    jac = np.degrees(np.array([[xi[0] - xi[1], xi[2] - xi[3]],
                               [eta[0] - eta[1], eta[2] - eta[3]]]))
    det = float(np.linalg.det(jac))
    scale = math.sqrt(abs(det)) * 3600.0
    # direction of +y on the sky: (dξ, dη) = J · (0, 1)
    rot = math.degrees(math.atan2(jac[0, 1], jac[1, 1])) % 360.0
    parity = 1 if det < 0 else -1
    header = wcs.to_header(relax=True)
    return {
        "ctype": list(wcs.wcs.ctype),
        "crval": [float(v) for v in wcs.wcs.crval],
        "crpix": [float(v) - 1.0 for v in wcs.wcs.crpix],
        "cd": [[float(v) for v in row] for row in cd],
        "sip_order": int(header.get("A_ORDER", 1)),
        "center_ra": cra % 360.0,
        "center_dec": cdec,
        "scale_arcsec": scale,
        "rotation_deg": rot,
        "parity": parity,
    }


# --- the frame-level driver ------------------------------------------------------------

@dataclass
class Identification:
    """Identified stars of one frame."""

    #: all detections (brightest first) plus ``catalog_id`` (str or None), ``catalog_row``
    #: (row of :attr:`catalog`, −1 if unidentified), ``ra_deg``/``dec_deg`` (the star's
    #: position at the epoch used; ICRS at the instant for the site start), ``mag``,
    #: ``resid_x``/``resid_y`` (px, observed − TAN-SIP), ``ambiguous``
    stars: Table
    n_detected: int
    n_matched: int
    n_unmatched: int
    n_ambiguous: int
    rms_px: float                # 2-D RMS of the TAN-SIP residuals of the matched stars
    wcs: object                  # astropy.wcs.WCS of the TAN-SIP fit
    start: str
    n_reference: int
    notes: list
    catalog: Table | None = None         # the catalogue stars searched (rows: catalog_row)
    tolerance_px: float = float("nan")   # final matching radius
    expected_false: float = float("nan")  # chance coincidences expected at that radius
    n_in_field: int = 0                  # catalogue stars on the frame (final WCS)
    #: the accept/reject decision (:func:`match_reference`): ``accepted``, ``log_odds``
    #: (ln of the odds against chance), ``threshold`` (ln 1e9 + ln trials + ln n_stages
    #: + ln depth), ``trials``, ``hypothesis_stage``, ``n_stages``,
    #: ``second_log_odds`` (the best distinct other hypothesis), ``n_verified``, …
    decision: dict = field(default_factory=dict)
    sip_order: int = 0                   # order of the final TAN-SIP fit

    @property
    def log_odds(self) -> float:
        return float(self.decision.get("log_odds", float("nan")))

    @property
    def log_odds_threshold(self) -> float:
        return float(self.decision.get("threshold", float("nan")))

    @property
    def trials(self) -> int:
        return int(self.decision.get("trials", 0))

    @property
    def n_trials(self) -> int:
        """The same as :attr:`trials` (the name the reduction chain reports)."""
        return self.trials

    @property
    def second_log_odds(self):
        return self.decision.get("second_log_odds")


def not_stars(det) -> np.ndarray:
    """Detections that are not star images, by their shape against the frame's own stars:
    'trail' (elongation above max(2 × the median, median + 6 robust σ): satellites, aircraft,
    meteors; stars trailed by the exposure all share the median) and 'hot_pixel' (a
    single-pixel event: the extraction's ``sharp`` flag where its sharpness test ran,
    ``meta["sharp"]``, :func:`zenith_astrometry.extraction.sharp_events`; for other source
    lists FWHM below half the median FWHM at SNR > 10: narrower than the optics allow);
    '' otherwise. Columns a source list lacks are not used."""
    n = len(det)
    out = np.full(n, "", dtype=object)
    tested = "flags" in det.colnames and isinstance(det.meta.get("sharp"), dict)
    if tested:
        from zenith_astrometry.extraction import FLAGS

        out[(np.asarray(det["flags"], int) & FLAGS["sharp"]) != 0] = "hot_pixel"
    if n < 5:
        return out
    star = out == ""  # the frame's own stars set the medians
    if "elongation" in det.colnames:
        el = np.asarray(det["elongation"], float)
        ok = np.isfinite(el)
        if (ok & star).sum() >= 5:
            med = float(np.median(el[ok & star]))
            mad = 1.4826 * float(np.median(np.abs(el[ok & star] - med)))
            out[star & ok & (el > max(2.0 * med, med + 6.0 * mad))] = "trail"
    if not tested and "fwhm" in det.colnames and "snr" in det.colnames:
        fw = np.asarray(det["fwhm"], float)
        snr = np.asarray(det["snr"], float)
        ok = np.isfinite(fw) & np.isfinite(snr) & (snr > 10)
        if ok.sum() >= 5:
            med = float(np.median(fw[ok]))
            out[(out == "") & ok & (fw < 0.5 * med)] = "hot_pixel"
    return out


def unresolved_doubles(det, di, ri, rxy, mag, mapping, sigma=None, scatter=0.0):
    """Matched detections that are unresolved catalogue doubles: a catalogue neighbour
    within 1.5 FWHM (the frame's median, at least 1.5 px) that pulls the centroid by more
    than max(its σ, ``scatter``: the frame's robust residual σ, px) — a pull below the
    frame's own scatter is harmless. The pull is that of a centroid weighted by a Gaussian
    window of the PSF's
    σ_w = FWHM/2.355: d·f₂w/(f₁ + f₂w), w = exp(−d²/2σ_w²), f from the catalogue
    magnitudes. Such a detection is the blend of both stars: flagged, kept out of the
    fits."""
    out = np.zeros(len(di), dtype=bool)
    if len(di) == 0 or mapping is None:
        return out
    fw = np.asarray(det["fwhm"], float) if "fwhm" in det.colnames else np.array([np.nan])
    fwhm = float(np.nanmedian(fw)) if np.isfinite(fw).any() else 3.0
    scale = _model_scale(mapping)
    fwhm = max(fwhm, 1.5)
    sw2 = (fwhm / 2.355) ** 2
    r = 1.5 * fwhm * scale
    sig = np.full(len(det), SIGMA_FLOOR_PX) if sigma is None else np.maximum(
        np.asarray(sigma, float), SIGMA_FLOOR_PX)
    sig = np.maximum(sig, float(scatter) if np.isfinite(scatter) else 0.0)
    tree = cKDTree(rxy)
    for k, (i, j) in enumerate(zip(di, ri)):
        for jj in tree.query_ball_point(rxy[j], r):
            if jj == j:
                continue
            d_px = float(np.hypot(*(rxy[jj] - rxy[j]))) / scale
            f2 = 10.0 ** (-0.4 * (mag[jj] - mag[j])) * math.exp(-0.5 * d_px**2 / sw2)
            if d_px * f2 / (1.0 + f2) > sig[i]:
                out[k] = True
                break
    return out


#: solar-system bodies looked for on a frame (astropy ``get_body`` names)
BODIES = ("mercury", "venus", "mars", "jupiter", "saturn", "uranus", "neptune", "moon")


def planet_detections(det, wcs, time, site=None, shape=None, radius_px=None):
    """Detections at the predicted place of a planet or the Moon (astropy ``get_body``,
    topocentric where the site is known; the Moon only then, its parallax reaching 1°),
    within max(3 × the frame's median FWHM, 5 px) — or ``radius_px``."""
    import warnings

    from astropy.coordinates import ICRS, UnitSphericalRepresentation, get_body

    n = len(det)
    out = np.zeros(n, dtype=bool)
    if time is None or n == 0:
        return out
    h, w = shape if shape is not None else (wcs.pixel_shape[1], wcs.pixel_shape[0])
    fw = np.asarray(det["fwhm"], float) if "fwhm" in det.colnames else np.array([np.nan])
    fwhm = float(np.nanmedian(fw)) if np.isfinite(fw).any() else 3.0
    rad = radius_px if radius_px is not None else max(3.0 * fwhm, 5.0)
    x = np.asarray(det["x"], float)
    y = np.asarray(det["y"], float)
    near = _bodies_near(time, wcs, h, w)
    for body in BODIES:
        if (body == "moon" and site is None) or body not in near:
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            c = get_body(body, time, location=site)
            # the body's direction as seen from the station, in ICRS axes (a direction:
            # transformed with its distance it would be the barycentric direction)
            c = c.frame.realize_frame(c.frame.data.represent_as(
                UnitSphericalRepresentation)).transform_to(ICRS())
            with np.errstate(invalid="ignore"):
                px, py = wcs.all_world2pix(c.ra.deg, c.dec.deg, 0, quiet=True)
        px, py = float(px), float(py)
        if not (np.isfinite(px) and -rad <= px <= w - 1 + rad and -rad <= py <= h - 1 + rad):
            continue
        out |= np.hypot(x - px, y - py) <= rad
    return out


#: margins (deg) of the pre-selection of :func:`_bodies_near` beyond the field's radius:
#: the planets' approximate geocentric places (ERFA ``plan94``: arcminutes at worst;
#: aberration, light time and parallax below 0.01°), the Moon's (``moon98``) and its
#: topocentric parallax (≤ 1.0°)
BODY_MARGIN_DEG = {"planet": 0.5, "moon": 2.0}


def _bodies_near(time, wcs, h, w):
    """The names of :data:`BODIES` that may lie on a frame (within its radius plus
    :data:`BODY_MARGIN_DEG`): a cheap pre-selection by approximate geocentric places
    (ERFA ``plan94``, ``epv00``, ``moon98``; ICRS axes), so that astropy's exact
    ``get_body`` runs only for them. All bodies where the field or the time is out of
    the approximations' reach."""
    import erfa

    try:
        cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
        px = np.array([cx, -0.5, w - 0.5, -0.5, w - 0.5])
        py = np.array([cy, -0.5, -0.5, h - 0.5, h - 0.5])
        with np.errstate(invalid="ignore"):
            ra, dec = wcs.all_pix2world(px, py, 0)
        v = _unit(np.asarray(ra, float), np.asarray(dec, float))
        if not np.all(np.isfinite(v)):
            return set(BODIES)
        radius = float(np.degrees(np.arccos(np.clip(v[1:] @ v[0], -1.0, 1.0))).max())
        tdb = time.tdb
        if not 1000 < time.utc.jyear < 3000:
            return set(BODIES)
        earth_h = np.asarray(erfa.epv00(tdb.jd1, tdb.jd2)[0]["p"], float)  # heliocentric
    except Exception:  # an unusual WCS or time: no pre-selection
        return set(BODIES)
    out = set()
    for k, body in enumerate(("mercury", "venus", None, "mars", "jupiter", "saturn",
                              "uranus", "neptune"), start=1):
        if body is None:
            continue
        pv = erfa.plan94(tdb.jd1, tdb.jd2, k)
        g = np.asarray(pv["p"], float) - earth_h
        if _angle_deg(g, v[0]) <= radius + BODY_MARGIN_DEG["planet"]:
            out.add(body)
    moon = np.asarray(erfa.moon98(tdb.jd1, tdb.jd2)["p"], float)
    if _angle_deg(moon, v[0]) <= radius + BODY_MARGIN_DEG["moon"]:
        out.add("moon")
    return out


def _unit(ra_deg, dec_deg):
    ra, dec = np.radians(ra_deg), np.radians(dec_deg)
    return np.stack([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)],
                    axis=-1)


def _angle_deg(a, u):
    a = np.asarray(a, float)
    return float(np.degrees(np.arccos(np.clip(a @ u / np.linalg.norm(a), -1.0, 1.0))))


def _catalog_cone(ra, dec, radius, mag_limit, store):
    from zenith_astrometry import catalog

    return catalog.cone(ra, dec, radius, mag_limit=mag_limit, store=store)


def identify_frame(detections, shape, *, radec=None, scale_arcsec=None, wcs_hint=None,
                   site=None, time=None, camera=None, rotation_deg=0.0, catalog=None,
                   store=None, mag_limit=None, epoch=None, sip_order=None,
                   scale_tolerance=0.03, n_det=30, search_radius_deg=None,
                   scale_range=None, predict=True, reextract=None,
                   apparent=None) -> Identification:
    """Identify the detections of one frame against the catalogue.

    Exactly one start: ``radec`` (ICRS deg) with ``scale_arcsec``; or ``wcs_hint`` (an
    astropy WCS); or ``site`` + ``time`` + ``camera`` (a nominal
    :class:`~zenith_astrometry.camera.CameraModel`; ``rotation_deg`` the frame's turntable
    angle).

    Parameters
    ----------
    detections : Table with ``x``, ``y`` (0-based px), ``flux`` and ideally ``sigma_x``,
        ``sigma_y``; brightest first is not required.
    shape : (height, width) of the frame.
    catalog : catalogue-star Table to use instead of a cone query of the store.
    epoch : Julian year the catalogue positions are propagated to for starts (a) and (b)
        (default: ``time`` if given, else the catalogue epoch).
    sip_order : TAN-SIP order of the final fit (default: chosen by held-out residuals,
        :func:`choose_sip_order`).
    scale_tolerance : relative uncertainty of the plate scale (default 3 %); or
        ``scale_range`` = (lo, hi) factors on ``scale_arcsec`` (e.g. (0.9, 1.1)).
    search_radius_deg : for the ``radec`` start, how far (deg) the true centre may be from
        the hint (default a quarter of the field width); beyond half the field diagonal
        the search is tiled (gnomonic projections about a grid of centres, every tile's
        candidates counted as trials).
    predict : with the site start, identify by prediction first
        (:func:`zenith_astrometry.predict.match_predicted`); False: pattern matching only.
    reextract : ``reextract(threshold) -> Table``, the frame's extraction at another
        detection threshold (σ of the matched-filtered frame), for the extraction-depth
        retry: a frame refused at the depth of ``detections`` (``meta["threshold"]``) is
        re-extracted once at :func:`retry_threshold` and decided again on the first
        detections plus the new, fainter ones, its threshold raised by ln 2
        (:func:`attempt_penalty`); ``decision["depth_attempt"]`` says which depth
        decided. None (source lists): one depth.
    apparent : with the site start and ``catalog``, the unrefracted ITRS apparent places
        of ``catalog`` at ``site``, ``time`` already computed (the Table of
        :func:`zenith_astrometry.apparent.apparent_places`, row for row; the chain computes
        a frame's places once, :class:`zenith_astrometry.apparent.FieldPlaces`).

    Returns
    -------
    Identification
    """
    kw = dict(radec=radec, scale_arcsec=scale_arcsec, wcs_hint=wcs_hint, site=site,
              time=time, camera=camera, rotation_deg=rotation_deg, catalog=catalog,
              store=store, mag_limit=mag_limit, epoch=epoch, sip_order=sip_order,
              scale_tolerance=scale_tolerance, n_det=n_det,
              search_radius_deg=search_radius_deg, scale_range=scale_range,
              predict=predict, apparent=apparent)
    nu1 = detections.meta.get("threshold") if reextract is not None else None
    try:
        return _identify_once(detections, shape, attempt=1,
                              extraction_threshold=nu1, **kw)
    except SolveError as exc:
        if reextract is None:
            raise
        nu2 = retry_threshold(detections.meta, shape, len(detections))
        if nu2 is None:
            raise
        first = exc
    deeper = reextract(nu2)
    merged, n_new = merge_depths(detections, deeper)
    log.info("refused at %.2f sigma (%s); re-extracted at %.2f sigma: %d new detection(s)",
             float(nu1), first, nu2, n_new)
    if n_new == 0:
        raise first
    try:
        res = _identify_once(merged, shape, attempt=2, extraction_threshold=nu2, **kw)
    except SolveError as exc:
        err = SolveError(f"{first}; re-extracted at {nu2:.2f} sigma ({n_new} more "
                         f"detection(s)): {exc}")
        err.decision = getattr(exc, "decision", None)
        raise err from None
    res.notes.insert(0, f"refused at {float(nu1):.2f} sigma ({first}); identified at "
                        f"{nu2:.2f} sigma with {n_new} more detection(s), the threshold "
                        "raised by ln 2 for the second depth")
    return res


#: the shallowest depth (σ) the retry goes to: above it the excursion set of a Gaussian
#: noise field is isolated peaks, so the Euler-characteristic count of
#: :func:`expected_noise_peaks` is the number of noise detections
RETRY_FLOOR_SIGMA = 3.0


def expected_noise_peaks(threshold, shape, fwhm_filter, n_masked=0):
    """Expected number of pure-noise detections above ``threshold`` σ in a frame whose
    noise is white and Gaussian, after the matched filter (a Gaussian of FWHM
    ``fwhm_filter`` px, σ_k = FWHM/2.3548): the expected Euler characteristic of the
    excursion set of a unit-variance 2-D Gaussian field, A·λ₂·u·e^(−u²/2)/(2π)^(3/2),
    with A the unmasked area (px²) and λ₂ = 1/(2σ_k²) the variance of the filtered field's
    gradient (its covariance is exp(−r²/4σ_k²)). An upper bound of what the extraction
    finds: it counts every excursion, also those smaller than the extraction's minimum
    area (most of them just above the threshold: on white noise the extraction finds
    about a fifth to a quarter of it at 3–3.5σ, ``tests/test_identify_depth.py``), and
    correlated pixel noise lengthens the correlation and makes fewer peaks.
    """
    h, w = shape
    area = max(float(h) * float(w) - float(n_masked), 0.0)
    sk = max(float(fwhm_filter), 1.0) / (2.0 * math.sqrt(2.0 * math.log(2.0)))
    lam2 = 1.0 / (2.0 * sk * sk)
    u = float(threshold)
    return area * lam2 * u * math.exp(-0.5 * u * u) / (2.0 * math.pi) ** 1.5


def retry_threshold(meta, shape, n_first):
    """The depth (σ of the matched-filtered frame) of the retry of a refused frame, or None.

    The deepest threshold at which the frame's own noise cannot be expected to add more
    detections than the first depth found (``n_first``, at least 1; the upper bound
    :func:`expected_noise_peaks` for the frame's area and filter width
    ``meta["fwhm_filter"]``): the fainter stars enter the list while noise peaks stay at
    most about half of it.
    None when that is not deeper than the first depth ``meta["threshold"]`` (the first
    depth already reached the noise), or the extraction's meta lacks the threshold or the
    filter width (a source list). Never below :data:`RETRY_FLOOR_SIGMA`.
    """
    nu1, fwhm = meta.get("threshold"), meta.get("fwhm_filter")
    if nu1 is None or fwhm is None or not np.isfinite(float(nu1)) or not float(fwhm) > 0:
        return None
    nu1 = float(nu1)
    target = max(int(n_first), 1)

    def excess(u):
        return expected_noise_peaks(u, shape, fwhm) - target

    if nu1 <= RETRY_FLOOR_SIGMA or excess(nu1) >= 0:
        return None
    if excess(RETRY_FLOOR_SIGMA) <= 0:
        return RETRY_FLOOR_SIGMA
    lo, hi = RETRY_FLOOR_SIGMA, nu1  # the count falls with u above 1: one root between
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        if excess(mid) > 0:
            lo = mid
        else:
            hi = mid
    return round(hi, 3)


def merge_depths(first, deeper):
    """The detections of a deeper extraction merged into those of the first: the first
    depth's measurements kept as they were (the frame's PSF estimate of a deeper list is
    pulled by its noise peaks), the deeper list adding only the objects farther than the
    first list's median FWHM (at least 2 px) from every first detection, their fluxes put on
    the first list's scale by the median flux ratio of the objects both found (1 where
    fewer than 3). A column ``depth`` says which depth a row comes from (1, 2): the
    hypotheses of the retry are made from depth 1 only. Returns (merged Table, number of
    objects added).
    """
    from astropy.table import vstack

    if len(deeper) == 0:
        return first, 0
    if len(first) == 0:
        return deeper, len(deeper)
    fw = np.asarray(first["fwhm"], float) if "fwhm" in first.colnames else np.array([])
    fw = fw[np.isfinite(fw)]
    r = max(float(np.median(fw)) if len(fw) else 2.0, 2.0)
    tree = cKDTree(np.column_stack([np.asarray(first["x"], float),
                                    np.asarray(first["y"], float)]))
    d, j = tree.query(np.column_stack([np.asarray(deeper["x"], float),
                                       np.asarray(deeper["y"], float)]))
    same = d <= r
    new = deeper[~same]
    if len(new) == 0:
        return first, 0
    f1 = np.asarray(first["flux"], float)[j[same]]
    f2 = np.asarray(deeper["flux"], float)[same]
    ok = np.isfinite(f1) & np.isfinite(f2) & (f1 > 0) & (f2 > 0)
    ratio = float(np.median(f1[ok] / f2[ok])) if ok.sum() >= 3 else 1.0
    new = new.copy()
    new["flux"] = np.asarray(new["flux"], float) * ratio
    for c in first.colnames:  # columns the caller added to the first list (source_index)
        if c == "source_index":  # rows of the merged list: numbered on from the first's
            new[c] = int(np.max(first[c])) + 1 + np.arange(len(new))
        elif c in new.colnames:
            continue
        elif first[c].dtype.kind in "iub":
            new[c] = np.zeros(len(new), dtype=first[c].dtype)
        else:
            new[c] = np.full(len(new), np.nan)
    cols = [c for c in first.colnames if c in new.colnames]
    first = first.copy(copy_data=False)
    first["depth"] = np.ones(len(first), dtype=np.int16)
    new["depth"] = np.full(len(new), 2, dtype=np.int16)
    cols.append("depth")
    import warnings

    from astropy.utils.metadata import MergeConflictWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MergeConflictWarning)
        merged = vstack([first[cols], new[cols]], metadata_conflicts="silent")
    merged.meta = dict(first.meta)
    merged.meta["threshold"] = deeper.meta.get("threshold")
    merged.meta["depths"] = [first.meta.get("threshold"), deeper.meta.get("threshold")]
    return merged, len(new)


def significance_rank(det) -> np.ndarray:
    """Each detection's rank of significance (0 the most significant), the order in which
    the hypothesis sets (:func:`hypothesis_stages`) and the odds see the detections.

    Two measures of a detection's significance, each failing in its own way: the flux
    (the aperture sum: the most precise, but it carries the aperture area times any bias
    of the background under it — on a sky clipped at 0, an 8-bit star tracker's, the median
    background is below the mean and every aperture, empty or not, collects the same
    pedestal, so faint stars and noise clumps come out with equal fluxes ordered by the
    noise) and the peak (the brightest background-subtracted pixel: one pixel's bias only,
    but it ranks stars by their PSF's sharpness, and saturated stars tie; those are ordered
    by flux). A detection ranks by the better of its two ranks (ties by flux): the brightest
    n by this rank hold about the n/2 brightest by either measure, so the sets are right
    whenever either measure is. Without a ``peak`` column (source lists from other tools)
    the flux order. Measured on the real frames and their degradations (docs/frames.md,
    "The order of significance")."""
    n = len(det)
    flux = np.nan_to_num(np.asarray(det["flux"], float), nan=-np.inf)

    def ranks(order):
        r = np.empty(n, int)
        r[order] = np.arange(n)
        return r

    by_flux = ranks(np.argsort(-flux, kind="stable"))
    if "peak" not in det.colnames:
        return by_flux
    peak = np.nan_to_num(np.asarray(det["peak"], float), nan=-np.inf)
    by_peak = ranks(np.lexsort((-flux, -peak)))
    return ranks(np.lexsort((-flux, np.minimum(by_flux, by_peak))))


def _identify_once(detections, shape, *, radec=None, scale_arcsec=None, wcs_hint=None,
                   site=None, time=None, camera=None, rotation_deg=0.0, catalog=None,
                   store=None, mag_limit=None, epoch=None, sip_order=None,
                   scale_tolerance=0.03, n_det=30, search_radius_deg=None,
                   scale_range=None, predict=True, attempt=1,
                   extraction_threshold=None, apparent=None) -> Identification:
    """One identification of one extraction depth (:func:`identify_frame`)."""
    from astropy.wcs import WCS  # noqa: F401  (type of wcs_hint)

    h, w = shape
    det = detections.copy()
    if len(det) == 0:
        raise SolveError("no stars were detected in the frame")
    # the order of significance (significance_rank) within each extraction depth, the
    # first depth's detections before the deeper ones (a deeper extraction's objects were
    # not significant at the first depth, whatever flux their wider isophotes collect; on
    # a heavy-tailed noise they are mostly noise peaks)
    sig_key = significance_rank(det)
    if "depth" in det.colnames:
        order = np.lexsort((sig_key, np.asarray(det["depth"], int)))
    else:
        order = np.argsort(sig_key, kind="stable")
    det = det[order]
    dxy = np.column_stack([np.asarray(det["x"], float), np.asarray(det["y"], float)])
    notes = []
    if epoch is None and time is not None:
        epoch = float(time.jyear)
    # --- the reference plane ----------------------------------------------------------
    if scale_range is None:
        scale_range = (1.0 / (1.0 + scale_tolerance), 1.0 + scale_tolerance)
    scale_range = (float(scale_range[0]), float(scale_range[1]))
    tiles = None
    if radec is not None:
        start = "radec"
        if scale_arcsec is None or not scale_arcsec > 0:
            raise InputError("--radec needs an approximate plate scale (--scale ARCSEC_PER_PX)")
        ra0, dec0 = float(radec[0]), float(radec[1])
        diag = math.hypot(w, h)
        half_diag = 0.5 * diag * scale_arcsec * scale_range[1] / 3600.0
        F = 1.0 / math.radians(scale_arcsec / 3600.0)
        r_search = (0.25 * max(w, h) * scale_arcsec / 3600.0 if search_radius_deg is None
                    else float(search_radius_deg))
        if r_search <= half_diag:
            centres = [(ra0, dec0)]
            tile_r = r_search
        else:
            # search tiles: a square grid (spacing half the field diagonal) of gnomonic
            # projection centres covering the search disc, each searched ±spacing/√2
            sp = half_diag
            tile_r = sp / math.sqrt(2.0) * 1.05
            n = math.ceil(r_search / sp)
            centres = []
            for i in range(-n, n + 1):
                for j in range(-n, n + 1):
                    if math.hypot(i, j) * sp <= r_search + tile_r:
                        centres.append(tuple(float(v) for v in inverse_gnomonic(
                            math.radians(i * sp), math.radians(j * sp), ra0, dec0)))
            notes.append(f"search radius {r_search:.2f}°: {len(centres)} search tiles")
        cat = catalog if catalog is not None else _catalog_cone(
            ra0, dec0, r_search + half_diag * 1.05 + 0.05, mag_limit, store)
        ra, dec = propagate(cat, epoch)
        tiles = []
        for tra, tdec in centres:
            xi, eta = gnomonic(ra, dec, tra, tdec)
            rho = np.degrees(np.hypot(xi, eta))
            rows = np.flatnonzero(np.isfinite(rho) & (rho <= tile_r + half_diag * 1.05 + 0.05))
            tiles.append((np.column_stack([xi[rows] * F, eta[rows] * F]), rows))
        max_offset = tile_r * 3600.0 / scale_arcsec + 0.05 * diag
    elif wcs_hint is not None:
        start = "wcs"
        cra, cdec = (float(v) for v in wcs_hint.all_pix2world((w - 1) / 2, (h - 1) / 2, 0))
        sc = math.sqrt(abs(np.linalg.det(wcs_hint.pixel_scale_matrix)))
        radius = 0.5 * math.hypot(w, h) * sc * 1.35
        cat = catalog if catalog is not None else _catalog_cone(cra, cdec, radius, mag_limit,
                                                                store)
        ra, dec = propagate(cat, epoch)
        with np.errstate(invalid="ignore"):
            px, py = wcs_hint.all_world2pix(ra, dec, 0, quiet=True) if hasattr(
                wcs_hint, "sip") and wcs_hint.sip is not None else wcs_hint.wcs_world2pix(
                ra, dec, 0)
        rxy = np.column_stack([px - (w - 1) / 2, py - (h - 1) / 2])
        max_offset = 0.3 * math.hypot(w, h)
    elif site is not None and time is not None and camera is not None:
        start = "site"
        from zenith_astrometry.apparent import apparent_places, zenith_icrs
        from zenith_astrometry.camera import FrameState

        zra, zdec = zenith_icrs(site, time)
        radius = 0.5 * math.hypot(w, h) * camera.scale_arcsec / 3600.0 * 1.3 + 0.1
        cat = catalog if catalog is not None else _catalog_cone(zra, zdec, radius, mag_limit,
                                                                store)
        app = apparent if apparent is not None and catalog is not None else \
            apparent_places(cat, site, time)
        px, py = camera.project(np.asarray(app["lon"]), np.asarray(app["lat"]),
                                FrameState(rotation_deg=rotation_deg))
        rxy = np.column_stack([px - (w - 1) / 2, py - (h - 1) / 2])
        ra, dec = np.asarray(app["ra"], float), np.asarray(app["dec"], float)
        max_offset = 0.3 * math.hypot(w, h)
    else:
        raise InputError("identification needs a start: --radec with --scale, a WCS hint, "
                         "or site + time + focal length and pixel size")
    if tiles is None:
        tiles = [(rxy, np.arange(len(rxy)))]
    ra_all, dec_all = np.asarray(ra, float), np.asarray(dec, float)
    mag_all = np.asarray(cat["mag"], float) if "mag" in cat.colnames else np.zeros(len(cat))
    ids_all = np.asarray(cat["id"]).astype(str)
    planes, plane_rows = [], []
    for txy, rows in tiles:
        good = np.all(np.isfinite(txy), axis=1)
        o = np.flatnonzero(good)[np.argsort(mag_all[rows][good], kind="stable")]
        planes.append(txy[o])
        plane_rows.append(rows[o])
    if max(len(p) for p in planes) < 3:
        raise SolveError(f"only {max(len(p) for p in planes)} catalogue stars near the field "
                         "centre; check the start position or the catalogue store")
    # n_ref: the reference stars that fall in a disc like the search region, in proportion
    # to the detections used
    field_area = w * h
    search_area = math.pi * (0.5 * math.hypot(w, h) + max_offset) ** 2
    # at a deeper extraction depth (identify_frame's retry) the hypotheses come from the
    # first depth's detections (column ``depth`` = 1), the fainter ones only verify
    first = (np.asarray(det["depth"], int) <= 1) if "depth" in det.colnames else \
        np.ones(len(det), dtype=bool)
    nd = min(n_det, int(first.sum()))
    n_ref = int(min(max(len(p) for p in planes),
                    max(3 * nd, 1.5 * nd * search_area / field_area), 150))
    dsig = None
    if "sigma_x" in det.colnames and "sigma_y" in det.colnames:
        sx = np.asarray(det["sigma_x"], float)
        sy = np.asarray(det["sigma_y"], float)
        dsig = np.sqrt(0.5 * (sx**2 + sy**2))  # per-axis σ
        if not np.isfinite(dsig).any():
            dsig = None  # a source list without uncertainties
        else:
            dsig = np.where(np.isfinite(dsig), dsig, np.nanmedian(dsig))
    # objects that are not catalogue stars, by their shape on the frame: never paired
    rejected = not_stars(det)
    use = np.flatnonzero(rejected == "")
    if len(use) < 3:
        raise SolveError(f"only {len(use)} star-like detection(s) "
                         f"({int((rejected != '').sum())} rejected as hot pixels or trails)")
    for what in ("trail", "hot_pixel"):
        k = int((rejected == what).sum())
        if k:
            notes.append(f"{k} detection(s) rejected as {what.replace('_', ' ')}s "
                         "(not paired)")
    res = None
    if start == "site" and predict:
        # the zenith-camera case: nearest neighbour to the predicted pixels, the same odds
        # and refinement (zenith_astrometry.predict); pattern matching only if it fails
        from zenith_astrometry.matching import Transform
        from zenith_astrometry.predict import match_predicted

        try:
            res = match_predicted(dxy[use], planes[0], shape,
                                  det_sigma=None if dsig is None else dsig[use],
                                  det_flux=np.asarray(det["flux"], float)[use],
                                  ref_mag=mag_all[plane_rows[0]],
                                  transform=Transform(1.0 + 0j,
                                                      -((w - 1) / 2 + 1j * (h - 1) / 2), 1),
                                  scale_range=scale_range, attempt=attempt)
        except SolveError as exc:
            notes.append(f"{exc}; pattern matching instead")
    if res is None:
        try:
            res = match_reference(dxy[use], planes if len(planes) > 1 else planes[0], shape,
                                  scale_range=scale_range, max_offset=max_offset,
                                  n_det=n_det, n_ref=n_ref,
                                  det_sigma=None if dsig is None else dsig[use],
                                  det_flux=np.asarray(det["flux"], float)[use],
                                  ref_mag=[mag_all[r] for r in plane_rows]
                                  if len(planes) > 1 else mag_all[plane_rows[0]],
                                  attempt=attempt,
                                  hyp_rows=None if first[use].all()
                                  else np.flatnonzero(first[use]))
        except SolveError as exc:
            if isinstance(getattr(exc, "decision", None), dict):
                exc.decision["extraction_threshold"] = (
                    None if extraction_threshold is None else float(extraction_threshold))
            raise
    ordr = plane_rows[res.plane]
    rxy = planes[res.plane]
    ra, dec, mag, ids = ra_all[ordr], dec_all[ordr], mag_all[ordr], ids_all[ordr]
    di, ri = use[res.det_index], res.ref_index
    res.ambiguous = use[res.ambiguous]
    if "flags" in det.colnames:
        from zenith_astrometry.extraction import FLAGS

        # a detection whose centroid failed (isophotal position kept) has no stated σ
        # worth the name: it is not paired, so no fit downstream uses it
        badc = (np.asarray(det["flags"], int)[di] & FLAGS["centroid"]) != 0
        if badc.any() and (~badc).sum() >= 6:
            notes.append(f"{int(badc.sum())} identified detection(s) with a failed centroid "
                         "left unmatched")
            rejected[di[badc]] = "centroid"
            di, ri = di[~badc], ri[~badc]
    # unresolved doubles: a catalogue neighbour bright enough to pull the centroid
    dbl = unresolved_doubles(det, di, ri, rxy, mag, res.mapping,
                             sigma=_det_sigma(dsig, len(dxy)),
                             scatter=res.rms / max(_model_scale(res.mapping), 1e-12))
    if dbl.any() and (~dbl).sum() >= 6:
        notes.append(f"{int(dbl.sum())} identified detection(s) are unresolved doubles: "
                     "flagged, not paired (kept out of the fits)")
        rejected[di[dbl]] = "double"
        di, ri = di[~dbl], ri[~dbl]
    sig_all = _det_sigma(dsig, len(dxy))
    # photometric plausibility: mag ≈ zp − 2.5 log10(flux); a match more than
    # max(2 mag, 4 robust σ) off the frame's relation (bandpass and colour scatter are
    # ≈ 0.5 mag) is a chance coincidence
    flux = np.asarray(det["flux"], float)[di]
    with np.errstate(divide="ignore", invalid="ignore"):
        zp = mag[ri] + 2.5 * np.log10(flux)
    okz = np.isfinite(zp)
    if okz.sum() >= 6:
        dz = zp - np.median(zp[okz])
        spread = 1.4826 * np.median(np.abs(dz[okz]))
        off = ~okz | (np.abs(dz) > max(2.0, 4.0 * spread))
        if off.any() and (~off).sum() >= 6:
            notes.append(f"{int(off.sum())} match(es) rejected as photometrically implausible")
            di, ri = di[~off], ri[~off]
    wcs, resid, sip_order, _excess, n_rej = fit_sky(dxy[di, 0], dxy[di, 1], ra[ri], dec[ri],
                                                    shape, sig_all[di], order=sip_order)
    if n_rej:
        keep = np.isfinite(resid[:, 0])
        notes.append(f"{n_rej} match(es) rejected by the TAN-SIP fit (beyond 5σ)")
        di, ri, resid = di[keep], ri[keep], resid[keep]
    if time is not None:
        near = planet_detections(det, wcs, time, site=site, shape=shape)
        if near.any():
            for i in np.flatnonzero(near):
                rejected[i] = "planet"
            inpair = near[di]
            notes.append(f"{int(near.sum())} detection(s) at the place of a planet or the "
                         "Moon: not paired")
            if inpair.any() and (~inpair).sum() >= 6:
                di, ri = di[~inpair], ri[~inpair]
                wcs, resid, sip_order, _excess, _n = fit_sky(
                    dxy[di, 0], dxy[di, 1], ra[ri], dec[ri], shape, sig_all[di],
                    order=sip_order)
                keep = np.isfinite(resid[:, 0])
                di, ri, resid = di[keep], ri[keep], resid[keep]
    rms_px = float(np.sqrt(np.mean(np.sum(resid**2, axis=1))))
    # chance coincidences expected among the matches. Detections without a catalogue
    # counterpart (N0: spurious or fainter than the catalogue) land within the tolerance of
    # some catalogue star with probability p = density·π·tol²: N0(1 − p) of them are seen
    # unmatched, N0·p are expected among the matches.
    with np.errstate(invalid="ignore"):
        px_all, py_all = wcs.all_world2pix(ra, dec, 0, quiet=True)
    on = (px_all > -0.5) & (px_all < w - 0.5) & (py_all > -0.5) & (py_all < h - 0.5)
    p_chance = min(float(on.sum() * math.pi * res.tolerance**2 / (w * h)), 0.5)
    n_not = len(dxy) - len(di)
    expected_false = n_not * p_chance / (1.0 - p_chance)
    out = det.copy()
    nrow = len(out)
    cid = np.full(nrow, None, dtype=object)
    out_ra = np.full(nrow, np.nan)
    out_dec = np.full(nrow, np.nan)
    out_mag = np.full(nrow, np.nan)
    rx = np.full(nrow, np.nan)
    ry = np.full(nrow, np.nan)
    crow = np.full(nrow, -1, dtype=np.int64)
    crow[di] = ordr[ri]
    cid[di] = ids[ri]
    out_ra[di], out_dec[di], out_mag[di] = ra[ri], dec[ri], mag[ri]
    rx[di], ry[di] = resid[:, 0], resid[:, 1]
    out["catalog_id"] = cid
    out["catalog_row"] = crow
    out["ra_deg"] = out_ra
    out["dec_deg"] = out_dec
    out["mag"] = out_mag
    out["resid_x"] = rx
    out["resid_y"] = ry
    amb = np.zeros(nrow, dtype=bool)
    amb[res.ambiguous] = True
    amb[di] = False
    out["ambiguous"] = amb
    #: why a detection was not paired although it might have been: '' (a star, or simply
    #: unmatched), 'planet', 'trail', 'hot_pixel', 'double' (unresolved catalogue double),
    #: 'centroid' (failed centroid)
    out["rejected_as"] = rejected.astype(str)
    n_amb = int(amb.sum())
    return Identification(stars=out, n_detected=nrow, n_matched=len(di),
                          n_unmatched=nrow - len(di) - n_amb, n_ambiguous=n_amb,
                          rms_px=rms_px, wcs=wcs, start=start, n_reference=len(rxy),
                          notes=notes + res.notes, catalog=cat,
                          tolerance_px=float(res.tolerance),
                          expected_false=expected_false, n_in_field=int(on.sum()),
                          decision={**res.decision, "extraction_threshold":
                                    None if extraction_threshold is None
                                    else float(extraction_threshold)},
                          sip_order=int(sip_order))


def plot_identification(ident, data, path, title=None, resid_scale=None):
    """The identification plot: :func:`zenith_astrometry.plots.plot_identification` (kept
    here as an alias for one release)."""
    from zenith_astrometry import plots

    return plots.plot_identification(ident, data, path, title=title, resid_scale=resid_scale)


