"""The least-squares compensator: one frame or a whole turntable cycle, and the station fix.

The observation equations are the camera model of :mod:`zenith_astrometry.camera`: every
star of frame k, with apparent Earth-fixed direction (L, B), is imaged at

    (x, y) = model(L, B; Λ, Φ, F, x_c, y_c, θ₀ + s·β_k + Δβ_k, tilt_k [, axis, k1, k2])

and the solver adjusts the station (Λ, Φ), the focal length F = f / pixel, the pivot
(x_c, y_c), the image rotation θ₀, one turntable error Δβ_k per frame and optionally the
optical-axis offset and the radial distortion, by weighted least squares with the analytic
Jacobian (:meth:`CameraModel.jacobian`). Pixel coordinates are 0-based, x the column.

Conventions and degeneracies, all reported in :attr:`CycleSolution.notes`:

* **Δβ and θ₀.** A common Δβ of all frames is the same thing as θ₀, so the Δβ_k are
  constrained: ``dbeta_constraint="sum"`` (default, Σ_k Δβ_k = 0, θ₀ is then the mean image
  rotation offset) or ``"first"`` (Δβ of the first frame = 0).
* **Pivot.** One frame (or frames that all share one turntable angle) cannot locate the pivot:
  it trades against (Λ, Φ). It is then held at the given value, by default the sensor centre
  ((W − 1)/2, (H − 1)/2).
* **Rotation sense s and parity p** are determined from the data by a first similarity fit
  per frame (the parity with the smaller residual; the sense that makes θ_k − s·β_k most
  nearly constant), unless given explicitly.
* **Per-frame error component.** Anomalous refraction, tiltmeter noise and time-tag jitter
  are shared by all stars of a frame. They are a random effect: the covariance of frame k is
  ``σ_s²·diag(σ_j²) + σ_f²·U_k U_kᵀ`` with U_k the derivatives of the star images with respect
  to a shift of the frame's zenith direction by one arcsecond east and north on the sky. The
  two variance components (σ_s², a dimensionless scale of the centroid uncertainties, and
  σ_f in arcsec on the sky) are estimated by REML (iterative, Förstner's form) in a cycle of
  at least four frames; the parameter covariance is ``(Jᵀ C⁻¹ J)⁻¹`` with the estimated C,
  i.e. scaled by the reduced χ². In one frame σ_f cannot be estimated (a common shift *is* a
  station shift): it is 0 unless given (``frame_sigma_arcsec``) and the output says so.
* **Robust estimation.** Iterative 2-D σ-clipping of the star residuals (after removing each
  frame's median residual) at ``clip`` times a robust (median-based) scale; rejected stars
  may come back; they are reported in :attr:`CycleSolution.rejected`.

``mode="lm"`` (default) is Gauss-Newton with Levenberg-Marquardt damping inside the variance
component iteration; ``mode="paper"`` is the paper's compensator (section 3 of the design
note): linearise, solve A·X = b for (Δβ, ΔΛ, ΔΦ, Δf, Δx′, Δy′) by least squares with the
given weights, update until the corrections are stable; no variance components, no robust
step (the covariance is scaled by the reduced χ² of independent stars).

Units of the parameter vector (and of :attr:`CycleSolution.covariance`): angles (Λ, Φ, θ₀,
Δβ, axis offset) in arcsec of the angle itself (Λ as a longitude, not on the sky), F and the
pivot in px, k1, k2 dimensionless.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field

import numpy as np
from astropy.table import Table

from zenith_astrometry.budget import budget_config
from zenith_astrometry.camera import (
    ARCSEC,
    CameraModel,
    FrameState,
    gnomonic_standard,
    unit_vector,
    vector_to_lonlat,
    wrap_lon,
)
from zenith_astrometry.exceptions import InputError, SolveError

log = logging.getLogger(__name__)

__all__ = [
    "CycleSolution",
    "FrameSolution",
    "compensate",
    "fit_cycle",
    "fit_frame",
    "initial_similarity",
    "rms_px",
    "stars_from_table",
]

#: the global parameters the solver knows, with their unit in the parameter vector
GLOBAL_PARAMETERS = {
    "lon": "arcsec", "lat": "arcsec", "theta0": "arcsec", "focal_px": "px",
    "xc": "px", "yc": "px", "axis_x": "arcsec", "axis_y": "arcsec", "k1": "1", "k2": "1",
}
_JAC_NAME = {"lon": "lon", "lat": "lat", "theta0": "theta", "focal_px": "focal_px",
             "xc": "xc", "yc": "yc", "axis_x": "axis_x", "axis_y": "axis_y",
             "k1": "k1", "k2": "k2"}
_ANGLE = {"lon", "lat", "theta0", "axis_x", "axis_y"}
MIN_STARS_PER_FRAME = 4
#: frames from which the per-frame error is estimated by direction (east, north) by default
MIN_FRAMES_DIRECTIONAL = 6
#: likelihood-ratio threshold (χ²₁, 95 %) for one per-frame component per direction ("auto")
LR_DIRECTIONAL = 3.841
#: input columns copied into :attr:`CycleSolution.residuals` when present
CARRIED_COLUMNS = ("ra", "dec", "ra_cat", "dec_cat", "pmra", "pmdec", "mag", "b_v", "bp_rp",
                   "flux",
                   "snr", "sigma_x", "sigma_y", "tilt_x", "tilt_y", "rotation", "time_utc")


def rms_px(dx, dy) -> float:
    """Per-axis RMS of residuals, √(mean over stars of (dx² + dy²)/2) (px)."""
    dx = np.asarray(dx, dtype=float)
    dy = np.asarray(dy, dtype=float)
    if dx.size == 0:
        return float("nan")
    return float(np.sqrt(np.mean((dx * dx + dy * dy) / 2.0)))


# --------------------------------------------------------------------------------------------
# input
# --------------------------------------------------------------------------------------------

@dataclass
class _Stars:
    """Stars sorted by frame, with per-frame bookkeeping (internal)."""

    x: np.ndarray
    y: np.ndarray
    lon: np.ndarray
    lat: np.ndarray
    sigma: np.ndarray
    fidx: np.ndarray            # 0..K-1 per star
    order: np.ndarray           # index into the caller's table for each sorted star
    ids: np.ndarray             # str
    frame_keys: list            # the caller's frame labels
    rotation: np.ndarray        # (K,) deg
    tilt_x: np.ndarray          # (K,) arcsec
    tilt_y: np.ndarray          # (K,) arcsec
    starts: np.ndarray          # (K,) first sorted index of every frame

    @property
    def n_frames(self) -> int:
        return len(self.frame_keys)

    def frame_state(self, dbeta_arcsec) -> FrameState:
        k = self.fidx
        return FrameState(rotation_deg=self.rotation[k], dbeta_arcsec=np.asarray(dbeta_arcsec)[k],
                          tilt_x_arcsec=self.tilt_x[k], tilt_y_arcsec=self.tilt_y[k])


def _counts(value) -> dict:
    """Stars left out before the fit, by reason (``frame_info[key]["excluded"]``): a dict
    reason -> count, checked."""
    if not value:
        return {}
    if not isinstance(value, dict):
        raise InputError("frame_info 'excluded' must map a reason to a number of stars")
    out = {}
    for k, v in value.items():
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 0:
            raise InputError(f"frame_info 'excluded' count for {k!r} must be a non-negative "
                             "integer")
        out[str(k)] = int(v)
    return out


def _column(table, name, default=None):
    if name in table.colnames:
        col = table[name]
        if hasattr(col, "filled"):
            col = col.filled(np.nan)
        return np.asarray(col)
    return default


def stars_from_table(table: Table) -> _Stars:
    """Validate a solver star table and sort it by frame.

    Columns (docs/architecture.md): ``x``, ``y`` (0-based px, x = column), ``lon``, ``lat``
    (deg, apparent Earth-fixed direction), optional ``frame`` (any label; one frame if
    absent), ``rotation`` (deg, the turntable angle β of the frame), ``sigma`` (px, centroid
    1σ per axis; or ``sigma_x``/``sigma_y``), ``id``, ``tilt_x``, ``tilt_y`` (arcsec,
    tiltmeter readings of the frame, design note section 4).
    """
    if not isinstance(table, Table):
        table = Table(table)
    missing = [c for c in ("x", "y", "lon", "lat") if c not in table.colnames]
    if missing:
        raise InputError(f"the star table lacks the column(s) {', '.join(missing)}")
    n = len(table)
    x = _column(table, "x").astype(float)
    y = _column(table, "y").astype(float)
    lon = wrap_lon(_column(table, "lon").astype(float))
    lat = _column(table, "lat").astype(float)
    sigma = _column(table, "sigma")
    if sigma is None and "sigma_x" in table.colnames and "sigma_y" in table.colnames:
        sigma = np.sqrt((_column(table, "sigma_x").astype(float) ** 2
                         + _column(table, "sigma_y").astype(float) ** 2) / 2.0)
    sigma = np.ones(n) if sigma is None else np.asarray(sigma, dtype=float)
    bad = ~(np.isfinite(x) & np.isfinite(y) & np.isfinite(lon) & np.isfinite(lat))
    if np.any(bad):
        raise InputError(f"{int(bad.sum())} star(s) have non-finite x, y, lon or lat")
    if np.any(np.abs(lat) > 90):
        raise InputError("star latitudes must lie within ±90°")
    if not np.all(np.isfinite(sigma) & (sigma > 0)):
        raise InputError("every star's sigma must be a positive number (px)")
    frame = _column(table, "frame")
    if frame is None:
        labels = np.zeros(n, dtype=int)
    else:
        labels = np.asarray(frame)
    keys, fidx = np.unique(labels, return_inverse=True)
    fidx = fidx.ravel()
    order = np.argsort(fidx, kind="stable")
    k = len(keys)

    def per_frame(name, default):
        col = _column(table, name)
        out = np.full(k, default, dtype=float)
        if col is None:
            return out
        col = np.asarray(col, dtype=float)
        for i in range(k):
            vals = col[fidx == i]
            if np.ptp(vals) > 1e-9:
                raise InputError(f"column {name!r} differs between stars of frame {keys[i]!r}")
            out[i] = vals[0]
        if not np.all(np.isfinite(out)):
            raise InputError(f"column {name!r} has non-finite values")
        return out

    rotation = per_frame("rotation", 0.0)
    tilt_x = per_frame("tilt_x", 0.0)
    tilt_y = per_frame("tilt_y", 0.0)
    ids = _column(table, "id")
    ids = np.arange(n).astype(str) if ids is None else np.asarray(ids).astype(str)
    fs = fidx[order]
    starts = np.searchsorted(fs, np.arange(k))
    return _Stars(x=x[order], y=y[order], lon=lon[order], lat=lat[order],
                  sigma=sigma[order], fidx=fs, order=order, ids=ids[order],
                  frame_keys=[k_.item() if hasattr(k_, "item") else k_ for k_ in keys],
                  rotation=rotation, tilt_x=tilt_x, tilt_y=tilt_y, starts=starts)


# --------------------------------------------------------------------------------------------
# first similarity fit: parity, θ per frame, F, sense, initial station
# --------------------------------------------------------------------------------------------

def _circ_mean(a):
    return float(np.angle(np.mean(np.exp(1j * np.asarray(a)))))


def initial_similarity(stars: _Stars, lon0_deg, lat0_deg, pivot, parity=None, sense=None):
    """A similarity-plus-parity fit per frame, x + i·y = z₀ + A·(ξ + i·p·η).

    ξ, η are the gnomonic standard coordinates about (lon0, lat0). Returns a dict with the
    parity, the sense, θ₀ (deg), F (px), an initial station (deg) — the direction imaged at
    ``pivot`` averaged over frames — and how each was determined.
    """
    xi, eta = gnomonic_standard(stars.lon, stars.lat, lon0_deg, lat0_deg)
    z = stars.x + 1j * stars.y
    w_all = 1.0 / stars.sigma
    results = {}
    for p in (1, -1) if parity is None else (int(parity),):
        cost, thetas, scales, z0s = 0.0, [], [], []
        for k in range(stars.n_frames):
            sel = stars.fidx == k
            u = xi[sel] + 1j * p * eta[sel]
            a = np.stack([np.ones_like(u), u], axis=1) * w_all[sel, None]
            coef, *_ = np.linalg.lstsq(a, z[sel] * w_all[sel], rcond=None)
            res = z[sel] - (coef[0] + coef[1] * u)
            # a robust cost: the outlying stars of a few frames must not choose the parity
            cost += float(np.median(np.abs(res)))
            thetas.append(np.angle(coef[1]))
            scales.append(np.abs(coef[1]))
            z0s.append(coef)
        results[p] = (cost, np.array(thetas), np.array(scales), z0s)
    if parity is None:
        p = min(results, key=lambda q: results[q][0])
        parity_how = "determined from the data (similarity fit)"
    else:
        p = int(parity)
        parity_how = "given"
    _, thetas, scales, coefs = results[p]
    rot = np.radians(stars.rotation)
    distinct = np.ptp(np.mod(stars.rotation - stars.rotation[0] + 180.0, 360.0) - 180.0) > 1.0
    if sense is not None:
        s = int(sense)
        sense_how = "given"
    elif distinct and np.any(np.abs(np.sin(rot - rot[0])) > 0.1):
        spread = {q: 1.0 - abs(np.mean(np.exp(1j * (thetas - q * rot)))) for q in (1, -1)}
        s = min(spread, key=spread.get)
        sense_how = "determined from the data (image rotation against turntable angle)"
    elif distinct:
        s = None
        sense_how = ("not determined (the turntable angles differ by 180° only, where both "
                     "senses give the same image rotation)")
    else:
        s = None
        sense_how = "not determined (all frames at one turntable angle)"
    theta0 = _circ_mean(thetas - (s or 1) * rot)
    focal = float(np.median(scales))
    # the direction imaged at the pivot in every frame, averaged
    zp = pivot[0] + 1j * pivot[1]
    vs = []
    for k in range(stars.n_frames):
        c0, a1 = coefs[k]
        u = (zp - c0) / a1
        gx, gy = u.real, p * u.imag
        m = _enu(lon0_deg, lat0_deg)
        v = m[0] * gx + m[1] * gy + m[2]
        vs.append(v / np.linalg.norm(v))
    lon_i, lat_i = vector_to_lonlat(np.mean(vs, axis=0))
    return {"parity": p, "parity_how": parity_how, "sense": s, "sense_how": sense_how,
            "theta0_deg": math.degrees(theta0), "focal_px": focal,
            "lon_deg": float(lon_i), "lat_deg": float(lat_i), "distinct_rotations": distinct}


def _enu(lon_deg, lat_deg):
    from zenith_astrometry.camera import enu_matrix
    return enu_matrix(lon_deg, lat_deg)


# --------------------------------------------------------------------------------------------
# the weighted least-squares engine with two variance components
# --------------------------------------------------------------------------------------------

@dataclass
class _Spec:
    names: list                 # global parameter names
    tmat: np.ndarray | None     # (K, m) map from free Δβ parameters to Δβ_k (arcsec)
    priors: dict | None = None  # name -> (value, σ) in parameter-vector units (fit_cycle)

    @property
    def n_dbeta(self) -> int:
        return 0 if self.tmat is None else self.tmat.shape[1]

    @property
    def size(self) -> int:
        return len(self.names) + self.n_dbeta


def _apply(model: CameraModel, dbeta, spec: _Spec, delta):
    """New (model, dbeta) after a step ``delta`` in the parameter-vector units."""
    ch = {}
    for name, d in zip(spec.names, delta[: len(spec.names)]):
        if name == "lon":
            ch["lon_deg"] = float(wrap_lon(model.lon_deg + d / 3600.0))
        elif name == "lat":
            ch["lat_deg"] = model.lat_deg + d / 3600.0
        elif name == "theta0":
            ch["theta0_deg"] = model.theta0_deg + d / 3600.0
        elif name == "focal_px":
            ch["focal_px"] = model.focal_px + d
        elif name in ("xc", "yc", "k1", "k2"):
            ch[name] = getattr(model, name) + d
        elif name in ("axis_x", "axis_y"):
            ch[f"{name}_arcsec"] = getattr(model, f"{name}_arcsec") + d
    new = model.replace(**ch) if ch else model
    if spec.n_dbeta:
        dbeta = dbeta + spec.tmat @ delta[len(spec.names):]
    return new, dbeta


def _param_value(model: CameraModel, name: str) -> float:
    """A global parameter's value in the parameter-vector units (arcsec of angle, px, 1)."""
    if name == "lon":
        return model.lon_deg * 3600.0
    if name == "lat":
        return model.lat_deg * 3600.0
    if name == "theta0":
        return model.theta0_deg * 3600.0
    if name == "focal_px":
        return model.focal_px
    if name in ("axis_x", "axis_y"):
        return getattr(model, f"{name}_arcsec")
    return float(getattr(model, name))


