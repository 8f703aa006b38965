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
2. **Asterism hashing.** Triangles of the brightest detections and of the brightest
   reference stars are described by their side ratios (invariant to rotation, scale and
   reflection) and by their size (the plate scale is known to ±3 %). Every triangle pair
   that agrees gives a similarity transform (both parities are tried); the transforms vote
   in a (parity, rotation, scale, shift) histogram, so half the detections may be spurious
   and the pointing may be off by a quarter of the field.
3. **Verification.** The best-voted transforms are checked by counting the bright
   detections that land on a reference star; the winner must beat the count expected by
   chance (from the densities) by a wide margin, else :class:`SolveError`.
4. **Refinement.** Nearest-neighbour matching (one-to-one; a detection with two candidates
   inside the tolerance is *ambiguous* and left unmatched), a polynomial fit of the
   detections onto the reference plane, and a tolerance that shrinks to 5× the robust
   residual scatter (not below 1 px), iterated until the matched set is stable.
5. **Sky solution.** A weighted TAN-SIP fit (:func:`fit_tan_sip`) of the matched stars'
   ICRS positions gives a FITS WCS and the per-star residuals.
"""

from __future__ import annotations

import functools
import itertools
import logging
import math
from dataclasses import dataclass, field

import numpy as np
from astropy.table import Table
from scipy.spatial import cKDTree

from zenith_astrometry.exceptions import InputError, SolveError

log = logging.getLogger(__name__)

__all__ = [
    "Identification",
    "fit_tan_sip",
    "gnomonic",
    "identify_frame",
    "match_reference",
    "plot_identification",
    "propagate",
]


# --- small geometry helpers ------------------------------------------------------------

def gnomonic(ra_deg, dec_deg, ra0_deg, dec0_deg):
    """Standard coordinates (ξ, η) in radians (east, north) about (ra0, dec0)."""
    ra, dec = np.radians(ra_deg), np.radians(dec_deg)
    a0, d0 = math.radians(ra0_deg), math.radians(dec0_deg)
    cosc = math.sin(d0) * np.sin(dec) + math.cos(d0) * np.cos(dec) * np.cos(ra - a0)
    with np.errstate(divide="ignore", invalid="ignore"):
        xi = np.cos(dec) * np.sin(ra - a0) / cosc
        eta = (math.cos(d0) * np.sin(dec) - math.sin(d0) * np.cos(dec) * np.cos(ra - a0)) / cosc
    bad = cosc <= 0
    return np.where(bad, np.nan, xi), np.where(bad, np.nan, eta)


def inverse_gnomonic(xi, eta, ra0_deg, dec0_deg):
    """(ra, dec) in degrees of standard coordinates (ξ, η) (radians) about (ra0, dec0)."""
    a0, d0 = math.radians(ra0_deg), math.radians(dec0_deg)
    xi, eta = np.asarray(xi, float), np.asarray(eta, float)
    rho = np.hypot(xi, eta)
    c = np.arctan(rho)
    with np.errstate(divide="ignore", invalid="ignore"):
        dec = np.arcsin(np.cos(c) * math.sin(d0) + np.where(
            rho > 0, eta * np.sin(c) * math.cos(d0) / rho, 0.0))
    ra = a0 + np.arctan2(xi * np.sin(c), rho * math.cos(d0) * np.cos(c)
                         - eta * math.sin(d0) * np.sin(c))
    return np.degrees(ra) % 360.0, np.degrees(dec)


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


# --- asterism hashing ------------------------------------------------------------------

@functools.lru_cache(maxsize=8)
def _combinations3(n):
    """All index triples i < j < k < n as an (C, 3) int32 array (cached, read-only)."""
    c = math.comb(n, 3)
    a = np.fromiter(itertools.chain.from_iterable(itertools.combinations(range(n), 3)),
                    dtype=np.int32, count=3 * c).reshape(c, 3)
    a.flags.writeable = False
    return a


def _inside_convex(poly, pts):
    """Points inside a convex polygon (vertices in order, either orientation)."""
    n = len(poly)
    area = sum(poly[i][0] * poly[(i + 1) % n][1] - poly[(i + 1) % n][0] * poly[i][1]
               for i in range(n))
    sgn = 1.0 if area > 0 else -1.0
    inside = np.ones(len(pts), dtype=bool)
    for k in range(n):
        a, b = poly[k], poly[(k + 1) % n]
        cr = (b[0] - a[0]) * (pts[:, 1] - a[1]) - (b[1] - a[1]) * (pts[:, 0] - a[0])
        inside &= cr * sgn >= 0
    return inside


def _triangles(xy, min_side, max_side):
    """Triangles of a point set: vertex indices ordered by the opposite side (short,
    middle, long), invariants (L_mid/L_long, L_short/L_long) and the long side."""
    n = len(xy)
    if n < 3:
        return np.empty((0, 3), int), np.empty((0, 2)), np.empty(0)
    tri = _combinations3(n)
    p = xy[tri]  # (T, 3, 2)
    # side opposite vertex k joins the other two
    opp = np.stack([np.linalg.norm(p[:, 1] - p[:, 2], axis=1),
                    np.linalg.norm(p[:, 0] - p[:, 2], axis=1),
                    np.linalg.norm(p[:, 0] - p[:, 1], axis=1)], axis=1)
    order = np.argsort(opp, axis=1)
    s = np.take_along_axis(opp, order, axis=1)
    keep = (s[:, 0] >= min_side) & (s[:, 2] <= max_side)
    tri = np.take_along_axis(tri, order, axis=1)[keep]
    s = s[keep]
    inv = np.stack([s[:, 1] / s[:, 2], s[:, 0] / s[:, 2]], axis=1)
    return tri, inv, s[:, 2]


def _similarity(P, Q):
    """Least-squares similarity Q ≈ a·P + b for batches of complex point triples.

    Returns a, b, rms residual (each shape (T,)).
    """
    pm = P.mean(axis=1, keepdims=True)
    qm = Q.mean(axis=1, keepdims=True)
    dp, dq = P - pm, Q - qm
    a = (dq * np.conj(dp)).sum(axis=1) / np.maximum((np.abs(dp) ** 2).sum(axis=1), 1e-300)
    b = qm[:, 0] - a * pm[:, 0]
    res = Q - (a[:, None] * P + b[:, None])
    return a, b, np.sqrt((np.abs(res) ** 2).mean(axis=1))


@dataclass
class Transform:
    """ref = a·z + b with z = x + i·y (parity +1) or z = x − i·y (parity −1)."""

    a: complex
    b: complex
    parity: int

    def apply(self, xy):
        z = xy[:, 0] + 1j * xy[:, 1] * self.parity
        w = self.a * z + self.b
        return np.stack([w.real, w.imag], axis=1)

    @property
    def scale(self):
        return abs(self.a)

    @property
    def rotation_deg(self):
        return math.degrees(np.angle(self.a))


def _fit_similarity(src, dst, parity, w=None):
    z = src[:, 0] + 1j * src[:, 1] * parity
    q = dst[:, 0] + 1j * dst[:, 1]
    w = np.ones(len(z)) if w is None else w
    zm = (w * z).sum() / w.sum()
    qm = (w * q).sum() / w.sum()
    a = (w * (q - qm) * np.conj(z - zm)).sum() / (w * np.abs(z - zm) ** 2).sum()
    return Transform(complex(a), complex(qm - a * zm), parity)


def _poly_terms(u, v, order):
    cols = [u**i * v**j for n in range(order + 1) for i in range(n, -1, -1)
            for j in [n - i]]
    return np.stack(cols, axis=1)


@dataclass
class PolyMap:
    """Polynomial map of (normalised) pixel coordinates onto the reference plane."""

    order: int
    cx: np.ndarray
    cy: np.ndarray
    x0: float
    y0: float
    s: float

    def apply(self, xy):
        A = _poly_terms((xy[:, 0] - self.x0) / self.s, (xy[:, 1] - self.y0) / self.s,
                        self.order)
        return np.stack([A @ self.cx, A @ self.cy], axis=1)


def _fit_poly(src, dst, order, w, x0, y0, s):
    A = _poly_terms((src[:, 0] - x0) / s, (src[:, 1] - y0) / s, order)
    sw = np.sqrt(w)[:, None]
    cx = np.linalg.lstsq(A * sw, dst[:, 0] * sw[:, 0], rcond=None)[0]
    cy = np.linalg.lstsq(A * sw, dst[:, 1] * sw[:, 0], rcond=None)[0]
    return PolyMap(order, cx, cy, x0, y0, s)


def _nn_match(pred, ref_tree, tol, ambiguity=1.5):
    """One-to-one nearest-neighbour matching of predicted detection positions.

    Returns (ref index per detection, −1 if none), ambiguous mask, distance.
    """
    n = len(pred)
    k = min(2, ref_tree.n)
    d, j = ref_tree.query(pred, k=k, distance_upper_bound=tol)
    if k == 1:
        d = np.stack([d, np.full(n, np.inf)], 1)
        j = np.stack([j, np.full(n, ref_tree.n)], 1)
    idx = np.where(np.isfinite(d[:, 0]), j[:, 0], -1)
    dist = d[:, 0]
    # a second reference star inside the tolerance and not clearly farther: ambiguous
    amb = np.isfinite(d[:, 1]) & (d[:, 1] < ambiguity * d[:, 0] + 0.5)
    amb &= idx >= 0
    idx = np.where(amb, -1, idx)
    # one-to-one: a reference star claimed twice goes to the closer detection
    claimed = idx >= 0
    if claimed.any():
        order = np.argsort(dist)
        seen = set()
        for i in order:
            if idx[i] < 0:
                continue
            if idx[i] in seen:
                idx[i] = -1
                amb[i] = True
            else:
                seen.add(int(idx[i]))
    return idx, amb, dist


@dataclass
class MatchResult:
    """Result of :func:`match_reference` (indices into the inputs)."""

    det_index: np.ndarray      # matched detection rows
    ref_index: np.ndarray      # their reference rows
    ambiguous: np.ndarray      # detection rows left ambiguous
    transform: Transform       # initial similarity
    mapping: PolyMap           # final polynomial map pixel → reference plane
    rms: float                 # robust residual scatter in the reference plane (px)
    tolerance: float           # final matching radius (px)
    votes: int
    n_verify: int
    expected_random: float
    notes: list = field(default_factory=list)


def match_reference(det_xy, ref_xy, shape, *, scale_tolerance=0.03, max_offset=None,
                    n_det=30, n_ref=None, det_weights=None, min_matches=5) -> MatchResult:
    """Match detections (pixels) to reference stars (nominal pixels), robustly.

    Parameters
    ----------
    det_xy : (N, 2) detections, brightest first (0-based px).
    ref_xy : (M, 2) reference stars in the reference plane (nominal px), brightest first.
    shape : (height, width) of the frame.
    scale_tolerance : relative uncertainty of the nominal plate scale (default 3 %).
    max_offset : largest shift (px) of the frame centre in the reference plane (default
        a third of the field diagonal).
    n_det, n_ref : numbers of bright stars used for the asterisms.

    Raises
    ------
    SolveError
        When no transform is supported clearly above chance.
    """
    det_xy = np.asarray(det_xy, float)
    ref_xy = np.asarray(ref_xy, float)
    h, w = shape
    diag = math.hypot(w, h)
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    if max_offset is None:
        max_offset = diag / 3.0
    if len(det_xy) < 3:
        raise SolveError(f"only {len(det_xy)} star(s) detected: at least 3 are needed to "
                         "identify a frame")
    if len(ref_xy) < 3:
        raise SolveError(f"only {len(ref_xy)} catalogue star(s) near the field: nothing "
                         "to identify against")
    # bright detections used for asterisms; centred coordinates
    nd = min(n_det, len(det_xy))
    D = det_xy[:nd] - [cx, cy]
    if n_ref is None:
        n_ref = 3 * nd
    nr = min(n_ref, len(ref_xy))
    R = ref_xy[:nr]
    lo, hi = 1.0 / (1.0 + scale_tolerance + 0.01), 1.0 + scale_tolerance + 0.01
    min_side = 0.04 * min(w, h)
    tri_d, inv_d, L_d = _triangles(D, min_side, diag)
    tri_r, inv_r, L_r = _triangles(R, min_side * lo, diag * hi)
    if len(tri_d) == 0 or len(tri_r) == 0:
        raise SolveError("no usable star triangles (too few stars spread over the frame)")
    tol_inv = 0.012
    tol_logl = math.log(hi)
    fd = np.column_stack([inv_d / tol_inv, np.log(L_d) / tol_logl])
    fr = np.column_stack([inv_r / tol_inv, np.log(L_r) / tol_logl])
    tree = cKDTree(fr)
    lists = tree.query_ball_point(fd, r=math.sqrt(2.0))
    counts = np.fromiter((len(x) for x in lists), int, len(lists))
    if counts.sum() == 0:
        raise SolveError("no star triangle of the frame matches the catalogue "
                         "(wrong field centre or plate scale?)")
    di = np.repeat(np.arange(len(lists)), counts)
    ri = np.fromiter(itertools.chain.from_iterable(lists), int, counts.sum())
    P0 = D[tri_d[di]]
    Q0 = R[tri_r[ri]]
    Q = Q0[..., 0] + 1j * Q0[..., 1]
    best = []
    for parity in (1, -1):
        P = P0[..., 0] + 1j * P0[..., 1] * parity
        a, b, res = _similarity(P, Q)
        sc = np.abs(a)
        ok = (sc > lo) & (sc < hi) & (res < 0.01 * L_d[di] + 1.5) & (np.abs(b) < max_offset)
        best.append((parity, a[ok], b[ok]))
    # vote: (parity, rotation 2°, log scale 0.5 %, shift 2 % of the diagonal)
    keys, trans = [], []
    for parity, a, b in best:
        if len(a) == 0:
            continue
        k = np.column_stack([
            np.full(len(a), parity),
            np.floor(np.degrees(np.angle(a)) / 2.0),
            np.floor(np.log(np.abs(a)) / 0.005),
            np.floor(b.real / (0.02 * diag)),
            np.floor(b.imag / (0.02 * diag))]).astype(np.int64)
        keys.append(k)
        trans.append(np.column_stack([np.full(len(a), parity), a.real, a.imag, b.real,
                                      b.imag]))
    if not keys:
        raise SolveError("no consistent transform between the frame's and the catalogue's "
                         "star triangles (wrong field centre, plate scale beyond ±3 %?)")
    keys = np.concatenate(keys)
    trans = np.concatenate(trans)
    _uniq, inverse, cnt = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    top = np.argsort(-cnt)[:8]

    n_ver = min(len(det_xy), max(nd, 60))
    V = det_xy[:n_ver] - [cx, cy]
    tol0 = max(0.005 * diag, 3.0)
    def bright_inside(T):
        """Reference rows of the 2·n_ver brightest stars on the frame's footprint."""
        corners = T.apply(np.array([[-cx, -cy], [cx, -cy], [cx, cy], [-cx, cy]]))
        inside = np.flatnonzero(_inside_convex(corners, ref_xy))
        return inside[: 2 * n_ver], corners

    best_result = None
    for t in top:
        sel = inverse == t
        tr = trans[sel]
        parity = int(tr[0, 0])
        a = complex(np.median(tr[:, 1]), np.median(tr[:, 2]))
        b = complex(np.median(tr[:, 3]), np.median(tr[:, 4]))
        T = Transform(a, b, parity)
        nm = 0
        for _ in range(4):
            rows, _c = bright_inside(T)
            if len(rows) < 3:
                break
            tree_b = cKDTree(ref_xy[rows])
            idx, _amb, _d = _nn_match(T.apply(V), tree_b, tol0)
            m = idx >= 0
            nm = int(m.sum())
            if nm < 3:
                break
            T = _fit_similarity(V[m], ref_xy[rows[idx[m]]], parity)
        if best_result is None or nm > best_result[0]:
            best_result = (nm, T, int(cnt[t]))
    nm, T, votes = best_result
    # chance level: bright detections × bright reference density × tolerance disc
    rows, _c = bright_inside(T)
    area = w * h * T.scale**2
    expected = n_ver * len(rows) * math.pi * tol0**2 / max(area, 1.0)
    need = max(min_matches, math.ceil(3.0 * expected + 3.0 * math.sqrt(expected) + 3))
    if nm < need:
        raise SolveError(f"no identification: the best transform matches {nm} of "
                         f"{n_ver} bright detections, {need} needed (chance level "
                         f"{expected:.1f})")
    bright_tree = cKDTree(ref_xy[rows])
    ref_tree = cKDTree(ref_xy)
    # --- refinement -------------------------------------------------------------------
    allD = det_xy
    if det_weights is None:
        det_weights = np.ones(len(allD))
    wts = np.nan_to_num(np.asarray(det_weights, float), nan=np.nanmedian(det_weights)
                        if np.isfinite(det_weights).any() else 1.0)
    mapping_T = T
    tol = tol0
    s = 0.5 * max(w, h)

    def apply_current(xy, poly):
        if poly is None:
            return mapping_T.apply(xy - [cx, cy])
        return poly.apply(xy)

    poly = None
    prev = None
    rms = float("nan")
    # bright reference stars while the tolerance is wide, then all of them
    stage_rows = [rows, np.arange(len(ref_xy))]
    stage = 0
    for _it in range(16):
        tree_s = bright_tree if stage == 0 else ref_tree
        rws = stage_rows[stage]
        pred = apply_current(allD, poly)
        idx, _amb, _dist = _nn_match(pred, tree_s, tol)
        m = idx >= 0
        idx = np.where(m, rws[np.maximum(idx, 0)], -1)
        nmatch = int(m.sum())
        if nmatch < 3:
            break
        order = 1 if nmatch < 12 else (2 if nmatch < 30 else 3)
        poly = _fit_poly(allD[m], ref_xy[idx[m]], order, wts[m], cx, cy, s)
        r = poly.apply(allD[m]) - ref_xy[idx[m]]
        rr = np.hypot(r[:, 0], r[:, 1])
        rms = float(1.4826 * np.median(rr) / 1.1774)  # per-axis σ from the 2-D median
        new_tol = float(np.clip(5.0 * max(rms, 0.1), 0.5, tol))
        key = tuple(np.flatnonzero(m)), tuple(idx[m])
        if key == prev and new_tol >= tol * 0.98:
            if stage == 1:
                break
            stage = 1
        prev = key
        tol = new_tol
    pred = apply_current(allD, poly)
    idx, amb, _dist = _nn_match(pred, ref_tree, tol)
    m = idx >= 0
    return MatchResult(det_index=np.flatnonzero(m), ref_index=idx[m],
                       ambiguous=np.flatnonzero(amb), transform=T, mapping=poly, rms=rms,
                       tolerance=tol, votes=votes, n_verify=n_ver, expected_random=expected)


