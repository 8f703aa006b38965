"""Pattern matching: star triangles → candidate transforms (hypotheses) between the frame
and the catalogue's reference plane.

This module only *proposes*; whether a proposal is accepted is decided by
:func:`zenith_astrometry.identify.verify_match` (the odds against chance) and the match
is then grown by :func:`zenith_astrometry.identify.refine_match`.

Pixel coordinates are 0-based with x the column. The *reference plane* holds the catalogue
stars in nominal pixels (gnomonic about the start, ÷ the nominal scale; or predicted
pixels). A :class:`Transform` maps raw frame pixels to the reference plane:
``w = a·z + b`` with ``z = x + i·y`` (parity +1) or ``z = x − i·y`` (parity −1).

How hypotheses are made
-----------------------
Triangles of the brightest detections and of the brightest reference stars are
described by their side ratios (invariant to rotation, scale and reflection) and their
size (the plate scale is known to a stated range). Every agreeing triangle pair, for the
parity under which the similarity fits, is one candidate hypothesis; they vote in a
(parity, rotation 2°, scale 0.5 %, shift 2 % of the diagonal) histogram. Each of the
best-voted bins yields one hypothesis: the transform of its *member triangle pair* closest
to the bin's median, so a hypothesis is a function of its own three detections and three
reference stars only (those stars are left out of its verification), and the number of
candidates is the trials factor of the decision (a union bound over every hypothesis that
could have been picked, whatever the picking rule).
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from zenith_astrometry.exceptions import SolveError

__all__ = [
    "Hypothesis",
    "PolyMap",
    "Transform",
    "fit_poly",
    "fit_similarity",
    "hypotheses",
    "inside_convex",
    "nn_match",
    "poly_terms",
    "polygon_area",
]


@functools.lru_cache(maxsize=32)
def _combinations3(n):
    """All index triples i < j < k < n as an (C, 3) int32 array (cached, read-only)."""
    c = math.comb(n, 3)
    a = np.fromiter(itertools.chain.from_iterable(itertools.combinations(range(n), 3)),
                    dtype=np.int32, count=3 * c).reshape(c, 3)
    a.flags.writeable = False
    return a


def polygon_area(poly):
    """Area of a simple polygon (vertices in order), shoelace formula."""
    p = np.asarray(poly, float)
    x, y = p[:, 0], p[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def inside_convex(poly, pts):
    """Points inside a convex polygon (vertices in order, either orientation)."""
    poly = np.asarray(poly, float)
    pts = np.asarray(pts, float)
    n = len(poly)
    x, y = poly[:, 0], poly[:, 1]
    area = float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    sgn = 1.0 if area > 0 else -1.0
    # the bounding box first (most catalogue stars of a cone are far outside)
    inside = ((pts[:, 0] >= x.min()) & (pts[:, 0] <= x.max()) & (pts[:, 1] >= y.min())
              & (pts[:, 1] <= y.max()))
    idx = np.flatnonzero(inside)
    p = pts[idx]
    ok = np.ones(len(idx), dtype=bool)
    for k in range(n):
        a, b = poly[k], poly[(k + 1) % n]
        cr = (b[0] - a[0]) * (p[:, 1] - a[1]) - (b[1] - a[1]) * (p[:, 0] - a[0])
        ok &= cr * sgn >= 0
    inside[idx] = ok
    return inside


_REF_INDEX_CACHE: dict = {}
#: reference stars the cached triangle index is built on
REF_INDEX_STARS = 150


def _ref_index(R, min_side, max_side, tol_inv, tol_logl):
    """Triangles of the reference stars and the k-d tree of their (invariants, log size)
    features, cached on the points (the reference stars of a field are the same for every
    frame of it)."""
    R = np.ascontiguousarray(R, float)
    key = (R.shape, R.tobytes(), float(min_side), float(max_side), float(tol_inv),
           float(tol_logl))
    hit = _REF_INDEX_CACHE.get(key)
    if hit is None:
        tri, inv, L = _triangles(R, min_side, max_side)
        tree = cKDTree(np.column_stack([inv / tol_inv, np.log(L) / tol_logl])) if len(
            tri) else None
        hit = (tri, inv, L, tree)
        if len(_REF_INDEX_CACHE) >= 4:
            _REF_INDEX_CACHE.pop(next(iter(_REF_INDEX_CACHE)))
        _REF_INDEX_CACHE[key] = hit
    return hit


def _triangles(xy, min_side, max_side):
    """Triangles of a point set: vertex indices ordered by the opposite side (short,
    middle, long), invariants (L_mid/L_long, L_short/L_long) and the long side."""
    n = len(xy)
    if n < 3:
        return np.empty((0, 3), int), np.empty((0, 2)), np.empty(0)
    tri = _combinations3(n)
    xy32 = np.asarray(xy, np.float32)
    x, y = xy32[:, 0], xy32[:, 1]
    i0, i1, i2 = tri[:, 0], tri[:, 1], tri[:, 2]
    # the side opposite vertex k joins the other two
    d0 = np.hypot(x[i1] - x[i2], y[i1] - y[i2])
    d1 = np.hypot(x[i0] - x[i2], y[i0] - y[i2])
    d2 = np.hypot(x[i0] - x[i1], y[i0] - y[i1])
    smin = np.minimum(np.minimum(d0, d1), d2)
    smax = np.maximum(np.maximum(d0, d1), d2)
    keep = np.flatnonzero((smin >= min_side) & (smax <= max_side))
    opp = np.stack([d0[keep], d1[keep], d2[keep]], axis=1).astype(float)
    order = np.argsort(opp, axis=1)
    s = np.take_along_axis(opp, order, axis=1)
    tri = np.take_along_axis(tri[keep], order, axis=1)
    inv = np.stack([s[:, 1] / s[:, 2], s[:, 0] / s[:, 2]], axis=1)
    return tri, inv, s[:, 2]


def _similarity(P, Q):
    """Least-squares similarity Q ≈ a·P + b for batches of complex point triples.

    Returns a, b, rms residual (each shape (T,)).
    """
    p0, p1, p2 = P[:, 0], P[:, 1], P[:, 2]
    q0, q1, q2 = Q[:, 0], Q[:, 1], Q[:, 2]
    pm = (p0 + p1 + p2) / 3.0
    qm = (q0 + q1 + q2) / 3.0
    d0, d1, d2 = p0 - pm, p1 - pm, p2 - pm
    e0, e1, e2 = q0 - qm, q1 - qm, q2 - qm
    num = e0 * np.conj(d0) + e1 * np.conj(d1) + e2 * np.conj(d2)
    den = (d0.real**2 + d0.imag**2) + (d1.real**2 + d1.imag**2) + (d2.real**2 + d2.imag**2)
    a = num / np.maximum(den, 1e-300)
    b = qm - a * pm
    r0, r1, r2 = e0 - a * d0, e1 - a * d1, e2 - a * d2
    res = np.sqrt(((r0.real**2 + r0.imag**2) + (r1.real**2 + r1.imag**2)
                   + (r2.real**2 + r2.imag**2)) / 3.0)
    return a, b, res


@dataclass
class Transform:
    """ref = a·z + b with z = x + i·y (parity +1) or z = x − i·y (parity −1); raw pixels."""

    a: complex
    b: complex
    parity: int

    def apply(self, xy):
        xy = np.asarray(xy, float)
        z = xy[:, 0] + 1j * xy[:, 1] * self.parity
        w = self.a * z + self.b
        return np.stack([w.real, w.imag], axis=1)

    def inverse(self, uv):
        """Frame pixels of reference-plane points."""
        uv = np.asarray(uv, float)
        z = (uv[:, 0] + 1j * uv[:, 1] - self.b) / self.a
        return np.stack([z.real, z.imag * self.parity], axis=1)

    @property
    def scale(self):
        return abs(self.a)

    @property
    def rotation_deg(self):
        return math.degrees(np.angle(self.a))


def fit_similarity(src, dst, parity, w=None) -> Transform:
    """Weighted least-squares similarity dst ≈ a·z(src) + b for a given parity."""
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    z = src[:, 0] + 1j * src[:, 1] * parity
    q = dst[:, 0] + 1j * dst[:, 1]
    w = np.ones(len(z)) if w is None else np.asarray(w, float)
    zm = (w * z).sum() / w.sum()
    qm = (w * q).sum() / w.sum()
    a = (w * (q - qm) * np.conj(z - zm)).sum() / (w * np.abs(z - zm) ** 2).sum()
    return Transform(complex(a), complex(qm - a * zm), parity)


def poly_terms(u, v, order):
    """Design matrix of the bivariate monomials u^i v^j, i + j ≤ order (degree order)."""
    u = np.asarray(u, float)
    v = np.asarray(v, float)
    cols = [u**i * v**j for n in range(order + 1) for i in range(n, -1, -1)
            for j in [n - i]]
    return np.stack(cols, axis=-1)


@dataclass
class PolyMap:
    """Polynomial map of (normalised) pixel coordinates onto the reference plane."""

    order: int
    cx: np.ndarray
    cy: np.ndarray
    x0: float
    y0: float
    s: float
    #: (AᵀWA)⁻¹ of the fit (per-axis covariance of the coefficients in units of the
    #: weights' variances), for the leverage of a prediction; None if not kept
    cov: np.ndarray | None = None
    #: reduced χ² of the fit (≥ 1 is applied to ``cov``); 1 if no degrees of freedom
    chi2_red: float = 1.0

    def design(self, xy):
        xy = np.asarray(xy, float)
        return poly_terms((xy[:, 0] - self.x0) / self.s, (xy[:, 1] - self.y0) / self.s,
                          self.order)

    def apply(self, xy):
        A = self.design(xy)
        return np.stack([A @ self.cx, A @ self.cy], axis=1)

    def leverage(self, xy):
        """Per-axis variance of the predicted position (in the weights' variance units,
        × the reduced χ² when above 1)."""
        if self.cov is None:
            return np.zeros(len(xy))
        A = self.design(xy)
        return np.einsum("ij,jk,ik->i", A, self.cov, A) * max(self.chi2_red, 1.0)

    @property
    def n_params(self):
        return 2 * len(self.cx)


def fit_poly(src, dst, order, w, x0, y0, s) -> PolyMap:
    """Weighted least-squares polynomial map src (px) → dst; w = 1/σ² per point."""
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    w = np.asarray(w, float)
    A = poly_terms((src[:, 0] - x0) / s, (src[:, 1] - y0) / s, order)
    sw = np.sqrt(w)[:, None]
    cx = np.linalg.lstsq(A * sw, dst[:, 0] * sw[:, 0], rcond=None)[0]
    cy = np.linalg.lstsq(A * sw, dst[:, 1] * sw[:, 0], rcond=None)[0]
    try:
        cov = np.linalg.inv((A * w[:, None]).T @ A)
    except np.linalg.LinAlgError:
        cov = np.linalg.pinv((A * w[:, None]).T @ A)
    r = np.stack([A @ cx, A @ cy], 1) - dst
    dof = 2 * (len(src) - A.shape[1])
    chi2 = float(np.sum(w[:, None] * r**2))
    return PolyMap(order, cx, cy, x0, y0, s, cov=cov,
                   chi2_red=chi2 / dof if dof > 0 else 1.0)


def nn_match(pred, ref_tree, tol, ambiguity=1.5):
    """One-to-one nearest-neighbour matching of predicted detection positions.

    ``tol`` is a radius or one radius per prediction. Returns (ref index per detection,
    −1 if none), ambiguous mask, distance.
    """
    pred = np.asarray(pred, float)
    n = len(pred)
    tol = np.broadcast_to(np.asarray(tol, float), (n,))
    k = min(2, ref_tree.n)
    if n == 0:
        return np.empty(0, int), np.empty(0, bool), np.empty(0)
    d, j = ref_tree.query(pred, k=k, distance_upper_bound=float(np.max(tol)))
    if k == 1:
        d = np.stack([d, np.full(n, np.inf)], 1)
        j = np.stack([j, np.full(n, ref_tree.n)], 1)
    d = np.where(d <= tol[:, None], d, np.inf)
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
class Hypothesis:
    """One candidate transform, made from one triangle pair."""

    transform: Transform   # raw frame pixels → reference plane
    det_index: np.ndarray  # the 3 detections (rows of ``det_xy``) that made it
    ref_index: np.ndarray  # the 3 reference stars (rows of ``ref_xy``)
    votes: int             # triangle pairs in its histogram bin


def hypotheses(det_xy, ref_xy, shape, *, scale_range=(0.97, 1.03), max_offset=None,
               n_det=30, n_ref=None, max_hypotheses=12, n_ref_index=None):
    """Candidate transforms from triangle pairs, best-voted first.

    Parameters
    ----------
    det_xy : (N, 2) detections, brightest first (0-based px).
    ref_xy : (M, 2) reference stars in the reference plane (nominal px about the start),
        brightest first.
    shape : (height, width).
    scale_range : (lo, hi) of the frame's scale over the nominal one.
    max_offset : largest distance (px) of the frame centre from the reference plane's
        origin (default a third of the field diagonal).
    n_det, n_ref : numbers of bright stars used for the triangles.
    max_hypotheses : number of histogram bins turned into hypotheses.
    n_ref_index : reference stars the (cached) triangle index is built on, at least
        ``n_ref`` (default ``n_ref`` rounded up to a multiple of 30, at most
        :data:`REF_INDEX_STARS`): nested hypothesis sets share one index, the triangles
        with a vertex fainter than the ``n_ref``-th left out (the same candidates).

    Returns
    -------
    (list of Hypothesis, n_candidates) — n_candidates counts every (triangle pair,
    parity) that passed the scale, fit and offset filters: the trials factor.

    Raises
    ------
    SolveError
        When no triangle pair agrees at all.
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
    nd = min(n_det, len(det_xy))
    D = det_xy[:nd] - [cx, cy]
    if n_ref is None:
        n_ref = 3 * nd
    nr = min(n_ref, len(ref_xy))
    # the triangle index is built (and cached) on the nr reference stars rounded up to a
    # multiple of 30 (at most REF_INDEX_STARS); triangles with a vertex fainter than the
    # nr-th are not used here
    n_idx = min(30 * math.ceil(nr / 30), REF_INDEX_STARS) if n_ref_index is None else \
        int(n_ref_index)
    R = ref_xy[:max(nr, min(n_idx, len(ref_xy)))]
    lo, hi = float(scale_range[0]) / 1.01, float(scale_range[1]) * 1.01
    min_side = 0.04 * min(w, h)
    tol_inv = 0.012
    # the triangle size is matched within the scale range (centred on its log midpoint)
    lmid = 0.5 * (math.log(lo) + math.log(hi))
    tol_logl = max(0.5 * (math.log(hi) - math.log(lo)), 0.01)
    tri_d, inv_d, L_d = _triangles(D, min_side, diag)
    tri_r, _inv_r, _L_r, tree = _ref_index(R, min_side * lo, diag * hi, tol_inv, tol_logl)
    if len(tri_d) == 0 or tree is None:
        raise SolveError("no usable star triangles (too few stars spread over the frame)")
    fd = np.column_stack([inv_d / tol_inv, (np.log(L_d) + lmid) / tol_logl])
    lists = tree.query_ball_point(fd, r=math.sqrt(2.0))
    counts = np.fromiter((len(x) for x in lists), int, len(lists))
    if counts.sum() == 0:
        raise SolveError("no star triangle of the frame matches the catalogue "
                         "(wrong field centre or plate scale?)")
    di = np.repeat(np.arange(len(lists)), counts)
    ri = np.fromiter(itertools.chain.from_iterable(lists), int, counts.sum())
    if len(R) > nr:
        use = tri_r[ri].max(axis=1) < nr
        di, ri = di[use], ri[use]
        if len(ri) == 0:
            raise SolveError("no star triangle of the frame matches the catalogue "
                             "(wrong field centre or plate scale?)")
    P0 = D[tri_d[di]]
    Q0 = R[tri_r[ri]]
    Q = Q0[..., 0] + 1j * Q0[..., 1]
    keys, trans, members = [], [], []
    for parity in (1, -1):
        P = P0[..., 0] + 1j * P0[..., 1] * parity
        a, b, res = _similarity(P, Q)
        sc = np.abs(a)
        ok = (sc > lo) & (sc < hi) & (res < 0.01 * L_d[di] + 1.5) & (np.abs(b) < max_offset)
        if not ok.any():
            continue
        a, b = a[ok], b[ok]
        # one int64 per bin: (parity, rotation 2°, log scale 0.5 %, shift 2 % of the
        # diagonal × 2), each field offset to be non-negative
        krot = np.floor(np.degrees(np.angle(a)) / 2.0).astype(np.int64) + 128
        ksc = np.floor(np.log(np.abs(a)) / 0.005).astype(np.int64) + 1024
        kx = np.floor(b.real / (0.02 * diag)).astype(np.int64) + 2048
        ky = np.floor(b.imag / (0.02 * diag)).astype(np.int64) + 2048
        keys.append(((((parity + 1) // 2 * 256 + krot) * 2048 + ksc) * 4096 + kx) * 4096
                    + ky)
        trans.append(np.column_stack([np.full(len(a), parity), a.real, a.imag, b.real,
                                      b.imag]))
        members.append(np.flatnonzero(ok))
    if not keys:
        raise SolveError("no consistent transform between the frame's and the catalogue's "
                         "star triangles (wrong field centre, or plate scale outside the "
                         "stated range?)")
    keys = np.concatenate(keys)
    trans = np.concatenate(trans)
    members = np.concatenate(members)
    n_candidates = len(keys)
    _uniq, inverse, cnt = np.unique(keys, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    top = np.argsort(-cnt, kind="stable")[:max_hypotheses]
    out = []
    for t in top:
        sel = np.flatnonzero(inverse == t)
        tr = trans[sel]
        med = np.median(tr[:, 1:], axis=0)
        # the member closest to the bin median (relative to the bin widths)
        d = ((tr[:, 1] - med[0]) ** 2 + (tr[:, 2] - med[1]) ** 2) / (0.035 * abs(
            complex(med[0], med[1]))) ** 2 + ((tr[:, 3] - med[2]) ** 2 + (
            tr[:, 4] - med[3]) ** 2) / (0.02 * diag) ** 2
        k = int(np.argmin(d))
        parity = int(tr[k, 0])
        m = members[sel[k]]
        a = complex(tr[k, 1], tr[k, 2])
        b = complex(tr[k, 3], tr[k, 4])
        # fold the centring into b: raw pixels → reference plane
        b_raw = b - a * complex(cx, cy * parity)
        out.append(Hypothesis(Transform(a, b_raw, parity),
                              det_index=np.asarray(tri_d[di[m]], int),
                              ref_index=np.asarray(tri_r[ri[m]], int), votes=int(cnt[t])))
    return out, n_candidates