def _prior_terms(spec: _Spec, model: CameraModel):
    """(index, prior − current, weight) of the prior constraints (θ₀ wrapped)."""
    if not spec.priors:
        return None
    idx, dv, w = [], [], []
    for name, (value, sigma) in spec.priors.items():
        d = value - _param_value(model, name)
        if name == "theta0":
            d = (d + 648000.0) % 1296000.0 - 648000.0
        idx.append(spec.names.index(name))
        dv.append(d)
        w.append(1.0 / sigma**2)
    return np.array(idx), np.array(dv), np.array(w)


def _prior_cost(spec: _Spec, model: CameraModel) -> float:
    t = _prior_terms(spec, model)
    return 0.0 if t is None else float(np.sum(t[2] * t[1] ** 2))


def _residuals(model, dbeta, stars: _Stars):
    fs = stars.frame_state(dbeta)
    xm, ym = model.project(stars.lon, stars.lat, fs)
    return np.stack([stars.x - xm, stars.y - ym], axis=1), fs


def _jacobian(model, fs, stars: _Stars, spec: _Spec):
    """(N, 2, P) design matrix and (N, 2, 2) frame-shift matrix U (px per arcsec on the sky)."""
    jnames = sorted({_JAC_NAME[n] for n in spec.names} | {"lon", "lat"}
                    | ({"theta"} if spec.n_dbeta else set()))
    jac = model.jacobian(stars.lon, stars.lat, fs, parameters=jnames)
    cols = []
    for name in spec.names:
        dx, dy = jac[_JAC_NAME[name]]
        f = ARCSEC if name in _ANGLE else 1.0
        cols.append(np.stack([dx, dy], axis=1) * f)
    if spec.n_dbeta:
        tx, ty = jac["theta"]
        jt = np.stack([tx, ty], axis=1) * ARCSEC          # (N, 2)
        tm = spec.tmat[stars.fidx]                         # (N, m)
        cols.extend(list(np.moveaxis(jt[:, :, None] * tm[:, None, :], 2, 0)))
    jmat = np.stack(cols, axis=2) if cols else np.zeros((len(stars.x), 2, 0))
    coslat = math.cos(math.radians(model.lat_deg))
    ue = np.stack(jac["lon"], axis=1) * ARCSEC / coslat    # one arcsec east on the sky
    un = np.stack(jac["lat"], axis=1) * ARCSEC
    umat = np.stack([ue, un], axis=2)
    return jmat, umat


def _seg(a, starts):
    return np.add.reduceat(a, starts, axis=0)


def _var_pair(var_f) -> np.ndarray:
    """The per-frame variance components (east, north on the sky, arcsec²) as an array (2,)."""
    return np.broadcast_to(np.asarray(var_f, dtype=float), (2,)).copy()