# --- TAN-SIP fit -----------------------------------------------------------------------

def fit_tan_sip(x, y, ra, dec, shape, order=2, weights=None, crpix=None, n_iter=4):
    """Weighted TAN(-SIP) fit of pixel positions to ICRS directions.

    The standard coordinates (ξ, η) about a tangent point are fitted as polynomials of
    (u, v) = pixel − CRPIX (linear least squares, weights 1/σ²); the tangent point is moved
    to the sky position of CRPIX until the constant terms vanish. The linear part is the CD
    matrix, the higher terms become SIP ``A``/``B`` (``CD⁻¹`` × polynomial); inverse
    ``AP``/``BP`` are fitted on a grid.

    Parameters
    ----------
    x, y : 0-based pixel positions.
    ra, dec : ICRS degrees.
    shape : (height, width).
    order : SIP order (1 = pure TAN).
    crpix : 0-based reference pixel (default: the frame centre).

    Returns
    -------
    (astropy.wcs.WCS, residuals (N, 2) in px: observed − predicted)
    """
    from astropy.wcs import WCS, Sip

    x, y = np.asarray(x, float), np.asarray(y, float)
    ra, dec = np.asarray(ra, float), np.asarray(dec, float)
    h, w = shape
    if crpix is None:
        crpix = ((w - 1) / 2.0, (h - 1) / 2.0)
    wts = np.ones(len(x)) if weights is None else np.asarray(weights, float)
    nterm = (order + 1) * (order + 2) // 2
    if len(x) < max(3, nterm):
        raise SolveError(f"{len(x)} matched stars are too few for a TAN-SIP fit of order "
                         f"{order}")
    # tangent point: mean direction
    v = np.stack([np.cos(np.radians(dec)) * np.cos(np.radians(ra)),
                  np.cos(np.radians(dec)) * np.sin(np.radians(ra)),
                  np.sin(np.radians(dec))], 1).mean(0)
    ra0 = math.degrees(math.atan2(v[1], v[0])) % 360.0
    dec0 = math.degrees(math.atan2(v[2], math.hypot(v[0], v[1])))
    u_, v_ = x - crpix[0], y - crpix[1]
    A = _poly_terms(u_, v_, order)
    sw = np.sqrt(wts)[:, None]
    for _ in range(n_iter):
        xi, eta = gnomonic(ra, dec, ra0, dec0)
        cxi = np.linalg.lstsq(A * sw, np.degrees(xi) * sw[:, 0], rcond=None)[0]
        ceta = np.linalg.lstsq(A * sw, np.degrees(eta) * sw[:, 0], rcond=None)[0]
        ra0, dec0 = (float(v) for v in inverse_gnomonic(math.radians(cxi[0]),
                                                       math.radians(ceta[0]), ra0, dec0))
    cd = np.array([[cxi[1], cxi[2]], [ceta[1], ceta[2]]])
    wcs = WCS(naxis=2)
    wcs.wcs.ctype = ["RA---TAN-SIP", "DEC--TAN-SIP"] if order >= 2 else ["RA---TAN", "DEC--TAN"]
    wcs.wcs.crval = [ra0, dec0]
    wcs.wcs.crpix = [crpix[0] + 1.0, crpix[1] + 1.0]
    wcs.wcs.cd = cd
    wcs.pixel_shape = (w, h)
    if order >= 2:
        cdi = np.linalg.inv(cd)
        a = np.zeros((order + 1, order + 1))
        b = np.zeros((order + 1, order + 1))
        k = 0
        for n in range(order + 1):
            for i in range(n, -1, -1):
                j = n - i
                if n >= 2:
                    pa, pb = cdi @ np.array([cxi[k], ceta[k]])
                    a[i, j], b[i, j] = pa, pb
                k += 1
        # inverse polynomials on a grid over the frame
        gx, gy = np.meshgrid(np.linspace(0, w - 1, 25), np.linspace(0, h - 1, 25))
        gu, gv = gx.ravel() - crpix[0], gy.ravel() - crpix[1]
        fu = gu + sum(a[i, j] * gu**i * gv**j for i in range(order + 1)
                      for j in range(order + 1))
        fv = gv + sum(b[i, j] * gu**i * gv**j for i in range(order + 1)
                      for j in range(order + 1))
        inv_order = order + 1
        G = _poly_terms(fu, fv, inv_order)
        cap = np.linalg.lstsq(G, gu - fu, rcond=None)[0]
        cbp = np.linalg.lstsq(G, gv - fv, rcond=None)[0]
        ap = np.zeros((inv_order + 1, inv_order + 1))
        bp = np.zeros((inv_order + 1, inv_order + 1))
        k = 0
        for n in range(inv_order + 1):
            for i in range(n, -1, -1):
                ap[i, n - i], bp[i, n - i] = cap[k], cbp[k]
                k += 1
        wcs.sip = Sip(a, b, ap, bp, wcs.wcs.crpix)
    wcs.wcs.set()
    px, py = wcs.all_world2pix(ra, dec, 0)
    return wcs, np.stack([x - px, y - py], 1)