class _GLS:
    """Normal equations of ``C = var_s·diag(σ²) + blockdiag(U Σ_f Uᵀ)``, Σ_f = diag(var_f)
    (east, north), by the Woodbury identity per frame."""

    def __init__(self, jmat, umat, r, sigma, active, fidx, starts, var_s, var_f):
        self.j, self.u, self.r = jmat, umat, r
        self.sig2 = sigma * sigma
        self.act = active.astype(float)
        self.fidx, self.starts = fidx, starts
        # the pieces for var_s = 1; set_var scales them (they are linear in 1 / var_s)
        a1 = self.act / self.sig2
        self._a1 = a1
        aj = self.j * a1[:, None, None]
        au = self.u * a1[:, None, None]
        ar = self.r * a1[:, None]
        self._aj1, self._au1, self._ar1 = aj, au, ar
        # batched and flat matrix products (BLAS), not einsum: this runs at every step of
        # the REML floor search
        ut = self.u.transpose(0, 2, 1)
        p = self.j.shape[2]
        self._g1 = _seg(ut @ au, self.starts)                                     # (K,2,2)
        self._uaj1 = _seg(ut @ aj, self.starts)                                   # (K,2,P)
        self._uar1 = _seg((ut @ ar[:, :, None])[:, :, 0], self.starts)           # (K,2)
        j2 = self.j.reshape(-1, p)
        self._n1 = j2.T @ aj.reshape(-1, p)
        self._b1 = j2.T @ ar.reshape(-1)
        self._rar1 = float(np.sum(self.r * ar))
        self.set_var(var_s, var_f)

    def set_var(self, var_s, var_f):
        self.var_s, self.var_f = var_s, var_f
        q = 1.0 / var_s
        if q == 1.0:
            # the REML search runs at var_s = 1 (thousands of calls): x·1 is x, bit for bit,
            # so the pieces are taken as they are instead of copied (read-only from here)
            self.ainv, self.au, self.g = self._a1, self._au1, self._g1
            self.uaj, self.uar = self._uaj1, self._uar1
        else:
            self.ainv = self._a1 * q
            self.au = self._au1 * q
            self.g = self._g1 * q
            self.uaj = self._uaj1 * q
            self.uar = self._uar1 * q
        vf = _var_pair(var_f)
        self.var_f = vf
        g = self.g
        if np.any(vf > 0):
            # (Σ⁻¹ + G)⁻¹ = Σ (I + G Σ)⁻¹ with Σ = diag(var_east, var_north): valid at 0;
            # the 2×2 inverse and determinant written out (this runs inside the REML search)
            d0, d1 = vf
            m00 = 1.0 + g[:, 0, 0] * d0
            m01 = g[:, 0, 1] * d1
            m10 = g[:, 1, 0] * d0
            m11 = 1.0 + g[:, 1, 1] * d1
            det = m00 * m11 - m01 * m10
            minv = np.empty_like(g)
            minv[:, 0, 0] = d0 * m11 / det
            minv[:, 0, 1] = -d0 * m01 / det
            minv[:, 1, 0] = -d1 * m10 / det
            minv[:, 1, 1] = d1 * m00 / det
            self.minv = minv
            self._logdet_m = float(np.sum(np.log(det)))
        else:
            self.minv = np.zeros_like(g)
            self._logdet_m = 0.0
        p = self.uaj.shape[2]
        uaj2 = self.uaj.reshape(-1, p)
        mu = np.matmul(self.minv, self.uar[:, :, None])[:, :, 0]              # (K, 2)
        self.n = self._n1 * q - uaj2.T @ np.matmul(self.minv, self.uaj).reshape(-1, p)
        self.b = self._b1 * q - uaj2.T @ mu.reshape(-1)
        self._rvr = self._rar1 * q - float(np.sum(self.uar * mu))
        prior = getattr(self, "_prior", None)
        if prior is not None:
            idx, dv, w = prior
            self.n[idx, idx] += w
            self.b[idx] += w * dv

    def reml_at(self, var_f):
        """:meth:`restricted_loglik` at var_s = 1 and the per-frame components ``var_f``
        (east, north; or one shared), the REML search's inner call (thousands a fit): the
        numbers of ``set_var(1, var_f)`` then :meth:`restricted_loglik` (to rounding), with
        the 2×2 blocks written out and without the state (``n``, ``b``, ``minv`` are left
        as they were)."""
        if np.ndim(var_f) == 0:
            d0 = d1 = float(var_f)
        else:
            d0, d1 = float(var_f[0]), float(var_f[1])
        if not hasattr(self, "_blocks"):
            g, uaj, uar = self._g1, self._uaj1, self._uar1
            self._blocks = (g[:, 0, 0].copy(), g[:, 0, 1].copy(), g[:, 1, 0].copy(),
                            g[:, 1, 1].copy(), np.ascontiguousarray(uaj[:, 0, :]),
                            np.ascontiguousarray(uaj[:, 1, :]), uar[:, 0].copy(),
                            uar[:, 1].copy())
        g00, g01, g10, g11, u0, u1, r0, r1 = self._blocks
        if d0 > 0 or d1 > 0:
            m00 = 1.0 + g00 * d0
            m01 = g01 * d1
            m10 = g10 * d0
            m11 = 1.0 + g11 * d1
            det = m00 * m11 - m01 * m10
            # (Σ⁻¹ + G)⁻¹ = Σ (I + G Σ)⁻¹ row by row: [[a, b], [c, e]]
            a, b, c, e = d0 * m11 / det, -d0 * m01 / det, -d1 * m10 / det, d1 * m00 / det
            t0 = a[:, None] * u0 + b[:, None] * u1
            t1 = c[:, None] * u0 + e[:, None] * u1
            mu0 = a * r0 + b * r1
            mu1 = c * r0 + e * r1
            n = self._n1 - (u0.T @ t0 + u1.T @ t1)
            bvec = self._b1 - (u0.T @ mu0 + u1.T @ mu1)
            rvr = self._rar1 - float(r0 @ mu0 + r1 @ mu1)
            logdet_m = float(np.sum(np.log(det)))
        else:
            n, bvec, rvr, logdet_m = self._n1.copy(), self._b1.copy(), self._rar1, 0.0
        prior = getattr(self, "_prior", None)
        if prior is not None:
            idx, dv, w = prior
            n[idx, idx] += w
            bvec[idx] += w * dv
        return self._loglik(n, bvec, rvr, logdet_m)

    def add_prior(self, terms) -> None:
        """Add prior constraints (index, prior − current, weight) to the normal equations
        (absolute weights: not scaled by var_s)."""
        if terms is None:
            return
        self._prior = terms
        idx, dv, w = terms
        self.n[idx, idx] += w
        self.b[idx] += w * dv

    def cinv(self, v):
        """C⁻¹ v for v (N, 2) or (N, 2, P)."""
        if v.ndim == 2:
            av = v * self.ainv[:, None]
            uav = _seg(np.einsum("nai,na->ni", self.u, av), self.starts)
            t = np.einsum("kij,kj->ki", self.minv, uav)[self.fidx]
            return av - np.einsum("nai,ni->na", self.au, t)
        av = v * self.ainv[:, None, None]
        uav = _seg(np.einsum("nai,nap->nip", self.u, av), self.starts)
        t = np.einsum("kij,kjp->kip", self.minv, uav)[self.fidx]
        return av - np.einsum("nai,nip->nap", self.au, t)

    def solve(self, damping=0.0):
        n = self.n
        d = np.sqrt(np.diag(n))
        if np.any(d <= 0) or not np.all(np.isfinite(d)):
            raise SolveError("the fit is singular: a parameter is not constrained by the stars")
        ns = n / d[:, None] / d[None, :]
        if damping:
            ns = ns + damping * np.eye(len(d))
        try:
            step = np.linalg.solve(ns, self.b / d) / d
        except np.linalg.LinAlgError as exc:
            raise SolveError("the fit is singular: the parameters are degenerate") from exc
        return step

    def covariance(self):
        n = self.n
        d = np.sqrt(np.diag(n))
        ns = n / d[:, None] / d[None, :]
        cond = np.linalg.cond(ns)
        if not np.isfinite(cond) or cond > 1e14:
            raise SolveError("the fit is singular: the parameters are degenerate "
                             f"(condition number {cond:.2g})")
        return np.linalg.inv(ns) / d[:, None] / d[None, :]

    def chi2(self, e):
        return float(np.sum(e * self.cinv(e)))

    def restricted_loglik(self):
        """REML log-likelihood (up to a constant) with var_s profiled out, and that var_s.

        Valid for ``var_s = 1``: C = V(λ) with λ = var_f; returns (l(λ), var_s*).
        """
        return self._loglik(self.n, self.b, self._rvr, self._logdet_m)

    def _loglik(self, n, b, rvr, logdet_m):
        from scipy.linalg import lapack  # LAPACK straight: numpy's wrappers cost more here

        if not hasattr(self, "_n_obs"):
            self._n_obs = 2.0 * self.act.sum()
        n_obs = self._n_obs
        p = n.shape[0]
        d = np.sqrt(n.diagonal())
        ns = n / np.outer(d, d)
        lc, info = lapack.dpotrf(ns, lower=1)
        if info != 0:   # not positive definite (as numpy.linalg.cholesky raises)
            raise SolveError("the fit is singular: the parameters are degenerate")
        z, info = lapack.dtrtrs(lc, b / d, lower=1)
        ypy = rvr - float(z @ z)
        logdet_n = 2.0 * float(np.log(lc.diagonal()).sum() + np.log(d).sum())
        if not hasattr(self, "_logdet_a"):
            act = self.act > 0
            self._logdet_a = 2.0 * float(np.sum(np.log(self.sig2[act])))
        logdet_v = self._logdet_a + logdet_m
        dof = n_obs - p
        ypy = max(ypy, 1e-300)
        return -0.5 * (dof * math.log(ypy) + logdet_v + logdet_n), ypy / dof


def _variance_components(jmat, umat, r, st, active, var_s, var_f, estimate_s, estimate_f,
                         lam_scale, floor2=0.0, estimate_floor=False):
    """REML estimates of (var_s, var_f, floor²) at fixed Jacobian and residual.

    ``var_f`` is the pair (east, north) of per-frame variance components (arcsec² on the
    sky). ``estimate_f``: ``"isotropic"`` (or True) maximises the profile restricted
    likelihood over one λ = var_f / var_s ≥ 0 shared by both directions (bounded Brent
    search in log λ plus the boundary λ = 0); ``"directional"`` over (λ_east, λ_north), a
    bounded Nelder–Mead search in log λ started at the isotropic optimum, with the boundaries
    λ_east = 0 and λ_north = 0 (each a Brent search) and λ = 0. Otherwise var_f is held and
    var_s (if ``estimate_s``) is the REML value, i.e. the reduced χ² of the weighted fit.
    ``"auto"``: both, and the directional pair only when the likelihood-ratio statistic
    2·(l_directional − l_isotropic) exceeds :data:`LR_DIRECTIONAL` (χ²₁ at 95 %).
    ``estimate_floor``: also maximise over τ = floor² ≥ 0 (px², added in quadrature to every
    given σ before the common scale var_s), an outer Brent search with the boundary τ = 0.
    Returns (var_s, var_f pair, floor², {"model": the per-frame model used, "lr": the
    likelihood-ratio statistic}).
    """
    from scipy.optimize import minimize, minimize_scalar

    sig2 = st.sigma * st.sigma
    var_f = _var_pair(var_f)
    choice = {"model": estimate_f or "held", "lr": float("nan")}
    if estimate_f is True:
        estimate_f = "isotropic"
    lo, hi = math.log(lam_scale) - 18.0, math.log(lam_scale) + 10.0

    profiled = {}

    def profile(tau, estimate_f=estimate_f):
        """(loglik, var_s, var_f) maximised over λ at floor² = tau (each (tau, model) once:
        the search's optimum is asked for again after the search)."""
        key = (float(tau), estimate_f)
        if key not in profiled:
            out = _profile(tau, estimate_f)
            profiled[key] = (out, dict(choice))
        out, ch = profiled[key]
        choice.update(ch)
        return out

    def _profile(tau, estimate_f):
        gls = _GLS(jmat, umat, r, np.sqrt(sig2 + tau), active, st.fidx, st.starts, 1.0, 0.0)
        seen = {}

        def at(lam):
            # the optimisers' optimum is evaluated again for its var_s: each λ once
            k = (float(lam), float(lam)) if np.ndim(lam) == 0 else (float(lam[0]),
                                                                    float(lam[1]))
            if k not in seen:
                seen[k] = gls.reml_at(lam)
            return seen[k]

        def brent(make):
            res = minimize_scalar(lambda t: -at(make(math.exp(t)))[0], bounds=(lo, hi),
                                  method="bounded", options={"xatol": 1e-3})
            return math.exp(res.x), -res.fun

        if estimate_f:
            l0, vs0 = at(0.0)
            cands = [(l0, vs0, np.zeros(2))]
            lam_i, _ = brent(lambda v: v)
            l_i, vs_i = at(lam_i)
            cands.append((l_i, vs_i, np.array([lam_i, lam_i])))
            if estimate_f in ("directional", "auto"):
                # log λ from lo (λ ≈ 0: 10⁻⁸ of one star's noise) to hi; the boundaries
                # λ_east = 0, λ_north = 0 are checked at the optimum of the other
                t0 = math.log(max(lam_i, lam_scale * 1e-3))
                res = minimize(lambda t: -at(np.exp(np.clip(t, lo, hi)))[0],
                               np.array([t0, t0]), method="Nelder-Mead",
                               bounds=[(lo, hi), (lo, hi)],
                               options={"xatol": 1e-2, "fatol": 1e-6, "maxiter": 300,
                                        "initial_simplex": np.array(
                                            [[t0, t0], [t0 + 1.5, t0], [t0, t0 + 1.5]])})
                lam_d = np.exp(np.clip(res.x, lo, hi))
                for lam_c in (lam_d, lam_d * [1.0, 0.0], lam_d * [0.0, 1.0]):
                    lc_, vsc = at(lam_c)
                    cands.append((lc_, vsc, lam_c))
            iso = max(cands[:2], key=lambda c: c[0])
            best = max(cands, key=lambda c: c[0])
            lr = 2.0 * (best[0] - iso[0])
            if estimate_f == "auto" and lr <= LR_DIRECTIONAL:
                best = iso
            choice["model"] = ("isotropic" if best is iso else "directional")
            choice["lr"] = lr
            ll, vs, lam = best
            return ll, vs, lam * vs
        if not estimate_s:
            return at(var_f / var_s)[0], var_s, var_f
        vs = var_s
        ll = 0.0
        for _ in range(50):
            ll, nvs = at(var_f / vs)
            done = abs(nvs - vs) <= 1e-8 * vs
            vs = nvs
            if done or not np.any(var_f > 0):
                break
        return ll, vs, var_f

    if not estimate_floor:
        _, vs, vf = profile(floor2)
        return vs, vf, floor2, choice
    med = float(np.median(sig2[active]))
    flo, fhi = math.log(med) - 12.0, math.log(med) + 6.0

    def search(model):
        """(floor², loglik) maximising the profile under the per-frame ``model``."""
        res = minimize_scalar(lambda t: -profile(math.exp(t), model)[0], bounds=(flo, fhi),
                              method="bounded", options={"xatol": 1e-2})
        tau = math.exp(res.x)
        if profile(0.0, model)[0] >= -res.fun:
            tau = 0.0
        return tau

    # the floor is searched with the shared (isotropic) per-frame component, a third of the
    # cost of the directional search at every step; the directional pair is then judged at
    # that floor, and only where it wins is the floor searched again with it
    tau = search("isotropic" if estimate_f in ("auto", "directional") else estimate_f)
    _, vs, vf = profile(tau)
    if estimate_f in ("auto", "directional") and choice["model"] == "directional":
        tau = search(estimate_f)
        _, vs, vf = profile(tau)
    return vs, vf, tau, dict(choice)