def wcs_summary(wcs) -> dict:
    """Centre, scale, rotation and parity of a celestial WCS (for reports and JSON).

    ``rotation_deg`` is the position angle of the frame's +y axis, east of north
    (astrometry.net's "up is … degrees E of N"); ``parity`` is +1 when the image shows the
    sky as seen (north up → east left) and −1 when mirrored.
    """
    cd = wcs.pixel_scale_matrix
    det = float(np.linalg.det(cd))
    scale = math.sqrt(abs(det)) * 3600.0
    h, w = (wcs.pixel_shape[1], wcs.pixel_shape[0]) if wcs.pixel_shape else (0, 0)
    cra, cdec = (float(v) for v in wcs.all_pix2world((w - 1) / 2.0, (h - 1) / 2.0, 0))
    # direction of +y on the sky: (dξ, dη) = CD · (0, 1)
    rot = math.degrees(math.atan2(cd[0, 1], cd[1, 1])) % 360.0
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


def _catalog_cone(ra, dec, radius, mag_limit, store):
    from zenith_astrometry import catalog

    return catalog.cone(ra, dec, radius, mag_limit=mag_limit, store=store)


def identify_frame(detections, shape, *, radec=None, scale_arcsec=None, wcs_hint=None,
                   site=None, time=None, camera=None, rotation_deg=0.0, catalog=None,
                   store=None, mag_limit=None, epoch=None, sip_order=None,
                   scale_tolerance=0.03, n_det=30) -> Identification:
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
    sip_order : TAN-SIP order of the final fit (default: 1 below 12 matches, 2 below 40,
        else 3).

    Returns
    -------
    Identification
    """
    from astropy.wcs import WCS  # noqa: F401  (type of wcs_hint)

    h, w = shape
    det = detections.copy()
    if len(det) == 0:
        raise SolveError("no stars were detected in the frame")
    order = np.argsort(-np.nan_to_num(np.asarray(det["flux"], float), nan=-np.inf),
                       kind="stable")
    det = det[order]
    dxy = np.column_stack([np.asarray(det["x"], float), np.asarray(det["y"], float)])
    notes = []
    if epoch is None and time is not None:
        epoch = float(time.jyear)
    # --- the reference plane ----------------------------------------------------------
    if radec is not None:
        start = "radec"
        if scale_arcsec is None or not scale_arcsec > 0:
            raise InputError("--radec needs an approximate plate scale (--scale ARCSEC_PER_PX)")
        ra0, dec0 = float(radec[0]), float(radec[1])
        half_diag = 0.5 * math.hypot(w, h) * scale_arcsec / 3600.0
        radius = half_diag * (1.0 + scale_tolerance) + 0.25 * max(w, h) * scale_arcsec / 3600
        cat = catalog if catalog is not None else _catalog_cone(ra0, dec0, radius + 0.05,
                                                                mag_limit, store)
        ra, dec = propagate(cat, epoch)
        xi, eta = gnomonic(ra, dec, ra0, dec0)
        F = 1.0 / math.radians(scale_arcsec / 3600.0)
        rxy = np.column_stack([xi * F, eta * F])
        max_offset = 0.25 * math.hypot(w, h) + 0.05 * math.hypot(w, h)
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
        app = apparent_places(cat, site, time)
        px, py = camera.project(np.asarray(app["lon"]), np.asarray(app["lat"]),
                                FrameState(rotation_deg=rotation_deg))
        rxy = np.column_stack([px - (w - 1) / 2, py - (h - 1) / 2])
        ra, dec = np.asarray(app["ra"], float), np.asarray(app["dec"], float)
        max_offset = 0.3 * math.hypot(w, h)
    else:
        raise InputError("identification needs a start: --radec with --scale, a WCS hint, "
                         "or site + time + focal length and pixel size")
    good = np.all(np.isfinite(rxy), axis=1)
    mag = np.asarray(cat["mag"], float) if "mag" in cat.colnames else np.zeros(len(cat))
    ids = np.asarray(cat["id"]).astype(str)
    ordr = np.flatnonzero(good)[np.argsort(mag[good], kind="stable")]
    rxy, ra, dec, mag, ids = rxy[ordr], ra[ordr], dec[ordr], mag[ordr], ids[ordr]
    if len(rxy) < 3:
        raise SolveError(f"only {len(rxy)} catalogue stars near the field centre; check the "
                         "start position or the catalogue store")
    # reference stars as seen from the frame centre (in pixels about the centre)
    # n_ref: the reference stars that fall in a disc like the search region, in proportion
    # to the detections used
    field_area = w * h
    search_area = math.pi * (0.5 * math.hypot(w, h) + max_offset) ** 2
    nd = min(n_det, len(dxy))
    n_ref = int(min(len(rxy), max(3 * nd, 1.5 * nd * search_area / field_area), 150))
    wts = None
    if "sigma_x" in det.colnames:
        s = np.hypot(np.asarray(det["sigma_x"], float), np.asarray(det["sigma_y"], float))
        s = np.sqrt(s**2 + 0.05**2)  # floor: catalogue and model errors
        wts = 1.0 / s**2
        if not np.isfinite(wts).any():
            wts = None  # a source list without uncertainties: equal weights
        else:
            wts = np.where(np.isfinite(wts), wts, np.nanmedian(wts))
    res = match_reference(dxy, rxy, shape,
                          scale_tolerance=scale_tolerance, max_offset=max_offset,
                          n_det=n_det, n_ref=n_ref, det_weights=wts)
    di, ri = res.det_index, res.ref_index
    n = len(di)
    if sip_order is None:
        sip_order = 1 if n < 12 else (2 if n < 40 else 3)
    asked = sip_order
    while (sip_order + 1) * (sip_order + 2) // 2 + 2 > n and sip_order > 1:
        sip_order -= 1
    if sip_order != asked:
        notes.append(f"TAN-SIP order lowered from {asked} to {sip_order}: {n} matched stars")
    wfit = None if wts is None else wts[di]
    wcs, resid = fit_tan_sip(dxy[di, 0], dxy[di, 1], ra[ri], dec[ri], shape, order=sip_order,
                             weights=wfit)
    # outliers of the sky fit (beyond 5 robust σ, at least 1 px) are unmatched again
    rr = np.hypot(resid[:, 0], resid[:, 1])
    sig = 1.4826 * np.median(rr) / 1.1774
    bad = rr > max(5.0 * sig, 1.0)
    if bad.any() and (~bad).sum() >= 6:
        notes.append(f"{int(bad.sum())} match(es) rejected by the TAN-SIP fit")
        di, ri = di[~bad], ri[~bad]
        wfit = None if wts is None else wts[di]
        wcs, resid = fit_tan_sip(dxy[di, 0], dxy[di, 1], ra[ri], dec[ri], shape,
                                 order=sip_order, weights=wfit)
    # photometric plausibility: mag ≈ zp − 2.5 log10(flux); a match more than 2 mag off the
    # frame's relation (bandpass and colour scatter are ≈ 0.5 mag) is a chance coincidence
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
            wfit = None if wts is None else wts[di]
            wcs, resid = fit_tan_sip(dxy[di, 0], dxy[di, 1], ra[ri], dec[ri], shape,
                                     order=sip_order, weights=wfit)
    rms_px = float(np.sqrt(np.mean(np.sum(resid**2, axis=1))))
    # chance coincidences expected among the matches. Detections without a catalogue
    # counterpart (N0: spurious or fainter than the catalogue) land within the tolerance of
    # some catalogue star with probability p = density·π·tol²: N0(1 − p) of them are seen
    # unmatched, N0·p are expected among the matches.
    px_all, py_all = wcs.all_world2pix(ra, dec, 0)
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
    n_amb = int(amb.sum())
    return Identification(stars=out, n_detected=nrow, n_matched=len(di),
                          n_unmatched=nrow - len(di) - n_amb, n_ambiguous=n_amb,
                          rms_px=rms_px, wcs=wcs, start=start, n_reference=len(rxy),
                          notes=notes + res.notes, catalog=cat,
                          tolerance_px=float(res.tolerance),
                          expected_false=expected_false, n_in_field=int(on.sum()))


def plot_identification(ident, data, path, title=None, resid_scale=None):
    """Write a PNG: the frame (asinh stretch), detections, identified stars and their
    TAN-SIP residual vectors (magnified), and the residuals against radius.

    Written atomically (a temporary file in the same folder, then ``os.replace``).
    """
    import os

    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    st = ident.stars
    m = np.array([c is not None for c in st["catalog_id"]])
    h, w = data.shape
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 5.5),
                                  gridspec_kw={"width_ratios": [1.6, 1]})
    lo, hi = np.percentile(data[:: max(1, h // 512), :: max(1, w // 512)], [5, 99.7])
    ax.imshow(np.arcsinh((data - lo) / max(hi - lo, 1e-9) * 10), origin="lower",
              cmap="gray", interpolation="nearest")
    ax.scatter(st["x"][~m], st["y"][~m], s=30, facecolors="none", edgecolors="tab:orange",
               linewidths=0.7, label=f"unmatched ({int((~m).sum())})")
    ax.scatter(st["x"][m], st["y"][m], s=40, facecolors="none", edgecolors="tab:cyan",
               linewidths=0.9, label=f"identified ({int(m.sum())})")
    rx, ry = np.asarray(st["resid_x"][m], float), np.asarray(st["resid_y"][m], float)
    if resid_scale is None:
        rr = np.hypot(rx, ry)
        resid_scale = 0.05 * max(w, h) / max(float(np.percentile(rr, 90)) if len(rr) else 1, 1e-3)
    ax.quiver(st["x"][m], st["y"][m], rx * resid_scale, ry * resid_scale, angles="xy",
              scale_units="xy", scale=1, color="tab:red", width=0.002,
              label=f"residual × {resid_scale:.0f}")
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(-0.5, h - 0.5)
    ax.set_xlabel("x (px, 0-based)")
    ax.set_ylabel("y (px, 0-based)")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title or "identification")
    r = np.hypot(np.asarray(st["x"][m], float) - (w - 1) / 2,
                 np.asarray(st["y"][m], float) - (h - 1) / 2)
    ax2.plot(r, rx, ".", ms=4, label="x residual")
    ax2.plot(r, ry, ".", ms=4, label="y residual")
    ax2.axhline(0, color="k", lw=0.5)
    ax2.set_xlabel("distance from the frame centre (px)")
    ax2.set_ylabel("TAN-SIP residual (px)")
    ax2.set_title(f"rms {ident.rms_px:.3f} px, {ident.n_matched} stars")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    folder = os.path.dirname(os.path.abspath(path))
    tmp = os.path.join(folder, f".{os.path.basename(path)}.tmp{os.getpid()}.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