@dataclass
class _EngineResult:
    model: CameraModel
    dbeta: np.ndarray
    cov: np.ndarray
    var_s: float
    var_f: np.ndarray          # (east, north) arcsec² on the sky
    r: np.ndarray
    chi2: float
    n_iter: int
    converged: bool
    floor2: float = 0.0
    frame_model: dict = field(default_factory=dict)


def _engine(model, dbeta, stars: _Stars, spec: _Spec, active, var_s, var_f, *,
            estimate_s=True, estimate_f=False, mode="lm", max_iter=50, tol=1e-6,
            floor2=0.0, estimate_floor=False):
    """Iterate the linearised GLS step and the variance components to convergence.

    ``floor2`` (px²) is added to every star's σ² (before the common scale var_s); with
    ``estimate_floor`` it is a third variance component.
    """
    n_obs = 2 * int(active.sum())
    if n_obs <= spec.size:
        raise SolveError(f"{int(active.sum())} star(s) cannot determine {spec.size} parameters")
    damping = 1e-3 if mode == "lm" else 0.0
    # natural scale of λ = var_f / var_s: one star's noise as an arcsec shift on the sky
    lam_scale = (float(np.median(stars.sigma)) * model.scale_arcsec) ** 2
    st_eff = _with_floor(stars, floor2)
    r, fs = _residuals(model, dbeta, stars)
    converged = False
    it = 0
    choice = {"model": estimate_f or "held", "lr": float("nan")}
    for it in range(1, max_iter + 1):  # noqa: B007
        jmat, umat = _jacobian(model, fs, stars, spec)
        # variance components at the linearised solution (fixed Jacobian)
        if estimate_s or estimate_f or estimate_floor:
            var_s, var_f, floor2, choice = _variance_components(
                jmat, umat, r, stars, active, var_s, var_f, estimate_s, estimate_f, lam_scale,
                floor2=floor2, estimate_floor=estimate_floor)
            st_eff = _with_floor(stars, floor2)
        gls = _GLS(jmat, umat, r, st_eff.sigma, active, stars.fidx, stars.starts, var_s, var_f)
        gls.add_prior(_prior_terms(spec, model))
        step = gls.solve()
        cost0 = gls.chi2(r) + _prior_cost(spec, model)
        new_model, new_dbeta = _apply(model, dbeta, spec, step)
        r_new, fs_new = _residuals(new_model, new_dbeta, stars)
        if mode == "lm":
            cost_new = gls.chi2(r_new) + _prior_cost(spec, new_model)
            tries = 0
            while cost_new > cost0 * (1 + 1e-12) and tries < 12:
                damping = max(damping * 10.0, 1e-3)
                step = gls.solve(damping)
                new_model, new_dbeta = _apply(model, dbeta, spec, step)
                r_new, fs_new = _residuals(new_model, new_dbeta, stars)
                cost_new = gls.chi2(r_new) + _prior_cost(spec, new_model)
                tries += 1
            damping = max(damping / 10.0, 0.0)
        model, dbeta, r, fs = new_model, new_dbeta, r_new, fs_new
        sig = np.sqrt(np.diag(gls.covariance()))
        if np.all(np.abs(step) <= tol * np.maximum(sig, 1e-12)) or np.all(np.abs(step) < 1e-12):
            converged = True
            break
    jmat, umat = _jacobian(model, fs, stars, spec)
    gls = _GLS(jmat, umat, r, st_eff.sigma, active, stars.fidx, stars.starts, var_s, var_f)
    gls.add_prior(_prior_terms(spec, model))
    cov = gls.covariance()
    return _EngineResult(model=model, dbeta=dbeta, cov=cov, var_s=var_s,
                         var_f=_var_pair(var_f), r=r, chi2=gls.chi2(r), n_iter=it,
                         converged=converged, floor2=floor2, frame_model=choice)


#: fewest Satterthwaite degrees of freedom the small-sample factor ν/(ν − 2) is taken at
#: (ν = 4: the station variance doubled); fewer would make the factor unbounded
MIN_SATTERTHWAITE_DOF = 4.0


def _small_sample(res: _EngineResult, st: _Stars, spec: _Spec, active, frame_how):
    """The station variance's uncertainty from the estimated per-frame components.

    With C = var_s·diag(σ²) + Σ_k U_k diag(var_east, var_north) U_kᵀ, P the REML projection
    and W = Uᵀ P U (U all frames' shift columns), the REML (expected) information of the
    per-frame components is I_ij = ½ Σ W[q, r]² over the columns q of component i and r of
    component j (one shared component: all columns). A station coordinate's variance
    V = cᵀ N⁻¹ c has ∂V/∂var_i = Σ_q (cᵀ N⁻¹ Jᵀ C⁻¹ u_q)², so Var(V̂) ≈ gᵀ I⁻¹ g and the
    Satterthwaite degrees of freedom are ν = 2 V² / Var(V̂). A pull (fix − truth) / √V̂ is then
    close to Student's t with ν degrees of freedom, whose variance is ν/(ν − 2): the station
    variance is multiplied by that factor (ν taken at least :data:`MIN_SATTERTHWAITE_DOF`),
    so that the stated σ is the scatter of the fix's error, not its large-sample limit. The
    common scale var_s and the floor come from every star (hundreds of degrees of freedom)
    and are taken as known. Returns ``{"dof_lat", "dof_lon", "factor_lat", "factor_lon"}`` or
    None when the information is singular.
    """
    fs = st.frame_state(res.dbeta)
    jmat, umat = _jacobian(res.model, fs, st, spec)
    stf = _with_floor(st, res.floor2)
    gls = _GLS(jmat, umat, res.r, stf.sigma, active, st.fidx, st.starts, res.var_s, res.var_f)
    gls.add_prior(_prior_terms(spec, res.model))
    k = st.n_frames
    ufull = np.zeros((len(st.x), 2, 2 * k))
    for d in range(2):
        ufull[np.arange(len(st.x)), :, 2 * st.fidx + d] = umat[:, :, d]
    ciu = gls.cinv(ufull)                                   # (N, 2, 2K)
    a = np.einsum("nap,naq->pq", jmat, ciu)                 # Jᵀ C⁻¹ U  (P, 2K)
    b = np.einsum("naq,nar->qr", ufull, ciu)                # Uᵀ C⁻¹ U  (2K, 2K)
    try:
        ninv = gls.covariance()
    except SolveError:
        return None
    w = b - a.T @ ninv @ a
    if frame_how == "directional":
        groups = [np.arange(0, 2 * k, 2), np.arange(1, 2 * k, 2)]
    else:
        groups = [np.arange(2 * k)]
    info = np.array([[0.5 * float(np.sum(w[np.ix_(gi, gj)] ** 2)) for gj in groups]
                     for gi in groups])
    try:
        iinv = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(iinv)):
        return None
    out = {}
    cphi = math.cos(math.radians(res.model.lat_deg))
    for coord, name, scale in (("lat", "lat", 1.0), ("lon", "lon", cphi)):
        c = np.zeros(a.shape[0])
        c[spec.names.index(name)] = scale
        nc = ninv @ c
        v = float(c @ nc)
        h = nc @ a                                           # (2K,)
        g = np.array([float(np.sum(h[gi] ** 2)) for gi in groups])
        var_v = float(g @ iinv @ g)
        dof = 2.0 * v * v / var_v if var_v > 0 else math.inf
        out[f"dof_{coord}"] = dof
        nu = max(dof, MIN_SATTERTHWAITE_DOF)
        out[f"factor_{coord}"] = 1.0 if math.isinf(nu) else nu / (nu - 2.0)
    return out


def _inflate_station(cov, spec: _Spec, small) -> np.ndarray:
    """The covariance with the station's rows and columns scaled by √factor (stays PSD)."""
    s = np.ones(cov.shape[0])
    s[spec.names.index("lon")] = math.sqrt(small["factor_lon"])
    s[spec.names.index("lat")] = math.sqrt(small["factor_lat"])
    return cov * s[:, None] * s[None, :]


def _with_floor(stars: _Stars, floor2: float) -> _Stars:
    if not floor2:
        return stars
    return dataclasses.replace(stars, sigma=np.sqrt(stars.sigma**2 + floor2))


# --------------------------------------------------------------------------------------------
# results
# --------------------------------------------------------------------------------------------

@dataclass
class FrameSolution:
    """The result for one frame of a cycle.

    ``lon_deg``/``lat_deg`` and their σ are the station fix of this frame alone (pivot, F,
    θ₀ and distortion held at the cycle values; the per-frame error component included).
    ``sigma_lon_arcsec`` is on the sky (σ_Λ·cos Φ). Pixel quantities in px.
    """

    index: int
    key: object
    rotation_deg: float
    dbeta_arcsec: float
    sigma_dbeta_arcsec: float
    tilt_x_arcsec: float
    tilt_y_arcsec: float
    n_stars: int
    n_rejected: int
    rms_px: float
    lon_deg: float = float("nan")
    lat_deg: float = float("nan")
    sigma_lon_arcsec: float = float("nan")
    sigma_lat_arcsec: float = float("nan")
    time_utc: str | None = None
    file: str | None = None
    excluded: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["frame"] = d.pop("key")
        d["frame"] = d["frame"] if isinstance(d["frame"], str | int) else str(d["frame"])
        return d


@dataclass
class CycleSolution:
    """The compensator's result for one frame or a cycle (see the module docstring).

    Attributes
    ----------
    model : the fitted :class:`CameraModel` (station Λ, Φ; F; θ₀; s; p; pivot; …).
    nominal : the nominal/initial model the error parameters are relative to (its station
        is the initial station; sense and parity as determined).
    frames : one :class:`FrameSolution` per frame, in the order of the frame labels.
    parameters, sigma : the fitted values and their 1σ, keys as in ``fit-stars --json``:
        ``lon_deg``, ``lat_deg``, ``focal_px``, ``focal_mm``, ``theta_deg`` (θ₀), ``xc``,
        ``yc``, ``dbeta_arcsec`` (list per frame), optional ``axis_x_arcsec``,
        ``axis_y_arcsec``, ``k1``, ``k2``; ``parameters`` also has ``parity`` (the sense is
        ``model.sense``).
    covariance, covariance_names : covariance of the fitted parameter vector in the units
        of :data:`GLOBAL_PARAMETERS` (arcsec of angle, px, 1) with Δβ of free frames last.
    residuals : a Table per star (in the caller's order): ``id``, ``frame``, ``x``, ``y``,
        ``x_model``, ``y_model``, ``dx``, ``dy`` (observed − model), ``x_corr``, ``y_corr``
        (compensated: observed minus the fitted error effects, i.e. the image a nominal
        camera at the fitted station would have recorded), ``sigma``, ``weight``,
        ``rejected``, ``lon``, ``lat``.
    rejected : list of dicts (``index``, ``id``, ``frame``, ``x``, ``y``, ``dx``, ``dy``,
        ``norm``) of the rejected stars.
    """

    model: CameraModel
    nominal: CameraModel
    frames: list
    parameters: dict
    sigma: dict
    covariance: np.ndarray
    covariance_names: list
    residuals: Table
    rejected: list
    sigma_scale: float
    frame_sigma_arcsec: float
    frame_sigma_estimated: bool
    floor_px: float
    chi2_reduced: float
    n_stars: int
    n_iter: int
    converged: bool
    mode: str
    dbeta_constraint: str
    pivot_fixed: bool
    notes: list = field(default_factory=list)
    geodetic: tuple | None = None
    error_budget: dict = field(default_factory=dict)
    frame_sigma_east_arcsec: float = 0.0
    frame_sigma_north_arcsec: float = 0.0
    frame_components: str = "isotropic"
    #: the small-sample factor of the station σ (Satterthwaite ν and ν/(ν − 2) per
    #: coordinate) when the per-frame components were estimated; {} otherwise
    small_sample: dict = field(default_factory=dict)
    systematic: dict = field(default_factory=dict)
    excluded: dict = field(default_factory=dict)
    prior_report: list = field(default_factory=list)
    prior_source: dict | None = None   # load_priors' result (source, scale, parity, sense)

    # -- station -----------------------------------------------------------------------------
    @property
    def rms_px(self) -> float:
        """Per-axis RMS of the residuals of the accepted stars (px)."""
        t = self.residuals
        ok = ~np.asarray(t["rejected"])
        return rms_px(np.asarray(t["dx"])[ok], np.asarray(t["dy"])[ok])

    @property
    def station_covariance(self) -> np.ndarray:
        """2×2 covariance of (Λ, Φ) in arcsec² (Λ as a longitude angle)."""
        i = [self.covariance_names.index("lon"), self.covariance_names.index("lat")]
        return self.covariance[np.ix_(i, i)]

    @property
    def sky_covariance(self) -> np.ndarray:
        """Statistical 2×2 covariance of (Φ, Λ·cos Φ) on the sky, arcsec²."""
        c = self.station_covariance
        cphi = math.cos(math.radians(self.model.lat_deg))
        j = np.array([[0.0, 1.0], [cphi, 0.0]])
        return j @ c @ j.T

    @property
    def systematic_covariance(self) -> np.ndarray:
        """2×2 covariance of (Φ, Λ·cos Φ) of the terms common to the cycle, arcsec²."""
        if not self.systematic:
            return np.zeros((2, 2))
        return np.asarray(self.systematic["covariance"]["matrix"], dtype=float)

    @property
    def total_covariance(self) -> np.ndarray:
        """Statistical plus systematic covariance of (Φ, Λ·cos Φ), arcsec²."""
        return self.sky_covariance + self.systematic_covariance

    def station(self) -> dict:
        """``lat_deg``, ``lon_deg``, ``sigma_lat_arcsec``, ``sigma_lon_arcsec`` (the
        statistical σ of the cycle; Λ on the sky, σ_Λ·cos Φ) and the correlation
        ``corr_lat_lon``; the same σ as ``sigma_lat_stat_arcsec``/``sigma_lon_stat_arcsec``,
        the systematic budget's ``…_sys_…``, their quadrature sum ``…_total_…`` and
        ``corr_lat_lon_total``."""
        c = self.sky_covariance
        slat, slon = math.sqrt(c[0, 0]), math.sqrt(c[1, 1])
        cs = self.systematic_covariance
        ct = c + cs
        tlat, tlon = math.sqrt(ct[0, 0]), math.sqrt(ct[1, 1])
        return {"lat_deg": self.model.lat_deg, "lon_deg": float(wrap_lon(self.model.lon_deg)),
                "sigma_lat_arcsec": slat, "sigma_lon_arcsec": slon,
                "corr_lat_lon": float(c[0, 1] / (slon * slat)),
                "sigma_lat_stat_arcsec": slat, "sigma_lon_stat_arcsec": slon,
                "sigma_lat_sys_arcsec": math.sqrt(cs[0, 0]),
                "sigma_lon_sys_arcsec": math.sqrt(cs[1, 1]),
                "sigma_lat_total_arcsec": tlat, "sigma_lon_total_arcsec": tlon,
                "corr_lat_lon_total": float(ct[0, 1] / (tlat * tlon))}

    def dov(self) -> dict | None:
        """Deflection of the vertical ξ = Φ − φ, η = (Λ − λ)·cos φ (arcsec) and their 1σ:
        ``sigma_xi_arcsec``/``sigma_eta_arcsec`` statistical (as ``…_stat_…``), ``…_sys_…``
        the systematic budget, ``…_total_…`` both."""
        if self.geodetic is None:
            return None
        glon, glat = self.geodetic
        st = self.station()
        cphi = math.cos(math.radians(glat))
        k = cphi / math.cos(math.radians(self.model.lat_deg))   # σ_η = σ_Λ·cos φ
        out = {"xi_arcsec": (self.model.lat_deg - glat) * 3600.0,
               "eta_arcsec": float(wrap_lon(self.model.lon_deg - glon)) * 3600.0 * cphi,
               "sigma_xi_arcsec": st["sigma_lat_arcsec"],
               "sigma_eta_arcsec": st["sigma_lon_arcsec"] * k,
               "geodetic_lat_deg": glat, "geodetic_lon_deg": glon}
        for part in ("stat", "sys", "total"):
            out[f"sigma_xi_{part}_arcsec"] = st[f"sigma_lat_{part}_arcsec"]
            out[f"sigma_eta_{part}_arcsec"] = st[f"sigma_lon_{part}_arcsec"] * k
        return out

    def budget_table(self) -> Table:
        """The systematic budget as a Table: ``term``, ``description``, ``value``, ``unit``,
        ``sigma_lat_arcsec``, ``sigma_lon_arcsec`` (on the sky), ``source``; then the rows
        ``systematic``, ``statistical`` and ``total``."""
        st = self.station()
        rows = [(r["term"], r["description"], float(r["value"]), r["unit"],
                 float(r["sigma_lat_arcsec"]), float(r["sigma_lon_arcsec"]), r["source"])
                for r in self.systematic.get("terms", [])]
        for part, what in (("sys", "systematic (quadrature sum of the terms)"),
                           ("stat", "statistical (the cycle fit)"),
                           ("total", "total")):
            rows.append(({"sys": "systematic", "stat": "statistical"}.get(part, part), what,
                         float("nan"), "", st[f"sigma_lat_{part}_arcsec"],
                         st[f"sigma_lon_{part}_arcsec"], ""))
        return Table(rows=rows, names=("term", "description", "value", "unit",
                                       "sigma_lat_arcsec", "sigma_lon_arcsec", "source"),
                     dtype=(str, str, float, str, float, float, str))

    def error_table(self) -> Table:
        """The fitted error parameters against the nominal model, like the paper's Table 5.

        Rows Δβ (RMS over frames of Δβ_k, arcsec), Δθ₀ (arcsec), ΔΛ (arcsec of longitude),
        ΔΦ (arcsec), Δf (mm), Δx′, Δy′ (px, pivot minus nominal pivot).
        """
        m, n0, p, s = self.model, self.nominal, self.parameters, self.sigma
        db = np.asarray(p["dbeta_arcsec"], dtype=float)
        rows = [
            ("dbeta_rms", "Δβ (RMS over frames)", float(np.sqrt(np.mean(db**2))), float("nan"),
             "arcsec"),
            ("dtheta0", "Δθ₀", (m.theta0_deg - n0.theta0_deg) * 3600.0, s["theta_deg"] * 3600,
             "arcsec"),
            ("dlon", "ΔΛ", float(wrap_lon(m.lon_deg - n0.lon_deg)) * 3600.0,
             s["lon_deg"] * 3600.0, "arcsec"),
            ("dlat", "ΔΦ", (m.lat_deg - n0.lat_deg) * 3600.0, s["lat_deg"] * 3600.0, "arcsec"),
            ("dfocal", "Δf", m.focal_mm - n0.focal_mm, s["focal_mm"], "mm"),
            ("dxc", "Δx′", m.xc - n0.xc, s["xc"], "px"),
            ("dyc", "Δy′", m.yc - n0.yc, s["yc"], "px"),
        ]
        return Table(rows=rows, names=("key", "parameter", "value", "sigma", "unit"))

    def to_dict(self) -> dict:
        """A JSON-ready summary (docs/cli.md, ``fit-stars`` and ``fix.json``)."""
        et = self.error_table()
        return {
            "n_stars": self.n_stars,
            "n_frames": len(self.frames),
            "rms_px": self.rms_px,
            "station": self.station(),
            "dov": self.dov(),
            "parameters": self.parameters,
            "sigma": self.sigma,
            "error_parameters": {r["key"]: {"value": float(r["value"]), "sigma": float(r["sigma"]),
                                            "unit": str(r["unit"])} for r in et},
            "frames": [f.to_dict() for f in self.frames],
            "covariance": {"names": self.covariance_names, "units": [
                GLOBAL_PARAMETERS.get(n, "arcsec") for n in self.covariance_names],
                "matrix": self.covariance.tolist()},
            "sigma_scale": self.sigma_scale,
            "frame_sigma_arcsec": self.frame_sigma_arcsec,
            "frame_sigma_east_arcsec": self.frame_sigma_east_arcsec,
            "frame_sigma_north_arcsec": self.frame_sigma_north_arcsec,
            "frame_components": self.frame_components,
            "small_sample": dict(self.small_sample),
            "frame_sigma_estimated": self.frame_sigma_estimated,
            "floor_px": self.floor_px,
            "chi2_reduced": self.chi2_reduced,
            "rotation_sense": self.model.sense,
            "dbeta_constraint": self.dbeta_constraint,
            "pivot_fixed": self.pivot_fixed,
            "mode": self.mode,
            "n_iter": self.n_iter,
            "converged": self.converged,
            "notes": list(self.notes),
            "error_budget": self.error_budget,
            "systematic_budget": self.systematic,
            "excluded": dict(self.excluded),
            "rejected": self.rejected,
            "priors": _prior_block(self.prior_report, self.prior_source),
        }


# --------------------------------------------------------------------------------------------
# the public fits
# --------------------------------------------------------------------------------------------

def _dbeta_map(k: int, constraint: str) -> np.ndarray | None:
    if k < 2:
        return None
    if constraint == "sum":
        t = np.zeros((k, k - 1))
        t[1:, :] = np.eye(k - 1)
        t[0, :] = -1.0
        return t
    if constraint == "first":
        t = np.zeros((k, k - 1))
        t[1:, :] = np.eye(k - 1)
        return t
    raise InputError(f"dbeta_constraint must be 'sum' or 'first', not {constraint!r}")


def _clip(r, stars: _Stars, active, clip):
    """New active mask from 2-D residuals normalised by σ_j and a robust scale."""
    dx = r[:, 0].copy()
    dy = r[:, 1].copy()
    for k in range(stars.n_frames):
        sel = (stars.fidx == k)
        ok = sel & active
        if ok.sum() >= 3:
            dx[sel] -= np.median(dx[ok])
            dy[sel] -= np.median(dy[ok])
    d2 = (dx * dx + dy * dy) / stars.sigma**2
    tau2 = np.median(d2[active]) / (2.0 * math.log(2.0))
    norm = np.sqrt(d2 / max(tau2, 1e-300))
    return norm <= clip, norm


#: parameters that can take a prior (fit_cycle ``priors=``)
PRIOR_PARAMETERS = ("theta0", "focal_px", "xc", "yc", "axis_x", "axis_y", "k1", "k2")


def _check_priors(priors) -> dict:
    if not priors:
        return {}
    out = {}
    for name, pair in dict(priors).items():
        if name not in PRIOR_PARAMETERS:
            raise InputError(f"no prior can be given for {name!r} (known: "
                             f"{', '.join(PRIOR_PARAMETERS)}; the station takes none)")
        try:
            value, sigma = (float(v) for v in pair)
        except (TypeError, ValueError):
            raise InputError(f"prior {name}: expected (value, sigma), not {pair!r}") from None
        if not (math.isfinite(value) and math.isfinite(sigma) and sigma > 0):
            raise InputError(f"prior {name}: value must be finite and sigma positive")
        out[name] = (value, sigma)
    for a, b in (("xc", "yc"), ("axis_x", "axis_y")):
        if (a in out) != (b in out):
            raise InputError(f"priors on {a} and {b} go together")
    return out


def _prior_block(report, source):
    from zenith_astrometry.priors import prior_block

    return prior_block(report, source)


def _prior_report(spec: _Spec, model: CameraModel, cov) -> list:
    """Per prior: the prior, the fitted value, their σ and how far the fit moved it."""
    out = []
    for name, (value, sigma) in (spec.priors or {}).items():
        i = spec.names.index(name)
        got = _param_value(model, name)
        moved = got - value
        if name == "theta0":
            moved = (moved + 648000.0) % 1296000.0 - 648000.0
        post = math.sqrt(max(cov[i, i], 0.0))
        # the prior's residual has variance σ_prior² − σ_post² (the fit includes the prior)
        denom = math.sqrt(max(sigma**2 - post**2, 1e-30 * sigma**2))
        out.append({"parameter": name, "unit": GLOBAL_PARAMETERS[name],
                    "prior": value, "sigma_prior": sigma, "fitted": got, "sigma_fitted": post,
                    "moved": moved, "moved_sigma": moved / denom})
    return out


def _too_few_left(st, counts, what) -> SolveError:
    """The error when rejection leaves frames with too few stars; ``frames`` names them (the
    chain drops those frames and solves the cycle again)."""
    bad = [str(st.frame_keys[i]) for i in np.nonzero(counts < MIN_STARS_PER_FRAME)[0]]
    err = SolveError(f"{what} left frame(s) {', '.join(bad)} with fewer than "
                     f"{MIN_STARS_PER_FRAME} stars: the data are inconsistent")
    err.frames = bad
    return err


def fit_cycle(stars, model0: CameraModel | None = None, *, geodetic=None,
              width=None, height=None, parity=None, sense=None, fix_pivot=None,
              fit_distortion=False, fit_axis=False, dbeta_constraint="sum",
              frame_sigma_arcsec=None, robust=True, clip=4.0, mode="lm",
              max_iter=50, frame_info=None, per_frame=True, floor=None,
              frame_components="auto", budget=None, priors=None) -> CycleSolution:
    """Fit the camera model to the stars of one frame or a cycle; the station fix.

    Parameters
    ----------
    stars : astropy Table (see :func:`stars_from_table`); pixels 0-based, x = column.
    model0 : the nominal camera (station guess, f, pixel size, sensor, pivot, θ₀). Its
        station should lie within the field; None builds one from the data (station: mean
        star direction; F, θ₀ from the similarity fit; sensor size from ``width``/``height``).
    geodetic : (lon_deg, lat_deg) geodetic coordinates for the deflection of the vertical.
    width, height : sensor size (px) when ``model0`` is None.
    parity, sense : ±1 to impose; None (default) determines them from the data.
    fix_pivot : hold the pivot at ``model0``'s (default: only when the frames do not span
        two turntable angles).
    fit_distortion : fit k1, k2 about the principal point (held at ``model0``'s).
    fit_axis : fit the optical-axis offset (cycle only; second-order effect, weakly determined).
    dbeta_constraint : "sum" (Σ Δβ_k = 0) or "first" (Δβ of the first frame = 0).
    frame_sigma_arcsec : the per-frame common error (arcsec on the sky per axis; one number
        or an (east, north) pair); None estimates it (REML) in a cycle of ≥ 4 frames and
        uses the budget's ``frame_sigma_arcsec`` (default 0.3″) for fewer frames.
    frame_components : ``"auto"`` (default: from 6 frames on, one component per direction,
        east–west and north–south; with 4–5 frames one shared), ``"isotropic"`` or
        ``"directional"`` (always one per direction). The likelihood-ratio statistic of the
        pair against one shared component is reported in ``notes``. The station σ carries
        the uncertainty of the estimated components (``small_sample``).
    robust : iterative σ-clipping at ``clip`` × robust scale (2-D residual).
    mode : "lm" (default) or "paper" (see the module docstring).
    frame_info : optional dict frame label -> dict with ``time_utc`` and ``file``.
    per_frame : also compute the station fix of every frame alone.
    priors : the instrument's calibration from earlier cycles as prior constraints: a dict
        parameter name → (value, σ) in the parameter-vector units (``focal_px`` px,
        ``theta0`` arcsec, ``xc``/``yc`` px, ``axis_x``/``axis_y`` arcsec, ``k1``/``k2``;
        :func:`zenith_astrometry.priors.load_priors` reads them from a fix.json or a TOML
        file). Each adds (value − p)²/σ² to the χ²; a prior on a parameter the fit would
        hold (the pivot of one frame, distortion, axis offset) frees it under the prior.
        The station never takes a prior. ``CycleSolution.prior_report`` says how much each
        moved.
    floor : an error floor added in quadrature to every star's σ (px, before the common
        scale): None/0 none (default), a number to hold it, ``"estimate"`` to estimate it as a
        third variance component (REML) — for centroid σ that are too optimistic for the
        brightest stars (PSF, trailing, catalogue errors).
    budget : the instrument file's ``[budget]`` table (dict; keys in
        :data:`zenith_astrometry.budget.BUDGET_KEYS`, docs/frames.md): σ of the terms common
        to the cycle (time offset, Earth orientation, anomalous refraction, tiltmeter scale
        and orientation, catalogue frame), the per-frame error where it cannot be estimated,
        and the prior σ of a held pivot. Missing keys take the defaults of docs/solver.md.

    Returns
    -------
    CycleSolution
    """
    if mode not in ("lm", "paper"):
        raise InputError(f"mode must be 'lm' or 'paper', not {mode!r}")
    st = stars_from_table(stars)
    notes = []
    k = st.n_frames
    counts = np.bincount(st.fidx, minlength=k)
    if np.any(counts < MIN_STARS_PER_FRAME):
        bad = [str(st.frame_keys[i]) for i in np.nonzero(counts < MIN_STARS_PER_FRAME)[0]]
        err = SolveError(f"frame(s) {', '.join(bad)} have fewer than {MIN_STARS_PER_FRAME} "
                         "stars")
        err.frames = bad
        raise err
    if model0 is None:
        if width is None or height is None:
            raise InputError("without a nominal camera model the sensor width and height are "
                             "needed (the pivot defaults to the sensor centre)")
        v = unit_vector(st.lon, st.lat).mean(axis=0)
        lon0, lat0 = vector_to_lonlat(v)
        model0 = CameraModel(lon_deg=float(lon0), lat_deg=float(lat0), width=int(width),
                             height=int(height))
        given_model = False
    else:
        given_model = True
    pivot0 = (model0.xc, model0.yc)
    sim = initial_similarity(st, model0.lon_deg, model0.lat_deg, pivot0, parity=parity,
                             sense=sense)
    notes.append(f"parity p = {sim['parity']:+d}: {sim['parity_how']}")
    s = sim["sense"] if sim["sense"] is not None else model0.sense
    notes.append(f"rotation sense s = {s:+d}: {sim['sense_how']}"
                 + ("" if sim["sense"] is not None else f"; the nominal model's {s:+d} kept"))
    if fix_pivot is None:
        fix_pivot = not sim["distinct_rotations"]
    if fix_pivot:
        why = ("one frame cannot locate it" if k == 1 else
               "the frames span one turntable angle only" if not sim["distinct_rotations"]
               else "requested")
        notes.append(f"pivot fixed at ({model0.xc:.3f}, {model0.yc:.3f}) px ({why}; it trades "
                     "against the station)")
    nominal = model0.replace(parity=sim["parity"], sense=s)
    if given_model:
        # keep the nominal θ₀ unless it disagrees with the data by more than a degree
        dth = (sim["theta0_deg"] - nominal.theta0_deg + 180.0) % 360.0 - 180.0
        if abs(dth) > 1.0:
            notes.append(f"nominal θ₀ replaced by the data's {sim['theta0_deg']:.4f}° "
                         f"(it differed by {dth:.3f}°)")
            nominal = nominal.replace(theta0_deg=sim["theta0_deg"])
        if abs(sim["focal_px"] / nominal.focal_px - 1.0) > 0.02:
            notes.append(f"nominal F replaced by the data's {sim['focal_px']:.2f} px (it was "
                         f"{nominal.focal_px:.2f} px)")
            nominal = nominal.replace(focal_px=sim["focal_px"])
    else:
        nominal = nominal.replace(theta0_deg=sim["theta0_deg"], focal_px=sim["focal_px"])
    start = nominal.replace(theta0_deg=sim["theta0_deg"], focal_px=sim["focal_px"],
                            lon_deg=sim["lon_deg"], lat_deg=sim["lat_deg"])
    if not given_model:
        nominal = nominal.replace(lon_deg=sim["lon_deg"], lat_deg=sim["lat_deg"])

    priors = _check_priors(priors)
    if priors:
        if ({"xc", "yc"} & set(priors)) and fix_pivot:
            fix_pivot = False
            notes.append("pivot fitted under its prior (it would be held otherwise)")
        if {"k1", "k2"} & set(priors):
            fit_distortion = True
    names = ["lon", "lat", "theta0", "focal_px"]
    if not fix_pivot:
        names += ["xc", "yc"]
    axis_prior = bool(priors) and {"axis_x", "axis_y"} <= set(priors)
    if fit_axis or axis_prior:
        if not axis_prior and (k < 2 or fix_pivot):
            raise InputError("the optical-axis offset needs a cycle of several turntable "
                             "angles (or priors on it)")
        names += ["axis_x", "axis_y"]
        fit_axis = True
    if fit_distortion:
        names += ["k1", "k2"]
    tmat = _dbeta_map(k, dbeta_constraint)
    spec = _Spec(names=names, tmat=tmat, priors=priors or None)
    if tmat is not None:
        notes.append("Δβ constraint: " + ("Σ_k Δβ_k = 0 (θ₀ is the mean image rotation offset)"
                                          if dbeta_constraint == "sum"
                                          else "Δβ of the first frame = 0"))
    paper = mode == "paper"
    bcfg = budget_config(budget)
    if frame_components not in ("auto", "isotropic", "directional"):
        raise InputError("frame_components must be 'auto', 'isotropic' or 'directional', not "
                         f"{frame_components!r}")
    if frame_sigma_arcsec is not None:
        try:
            fs_pair = _var_pair(np.asarray(frame_sigma_arcsec, dtype=float))
        except (TypeError, ValueError):
            fs_pair = np.array([np.nan])
        if fs_pair.shape != (2,) or not np.all(np.isfinite(fs_pair)) or np.any(fs_pair < 0):
            raise InputError("frame_sigma_arcsec must be one non-negative number or an "
                             "(east, north) pair")
        var_f, estimate_f, frame_how = fs_pair**2, False, "given"
        notes.append("per-frame error component fixed at "
                     + (f"{fs_pair[0]:.4g} arcsec" if fs_pair[0] == fs_pair[1] else
                        f"{fs_pair[0]:.4g} arcsec east, {fs_pair[1]:.4g} arcsec north"))
    elif paper:
        var_f, estimate_f, frame_how = 0.0, False, "none"
        notes.append("paper mode: no per-frame error component (independent stars)")
    elif k >= 4:
        var_f = None
        if frame_components == "auto":
            # from 6 frames on, one component per direction: a likelihood-ratio choice has
            # little power in a small cycle (8 frames, 0.145″ east–west against 0.07″
            # north–south per frame: the pair chosen in 28 % of rendered cycles), and a shared
            # component for anisotropic errors understates σ_Λ (pull scatter 1.20); the
            # pair's larger uncertainty is carried by the small-sample factor (_small_sample)
            estimate_f = "directional" if k >= MIN_FRAMES_DIRECTIONAL else "isotropic"
        else:
            estimate_f = frame_components
    else:
        fsd = bcfg["frame_sigma_arcsec"]
        var_f, estimate_f, frame_how = fsd**2, False, "budget"
        src = ("the instrument file's [budget] frame_sigma_arcsec"
               if "frame_sigma_arcsec" in bcfg["_given"] else
               "the default of docs/solver.md (≈ 0.3″ per frame, VESTA)")
        notes.append(f"per-frame error component not estimable from {k} frame(s): "
                     f"{fsd:.4g} arcsec from {src} is included in σ "
                     "(give frame_sigma_arcsec to change it)")
    if var_f is None:
        # start at a quarter of the star noise of one star, as an arcsec shift on the sky
        var_f = (0.5 * float(np.median(st.sigma)) * start.scale_arcsec) ** 2

    active = np.ones(len(st.x), dtype=bool)
    dbeta = np.zeros(k)
    if floor is None or floor == 0:
        floor2, estimate_floor = 0.0, False
    elif isinstance(floor, str):
        if floor != "estimate":
            raise InputError(f"floor must be a number (px) or 'estimate', not {floor!r}")
        floor2, estimate_floor = 0.0, not paper
    else:
        floor2, estimate_floor = float(floor) ** 2, False
    res = _engine(start, dbeta, st, spec, active, 1.0, var_f, estimate_s=True,
                  estimate_f=estimate_f, mode=mode, max_iter=max_iter, floor2=floor2,
                  estimate_floor=estimate_floor)
    norm = np.zeros(len(st.x))
    n_rounds = 0
    if robust and not paper:
        _, norm = _clip(res.r, _with_floor(st, res.floor2), active, clip)
        if np.any(norm > clip):
            # a robust start first: Cauchy-weighted iterations (IRLS), so that gross outliers
            # do not drag the solution before the clipping judges the stars
            for _ in range(8):
                wts = 1.0 / (1.0 + (norm / 2.385) ** 2)
                stf = _with_floor(st, res.floor2)
                stw = dataclasses.replace(st, sigma=stf.sigma / np.sqrt(wts))
                f2 = res.floor2
                res = _engine(res.model, res.dbeta, stw, spec, active, res.var_s, 0.0,
                              estimate_s=True, estimate_f=False, mode=mode, max_iter=10,
                              tol=1e-3)
                res.floor2 = f2
                _, new_norm = _clip(res.r, stf, active, clip)
                if np.allclose(new_norm > clip, norm > clip) and np.max(
                        np.abs(new_norm - norm)) < 0.01 * clip:
                    norm = new_norm
                    break
                norm = new_norm
            active = norm <= clip
            counts = np.bincount(st.fidx[active], minlength=k)
            if np.any(counts < MIN_STARS_PER_FRAME):
                raise _too_few_left(st, counts, "outlier rejection")
            res = _engine(res.model, res.dbeta, st, spec, active, res.var_s, var_f,
                          estimate_s=True, estimate_f=estimate_f, mode=mode, max_iter=max_iter,
                          floor2=res.floor2, estimate_floor=estimate_floor)
        for n_rounds in range(1, 21):  # noqa: B007
            new_active, norm = _clip(res.r, _with_floor(st, res.floor2), active, clip)
            counts = np.bincount(st.fidx[new_active], minlength=k)
            if np.any(counts < MIN_STARS_PER_FRAME):
                raise _too_few_left(st, counts, "σ-clipping")
            if np.array_equal(new_active, active):
                break
            active = new_active
            res = _engine(res.model, res.dbeta, st, spec, active, res.var_s,
                          np.maximum(res.var_f, 1e-8) if estimate_f else res.var_f,
                          estimate_s=True, estimate_f=estimate_f, mode=mode,
                          max_iter=max_iter, floor2=res.floor2, estimate_floor=estimate_floor)
    if estimate_f:
        frame_how = res.frame_model.get("model", estimate_f)
        lr = res.frame_model.get("lr", float("nan"))
        why = ("" if not math.isfinite(lr) else
               f"; likelihood ratio against one shared component 2Δl = {lr:.3g}"
               + ("" if estimate_f != "auto" else
                  f", {'above' if frame_how == 'directional' else 'not above'} "
                  f"{LR_DIRECTIONAL:.2f} (χ²₁, 95 %)"))
        if frame_how == "directional":
            notes.append("per-frame error components estimated by direction (REML): σ_f = "
                         f"{math.sqrt(res.var_f[0]):.4g} arcsec east–west, "
                         f"{math.sqrt(res.var_f[1]):.4g} arcsec north–south" + why)
        else:
            notes.append("per-frame error component estimated (REML), the same in both "
                         f"directions ({k} frames): σ_f = {math.sqrt(res.var_f[0]):.4g} "
                         "arcsec" + why)
    if estimate_floor:
        notes.append(f"error floor estimated (REML): {math.sqrt(res.floor2):.4g} px added in "
                     "quadrature to the given σ (before the common scale)")
    elif floor2:
        notes.append(f"error floor {math.sqrt(floor2):.4g} px added in quadrature to the "
                     "given σ")
    if not res.converged:
        notes.append(f"the iteration did not converge in {max_iter} steps")
    pivot_prior = None
    if fix_pivot and not paper:
        pivot_prior = bcfg["pivot_sigma_px"]
        if pivot_prior > 0:
            gp = _response(res, st, spec, active, _pivot_shift(res, st), station_only=False)
            res.cov = res.cov + pivot_prior**2 * (gp @ gp.T)
            g = gp[[spec.names.index("lon"), spec.names.index("lat")]]
            src = ("the instrument file's [budget] pivot_sigma_px"
                   if "pivot_sigma_px" in bcfg["_given"] else "the default of docs/solver.md")
            cphi = math.cos(math.radians(res.model.lat_deg))
            notes.append(f"the held pivot's prior uncertainty ({pivot_prior:.3g} px per axis, "
                         f"{src}) is included in σ: it adds "
                         f"{math.hypot(g[1, 0], g[1, 1]) * pivot_prior:.3g}″ to Φ and "
                         f"{math.hypot(g[0, 0], g[0, 1]) * pivot_prior * cphi:.3g}″ to Λ·cos Φ "
                         "(one frame cannot locate the pivot)")
    small = None
    if estimate_f and not paper:
        small = _small_sample(res, st, spec, active, frame_how)
        if small is not None:
            res.cov = _inflate_station(res.cov, spec, small)
            notes.append(
                "the per-frame components are estimated from "
                f"{k} frames: the station σ includes their uncertainty (Satterthwaite "
                f"degrees of freedom {small['dof_lat']:.3g} for Φ, {small['dof_lon']:.3g} for "
                f"Λ; variance × ν/(ν − 2) = {small['factor_lat']:.3g} / "
                f"{small['factor_lon']:.3g})")
    systematic = _systematic_budget(res, st, spec, active, bcfg, frame_info, pivot_prior)
    sol = _assemble(res, st, spec, nominal, active, norm, notes, geodetic=geodetic,
                    mode=mode, dbeta_constraint=dbeta_constraint, pivot_fixed=fix_pivot,
                    estimate_f=estimate_f, frame_info=frame_info, per_frame=per_frame,
                    fit_distortion=fit_distortion, fit_axis=fit_axis)
    sol.systematic = systematic
    sol.frame_components = frame_how
    sol.small_sample = small or {}
    if spec.priors:
        sol.prior_report = _prior_report(spec, res.model, res.cov)
        notes.append("priors (value ± σ → fitted ± σ): " + "; ".join(
            f"{p['parameter']} {p['prior']:.6g} ± {p['sigma_prior']:.3g} → {p['fitted']:.6g} "
            f"± {p['sigma_fitted']:.3g} {p['unit']} (moved {p['moved_sigma']:+.2f}σ)"
            for p in sol.prior_report))
    # carry the catalogue columns through (for ZA_STARS): input order is kept
    src = stars if isinstance(stars, Table) else Table(stars)
    for name in CARRIED_COLUMNS:
        if name in src.colnames and name not in sol.residuals.colnames:
            sol.residuals[name] = src[name]
    return sol


def fit_frame(stars, model0: CameraModel | None = None, **kwargs) -> CycleSolution:
    """Fit one frame (all stars belong to it; the pivot is held, see :func:`fit_cycle`)."""
    t = stars if isinstance(stars, Table) else Table(stars)
    if "frame" in t.colnames and len(np.unique(np.asarray(t["frame"]))) > 1:
        raise InputError("fit_frame takes the stars of one frame; use fit_cycle for a cycle")
    return fit_cycle(t, model0, **kwargs)


def _assemble(res: _EngineResult, st: _Stars, spec: _Spec, nominal, active, norm, notes, *,
              geodetic, mode, dbeta_constraint, pivot_fixed, estimate_f, frame_info,
              per_frame, fit_distortion, fit_axis):
    model = res.model
    cov = res.cov
    k = st.n_frames
    cnames = list(spec.names) + [f"dbeta_{st.frame_keys[i]}" for i in range(1, k)
                                 if spec.n_dbeta]
    if spec.n_dbeta:
        cnames = list(spec.names) + [f"dbeta[{i}]" for i in range(1, k)]
    sig = np.sqrt(np.diag(cov))
    sd = dict(zip(spec.names, sig[: len(spec.names)]))
    # Δβ per frame and its σ through the constraint map
    if spec.n_dbeta:
        ng = len(spec.names)
        cdb = spec.tmat @ cov[ng:, ng:] @ spec.tmat.T
        sdb = np.sqrt(np.maximum(np.diag(cdb), 0.0))
    else:
        sdb = np.zeros(k)
    fpx_to_mm = model.pixel_um / 1000.0
    params = {
        "lon_deg": float(wrap_lon(model.lon_deg)), "lat_deg": model.lat_deg,
        "focal_px": model.focal_px, "focal_mm": model.focal_mm,
        "theta_deg": float(wrap_lon(model.theta0_deg)), "parity": model.parity,
        "xc": model.xc, "yc": model.yc,
        "dbeta_arcsec": [float(v) for v in res.dbeta],
    }
    sigma = {
        "lon_deg": sd["lon"] / 3600.0, "lat_deg": sd["lat"] / 3600.0,
        "focal_px": sd["focal_px"], "focal_mm": sd["focal_px"] * fpx_to_mm,
        "theta_deg": sd["theta0"] / 3600.0,
        "xc": sd.get("xc", 0.0), "yc": sd.get("yc", 0.0),
        "dbeta_arcsec": [float(v) for v in sdb],
    }
    if fit_axis:
        params["axis_x_arcsec"], params["axis_y_arcsec"] = model.axis_x_arcsec, model.axis_y_arcsec
        sigma["axis_x_arcsec"], sigma["axis_y_arcsec"] = sd["axis_x"], sd["axis_y"]
    if fit_distortion:
        params["k1"], params["k2"] = model.k1, model.k2
        sigma["k1"], sigma["k2"] = sd["k1"], sd["k2"]

    # residuals and compensation
    r = res.r
    fs = st.frame_state(res.dbeta)
    xm, ym = st.x - r[:, 0], st.y - r[:, 1]
    ideal = nominal.replace(lon_deg=model.lon_deg, lat_deg=model.lat_deg)
    xi_, yi_ = ideal.project(st.lon, st.lat, FrameState(rotation_deg=st.rotation[st.fidx]))
    # corrected = observed − (fitted model − ideal model): observed minus the error effects
    x_corr = st.x - (xm - xi_)
    y_corr = st.y - (ym - yi_)
    del fs
    inv = np.empty_like(st.order)
    inv[st.order] = np.arange(len(st.order))
    keys = np.array([str(v) for v in st.frame_keys])
    tab = Table()
    tab["id"] = st.ids[inv]
    tab["frame"] = keys[st.fidx][inv]
    tab["x"] = st.x[inv]
    tab["y"] = st.y[inv]
    tab["lon"] = st.lon[inv]
    tab["lat"] = st.lat[inv]
    tab["x_model"] = xm[inv]
    tab["y_model"] = ym[inv]
    tab["dx"] = r[inv, 0]
    tab["dy"] = r[inv, 1]
    tab["x_corr"] = x_corr[inv]
    tab["y_corr"] = y_corr[inv]
    tab["sigma"] = st.sigma[inv]
    tab["weight"] = (np.where(active, 1.0 / (res.var_s * (st.sigma**2 + res.floor2)),
                              0.0))[inv]
    tab["rejected"] = (~active)[inv]
    tab["norm_residual"] = norm[inv]
    for c in ("x", "y", "x_model", "y_model", "dx", "dy", "x_corr", "y_corr", "sigma"):
        tab[c].unit = "pix"
    tab["lon"].unit = tab["lat"].unit = "deg"
    rejected = []
    for i in np.nonzero(~active)[0]:
        rejected.append({"index": int(st.order[i]), "id": str(st.ids[i]),
                         "frame": str(keys[st.fidx[i]]), "x": float(st.x[i]),
                         "y": float(st.y[i]), "dx": float(r[i, 0]), "dy": float(r[i, 1]),
                         "norm": float(norm[i])})
    rejected.sort(key=lambda d: d["index"])

    frames = []
    info = frame_info or {}
    for i in range(k):
        sel = st.fidx == i
        ok = sel & active
        fi = info.get(st.frame_keys[i], {}) if isinstance(info, dict) else {}
        frames.append(FrameSolution(
            index=i, key=st.frame_keys[i], rotation_deg=float(st.rotation[i]),
            dbeta_arcsec=float(res.dbeta[i]), sigma_dbeta_arcsec=float(sdb[i]),
            tilt_x_arcsec=float(st.tilt_x[i]), tilt_y_arcsec=float(st.tilt_y[i]),
            n_stars=int(ok.sum()), n_rejected=int((sel & ~active).sum()),
            rms_px=rms_px(r[ok, 0], r[ok, 1]), time_utc=fi.get("time_utc"),
            file=fi.get("file"), excluded=_counts(fi.get("excluded"))))
    excluded = {}
    for fr in frames:
        for name, n in fr.excluded.items():
            excluded[name] = excluded.get(name, 0) + n
    if per_frame and k > 1:
        _per_frame_fixes(res, st, frames, active)
    elif k == 1:
        c = cov[:2, :2]
        frames[0].lon_deg = float(wrap_lon(model.lon_deg))
        frames[0].lat_deg = model.lat_deg
        frames[0].sigma_lon_arcsec = math.sqrt(c[0, 0]) * math.cos(math.radians(model.lat_deg))
        frames[0].sigma_lat_arcsec = math.sqrt(c[1, 1])
    dof = 2 * int(active.sum()) - spec.size
    budget = _error_budget(res, st, spec, active)
    return CycleSolution(
        model=model, nominal=nominal, frames=frames, parameters=params, sigma=sigma,
        covariance=cov, covariance_names=cnames, residuals=tab, rejected=rejected,
        sigma_scale=math.sqrt(res.var_s), frame_sigma_arcsec=math.sqrt(np.mean(res.var_f)),
        frame_sigma_east_arcsec=math.sqrt(res.var_f[0]),
        frame_sigma_north_arcsec=math.sqrt(res.var_f[1]), excluded=excluded,
        floor_px=math.sqrt(res.floor2),
        frame_sigma_estimated=estimate_f, chi2_reduced=res.chi2 / max(dof, 1),
        n_stars=int(active.sum()), n_iter=res.n_iter, converged=res.converged, mode=mode,
        dbeta_constraint=dbeta_constraint if k > 1 else "none (one frame)",
        pivot_fixed=bool(pivot_fixed), notes=notes, error_budget=budget,
        geodetic=None if geodetic is None else (float(geodetic[0]), float(geodetic[1])))


def _error_budget(res: _EngineResult, st: _Stars, spec: _Spec, active) -> dict:
    """Predicted versus achieved σ of the station (arcsec; Λ on the sky).

    ``predicted``: from the given centroid σ alone, independent stars (what the centroid
    errors promise); ``stars``: with the estimated σ scale and floor but no per-frame
    component; ``achieved``: the final covariance (all variance components).
    """
    jmat, umat = _jacobian(res.model, st.frame_state(res.dbeta), st, spec)
    cphi = math.cos(math.radians(res.model.lat_deg))
    out = {}
    for name, sig, vs, vf in (("predicted", st.sigma, 1.0, 0.0),
                              ("stars", np.sqrt(st.sigma**2 + res.floor2), res.var_s, 0.0)):
        try:
            c = _GLS(jmat, umat, res.r, sig, active, st.fidx, st.starts, vs, vf).covariance()
        except SolveError:
            continue
        out[name] = {"sigma_lat_arcsec": math.sqrt(c[1, 1]),
                     "sigma_lon_arcsec": math.sqrt(c[0, 0]) * cphi}
    out["achieved"] = {"sigma_lat_arcsec": math.sqrt(res.cov[1, 1]),
                       "sigma_lon_arcsec": math.sqrt(res.cov[0, 0]) * cphi}
    return out


def _response(res: _EngineResult, st: _Stars, spec: _Spec, active, dr,
              station_only=True) -> np.ndarray:
    """Change of the station (Λ, Φ in arcsec of angle) per unit of m perturbations.

    ``dr`` (N, 2, m): the change of the modelled pixel positions of every star for a unit
    change of each of m quantities the fit holds (pivot, tiltmeter readings); the fitted
    parameters then move by −(Jᵀ C⁻¹ J)⁻¹ Jᵀ C⁻¹ dr (the sign is irrelevant for a σ).
    Returns (2, m), or (P, m) for all fitted parameters when not ``station_only``.
    """
    jmat, umat = _jacobian(res.model, st.frame_state(res.dbeta), st, spec)
    gls = _GLS(jmat, umat, res.r, _with_floor(st, res.floor2).sigma, active, st.fidx,
               st.starts, res.var_s, res.var_f)
    b = np.einsum("nap,naq->pq", jmat, gls.cinv(dr))
    g = gls.covariance() @ b
    if not station_only:
        return g
    return g[[spec.names.index("lon"), spec.names.index("lat")]]


def _pivot_shift(res: _EngineResult, st: _Stars) -> np.ndarray:
    """(N, 2, 2) image change per px of pivot x and y."""
    jac = res.model.jacobian(st.lon, st.lat, st.frame_state(res.dbeta), parameters=["xc", "yc"])
    return np.stack([np.stack(jac["xc"], axis=1), np.stack(jac["yc"], axis=1)], axis=2)


def _tilt_shifts(res: _EngineResult, st: _Stars) -> np.ndarray:
    """(N, 2, 2) image change for a relative scale error (per unit) and an orientation error
    (per radian) of the tiltmeter readings."""
    jac = res.model.jacobian(st.lon, st.lat, st.frame_state(res.dbeta),
                             parameters=["tilt_x", "tilt_y"])
    jx = np.stack(jac["tilt_x"], axis=1)    # px per rad
    jy = np.stack(jac["tilt_y"], axis=1)
    tx = (st.tilt_x[st.fidx] * ARCSEC)[:, None]
    ty = (st.tilt_y[st.fidx] * ARCSEC)[:, None]
    scale = jx * tx + jy * ty
    rotation = -jx * ty + jy * tx
    return np.stack([scale, rotation], axis=2)


def _systematic_budget(res: _EngineResult, st: _Stars, spec: _Spec, active, bcfg, frame_info,
                       pivot_prior) -> dict:
    """The terms common to the cycle (zenith_astrometry.budget) as a σ of Φ and Λ·cos Φ."""
    from zenith_astrometry.budget import BUDGET_DEFAULTS, shift_terms

    lat = res.model.lat_deg
    cphi = math.cos(math.radians(lat))
    times = None
    if isinstance(frame_info, dict):
        tt = [v.get("time_utc") for v in frame_info.values() if isinstance(v, dict)]
        tt = [t for t in tt if t]
        if tt:
            try:
                from astropy.time import Time

                times = list(np.atleast_1d(Time(tt, scale="utc").mjd))
            except ValueError:
                times = None
    rows = shift_terms(bcfg, lat, times)
    cov = np.zeros((2, 2))                       # (Φ, Λ·cos Φ), arcsec²
    for r in rows:
        cov += np.diag([r["sigma_lat_arcsec"] ** 2, r["sigma_lon_arcsec"] ** 2])
    tilt = np.hypot(st.tilt_x, st.tilt_y)
    if np.any(tilt > 0):
        g = _response(res, st, spec, active, _tilt_shifts(res, st))
        g = (g * np.array([[cphi], [1.0]]))[[1, 0]]     # rows (Φ, Λ·cos Φ), arcsec
        given = bcfg["_given"]
        for j, key, unit, f in ((0, "tilt_scale", "1", 1.0),
                                (1, "tilt_rotation_deg", "deg", math.radians(1.0))):
            sig = bcfg[key]
            v = g[:, j] * sig * f
            cov += np.outer(v, v)
            rows.append({
                "term": key.replace("_deg", ""),
                "description": ("tiltmeter scale × the measured axis tilt" if j == 0 else
                                "tiltmeter orientation × the measured axis tilt"),
                "value": sig, "unit": unit, "sigma_lat_arcsec": abs(float(v[0])),
                "sigma_lon_arcsec": abs(float(v[1])),
                "corr_lat_lon": float(np.sign(v[0] * v[1])) if v[0] * v[1] else 0.0,
                "axis_tilt_arcsec": float(np.hypot(*g[:, 0])),
                "source": ("instrument file [budget]" if key in given
                           else BUDGET_DEFAULTS[key][2])})
    else:
        for key in ("tilt_scale", "tilt_rotation"):
            rows.append({"term": key, "description": "no tiltmeter readings (zero tilt)",
                         "value": 0.0, "unit": "", "sigma_lat_arcsec": 0.0,
                         "sigma_lon_arcsec": 0.0, "corr_lat_lon": 0.0,
                         "source": "no TILTX/TILTY: the axis tilt is not corrected and not "
                                   "in this budget"})
    out = {
        "terms": rows,
        "covariance": {"names": ["lat", "lon_sky"], "unit": "arcsec2", "matrix": cov.tolist()},
        "sigma_lat_arcsec": math.sqrt(cov[0, 0]),
        "sigma_lon_arcsec": math.sqrt(cov[1, 1]),
    }
    if pivot_prior:
        out["pivot_prior_px"] = pivot_prior
        out["pivot_note"] = ("the held pivot's prior uncertainty is part of the statistical "
                             "σ (it is a parameter with a prior), not of this table")
    return out


def _per_frame_fixes(res: _EngineResult, st: _Stars, frames, active):
    """Station fix of each frame alone: Λ, Φ and θ_k free, everything else at the cycle fit."""
    model = res.model
    for i, fr in enumerate(frames):
        sel = np.nonzero(st.fidx == i)[0]
        sub = _Stars(x=st.x[sel], y=st.y[sel], lon=st.lon[sel], lat=st.lat[sel],
                     sigma=np.sqrt(st.sigma[sel] ** 2 + res.floor2),
                     fidx=np.zeros(len(sel), dtype=int),
                     order=np.arange(len(sel)), ids=st.ids[sel], frame_keys=[fr.key],
                     rotation=st.rotation[i:i + 1], tilt_x=st.tilt_x[i:i + 1],
                     tilt_y=st.tilt_y[i:i + 1], starts=np.array([0]))
        spec = _Spec(names=["lon", "lat", "theta0"], tmat=None)
        try:
            r1 = _engine(model, res.dbeta[i:i + 1], sub, spec, active[sel], res.var_s, res.var_f,
                         estimate_s=False, estimate_f=False, mode="lm", max_iter=10,
                         tol=1e-3)
        except SolveError:
            continue
        c = r1.cov
        fr.lon_deg = float(wrap_lon(r1.model.lon_deg))
        fr.lat_deg = r1.model.lat_deg
        fr.sigma_lon_arcsec = math.sqrt(c[0, 0]) * math.cos(math.radians(r1.model.lat_deg))
        fr.sigma_lat_arcsec = math.sqrt(c[1, 1])


def compensate(solution: CycleSolution) -> Table:
    """The compensated (ideal) image coordinates of every star (px, 0-based).

    ``x_corr = x − (x_model − x_ideal)``: the observed coordinates minus the fitted error
    effects, where ``x_ideal`` is the image a nominal camera (nominal f, pivot, θ₀, no Δβ, no
    tilt, no axis offset, no distortion) at the fitted station would record.
    """
    return solution.residuals[["id", "frame", "x", "y", "x_corr", "y_corr", "rejected"]]
