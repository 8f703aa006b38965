"""Tiltmeter calibration: scale factor and axis orientation of each tiltmeter from a run.

A zero offset of a tiltmeter turns with the turntable and the cycle fit's pivot absorbs it;
a scale or orientation error does not (design note section 4): with the axis tilt fixed to
the ground, the error is fixed to the ground too and reads as a station shift. One cycle
cannot see it. A **calibration run** can: several cycles between which the rotation axis is
deliberately tilted (or re-levelled), each giving

* from the star images alone, the direction of the rotation axis on the sky, a_c (the
  cycle fitted with the tiltmeter readings set to zero: the pivot is then the image of the
  axis and the fitted "station" is the axis direction), and
* in every frame k, the tiltmeter readings m_k (the instrument file's current corrections
  applied, :class:`zenith_astrometry.frames.Tiltmeter`).

With n the plumb line (the same for the whole run), τ_c = a_c − n the cycle's true axis tilt
(east, north in the tangent plane at n, arcsec) and T_k the map from east/north to the
sensor's +x/+y in frame k (from the fitted image rotation θ_k and parity), the observation
equations (derived in docs/tilt-calibration.md) are

    m_k = G·T_k·τ_c + z + ε_k,       G = [[g_x cos φ_x, g_x sin φ_x], [−g_y sin φ_y, g_y cos φ_y]]
    ô_c = τ_c + (n − n₀) + e_c

with g_x, g_y the tiltmeters' sensitivities and φ_x, φ_y the directions of their sensitive
axes relative to the current instrument file (1 and 0 for a perfect file), z the zero
offsets, ô_c the fitted axis direction's gnomonic coordinates about a reference n₀, ε_k the
reading noise (σ_t per axis, estimated) and e_c the image fit's error (its covariance).
Unknowns: g_x, φ_x, g_y, φ_y, z (2), n (2) and τ_c (2 per cycle), solved by weighted least
squares (Gauss-Newton, re-centred on n until the tangent-plane approximation is exact to
second order), the weights by variance-component estimation (Förstner) of the readings and
of the image fits. At least two different tilts are needed (one cycle cannot separate the
station from the scale).

The result is the instrument file's new ``[tiltmeter]`` table (the current one composed
with the calibration) with the uncertainties of its values, the plumb line of the run, each
cycle's tilt, and the residuals. Angles in degrees unless a name says ``_arcsec``/``_rad``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from zenith_astrometry.camera import (
    ARCSEC,
    CameraModel,
    FrameState,
    enu_matrix,
    gnomonic_standard,
    vector_to_lonlat,
    wrap_lon,
)
from zenith_astrometry.exceptions import InputError, SolveError
from zenith_astrometry.frames import Tiltmeter

__all__ = ["GOAL_ROTATION_DEG", "GOAL_SCALE", "CycleAxis", "TiltCalibration", "budget_table",
           "calibrate", "compose", "cycle_axes", "cycle_axis", "design_sigma", "fragment_toml",
           "goal_report"]

#: names of the calibration parameters, in the order of the covariance matrix
PARAMETERS = ("g_x", "phi_x", "g_y", "phi_y", "zero_x", "zero_y", "station_e", "station_n")
PARAMETER_UNITS = ("1", "rad", "1", "rad", "arcsec", "arcsec", "arcsec", "arcsec")


@dataclass
class CycleAxis:
    """One cycle of a calibration run: the axis direction from the images, the readings.

    Attributes
    ----------
    name : the cycle's label.
    lon_deg, lat_deg : direction of the rotation axis (Earth-fixed, deg): the cycle fitted
        with zero tilt.
    cov_arcsec2 : (2, 2) covariance of that direction, (east on the sky, north) in arcsec².
    sensor_axes : (K, 2, 3) the sensor's +x and +y axes of every frame as Earth-fixed unit
        vectors (rows 0, 1 of the fitted rotation matrix).
    readings : (K, 2) tiltmeter readings (arcsec, the instrument file's current corrections
        applied: the star table's ``tilt_x``, ``tilt_y``).
    frames : the frame labels; ``rotation_deg`` (K,) the turntable angles.
    n_stars, rms_px, sigma_lon_arcsec... : from the cycle fit.
    """

    name: str
    lon_deg: float
    lat_deg: float
    cov_arcsec2: np.ndarray
    sensor_axes: np.ndarray
    readings: np.ndarray
    frames: list
    rotation_deg: np.ndarray
    n_stars: int = 0
    rms_px: float = float("nan")
    frame_sigma_arcsec: float = float("nan")
    frame_sigma_east_arcsec: float = float("nan")
    frame_sigma_north_arcsec: float = float("nan")
    frame_sigma_estimated: bool = False
    parity: int = 1
    sense: int = 1
    notes: list = field(default_factory=list)

    @property
    def n_frames(self) -> int:
        return len(self.frames)


def _zero_tilt(stars):
    from astropy.table import Table

    t = stars.copy(copy_data=True) if isinstance(stars, Table) else Table(stars)
    for c in ("tilt_x", "tilt_y"):
        if c not in t.colnames:
            raise InputError(f"the star table has no {c!r} column: a calibration run needs the "
                             "tiltmeter readings of every frame")
    readings = np.stack([np.asarray(t["tilt_x"], float), np.asarray(t["tilt_y"], float)], 1)
    t["tilt_x"] = 0.0
    t["tilt_y"] = 0.0
    return t, readings


def cycle_axis(stars, model0: CameraModel | None = None, *, name: str = "cycle",
               **fit_kwargs) -> CycleAxis:
    """Fit one cycle of a calibration run with zero tilt: the axis direction, the readings.

    ``stars`` is a solver star table (docs/architecture.md) with ``frame``, ``rotation``,
    ``tilt_x``, ``tilt_y`` (the readings through the current instrument file); ``model0``
    and ``fit_kwargs`` go to :func:`zenith_astrometry.solver.fit_cycle` (the pivot must be
    free: the frames must span several turntable angles).
    """
    from zenith_astrometry.solver import fit_cycle, stars_from_table

    table, _ = _zero_tilt(stars)
    st = stars_from_table(stars)         # per-frame readings, checked constant per frame
    if st.n_frames < 2:
        raise InputError(f"cycle {name}: one frame cannot locate the rotation axis")
    fit_kwargs.setdefault("per_frame", False)
    sol = fit_cycle(table, model0, **fit_kwargs)
    if sol.pivot_fixed:
        raise InputError(f"cycle {name}: the pivot was held fixed (the frames span one "
                         "turntable angle): the axis direction is not measured")
    c = sol.station_covariance
    cphi = math.cos(math.radians(sol.model.lat_deg))
    jac = np.diag([cphi, 1.0])
    plain = sol.model.replace(axis_x_arcsec=0.0, axis_y_arcsec=0.0)
    fs = FrameState(rotation_deg=st.rotation, dbeta_arcsec=np.asarray(
        sol.parameters["dbeta_arcsec"], float))
    mats = plain.rotation_matrix(fs)                      # (K, 3, 3)
    readings = np.stack([st.tilt_x, st.tilt_y], axis=1)
    return CycleAxis(name=str(name), lon_deg=float(wrap_lon(sol.model.lon_deg)),
                     lat_deg=float(sol.model.lat_deg), cov_arcsec2=jac @ c @ jac,
                     sensor_axes=np.asarray(mats)[:, :2, :], readings=readings,
                     frames=list(st.frame_keys), rotation_deg=np.asarray(st.rotation),
                     n_stars=sol.n_stars, rms_px=sol.rms_px,
                     frame_sigma_arcsec=sol.frame_sigma_arcsec,
                     frame_sigma_east_arcsec=sol.frame_sigma_east_arcsec,
                     frame_sigma_north_arcsec=sol.frame_sigma_north_arcsec,
                     frame_sigma_estimated=bool(sol.frame_sigma_estimated),
                     parity=sol.model.parity,
                     sense=sol.model.sense, notes=list(sol.notes))


def cycle_axes(cycles, *, pool: bool = True, **fit_kwargs) -> list[CycleAxis]:
    """The axis directions of a whole run, the per-frame error components pooled.

    ``cycles``: (name, star table, model0) or (name, star table, model0, fit options) per
    cycle. Each cycle is fitted (:func:`cycle_axis`); with ``pool`` (default) and at least
    two cycles whose per-frame error components were estimated, the components (east,
    north) are pooled over the run — the frames' variance weighted by their number, the
    run being one instrument under one sky — and every cycle is fitted again with the
    pooled values held. One cycle's REML estimate rests on a few tens of frame degrees of
    freedom (half that per direction), and an axis covariance scaled by a noisy estimate
    makes the calibration's σ too small by ≈ 5 % (docs/tilt-calibration.md, "Honest σ");
    the pooled estimate rests on the whole run's frames.
    """
    items = []
    for c in cycles:
        name, table, model0, *rest = c
        opts = dict(rest[0]) if rest else {}
        opts.update(fit_kwargs)
        items.append((name, table, model0, opts))
    def fit(n, t, m, **o):
        try:
            return cycle_axis(t, m, name=n, **o)
        except InputError as exc:
            msg = str(exc)
            raise InputError(msg if msg.startswith(f"cycle {n}") else f"{n}: {msg}") from None

    axes = [fit(n, t, m, **o) for n, t, m, o in items]
    est = [a for a in axes if a.frame_sigma_estimated]
    if not pool or len(est) < 2 or any("frame_sigma_arcsec" in o for *_, o in items):
        return axes
    kk = np.array([a.n_frames for a in est], dtype=float)
    ve = float(np.sum(kk * np.array([a.frame_sigma_east_arcsec for a in est]) ** 2) / kk.sum())
    vn = float(np.sum(kk * np.array([a.frame_sigma_north_arcsec for a in est]) ** 2)
               / kk.sum())
    pooled = (math.sqrt(ve), math.sqrt(vn))
    out = []
    for (n, t, m, o), a in zip(items, axes):
        if not a.frame_sigma_estimated:
            out.append(a)
            continue
        b = fit(n, t, m, frame_sigma_arcsec=pooled, **o)
        b.notes.append(f"per-frame error components pooled over the run's {len(est)} cycles: "
                       f"{pooled[0]:.4g}″ east, {pooled[1]:.4g}″ north (this cycle alone: "
                       f"{a.frame_sigma_east_arcsec:.4g}″, {a.frame_sigma_north_arcsec:.4g}″)")
        b.frame_sigma_estimated = True
        out.append(b)
    return out


# --------------------------------------------------------------------------------------------
# the least-squares calibration
# --------------------------------------------------------------------------------------------

def _gmat(p):
    gx, fx, gy, fy = p[:4]
    return np.array([[gx * math.cos(fx), gx * math.sin(fx)],
                     [-gy * math.sin(fy), gy * math.cos(fy)]])


def _unit(lon_deg, lat_deg):
    lo, la = np.radians(lon_deg), np.radians(lat_deg)
    return np.array([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)])


def _offset(n_lonlat, de_arcsec, dn_arcsec):
    """The direction at gnomonic (east, north) offsets (arcsec) from n."""
    m = enu_matrix(*n_lonlat)
    v = m[2] + de_arcsec * ARCSEC * m[0] + dn_arcsec * ARCSEC * m[1]
    lon, lat = vector_to_lonlat(v / np.linalg.norm(v))
    return float(lon), float(lat)


@dataclass
class TiltCalibration:
    """The result of :func:`calibrate` (keys of :meth:`to_dict` in docs/cli.md).

    ``parameters``/``sigma``: g_x, g_y (sensitivities, 1), phi_x_deg, phi_y_deg (axis
    directions relative to the current instrument file), zero_x_arcsec, zero_y_arcsec;
    ``tiltmeter``: the new ``[tiltmeter]`` table (:class:`Tiltmeter`) and
    ``tiltmeter_sigma`` the 1σ of its values; ``station``: the plumb line of the run.
    """

    parameters: dict
    sigma: dict
    covariance: np.ndarray
    tiltmeter: Tiltmeter
    tiltmeter_sigma: dict
    current: Tiltmeter
    station: dict
    cycles: list
    reading_sigma_arcsec: float
    axis_sigma_scale: float
    redundancy: dict
    n_frames: int
    n_iter: int
    notes: list = field(default_factory=list)
    cycle_sigma_arcsec: float = 0.0
    cycle_sigma_estimated: bool = False
    axis_chi2: float = float("nan")
    cycle_test: dict | None = None
    sigma_dof: dict | None = None

    def to_dict(self) -> dict:
        return {
            "n_cycles": len(self.cycles),
            "n_frames": self.n_frames,
            "parameters": self.parameters,
            "sigma": self.sigma,
            "tiltmeter": self.tiltmeter.to_table(),
            "tiltmeter_sigma": self.tiltmeter_sigma,
            "current_tiltmeter": self.current.to_table(),
            "station": self.station,
            "cycles": self.cycles,
            "reading_sigma_arcsec": self.reading_sigma_arcsec,
            "axis_sigma_scale": self.axis_sigma_scale,
            "cycle_sigma_arcsec": self.cycle_sigma_arcsec,
            "cycle_sigma_estimated": self.cycle_sigma_estimated,
            "cycle_sigma_test": self.cycle_test,
            "sigma_dof": self.sigma_dof,
            "redundancy": self.redundancy,
            "covariance": {"names": list(PARAMETERS), "units": list(PARAMETER_UNITS),
                           "matrix": self.covariance.tolist()},
            "n_iter": self.n_iter,
            "goal": self.goal(),
            "notes": list(self.notes),
        }

    def goal(self) -> dict:
        """Whether the calibration reached the goal (:func:`goal_report`)."""
        return goal_report(self)

    def fragment(self) -> str:
        """The instrument-file fragment (TOML) with the new ``[tiltmeter]`` table."""
        return fragment_toml(self)


def compose(current: Tiltmeter, p) -> Tiltmeter:
    """The ``[tiltmeter]`` table after a calibration ``p`` = (g_x, φ_x, g_y, φ_y, z_x, z_y)
    (φ in rad, z in arcsec) measured with ``current`` applied.

    Readings through ``current`` obey m = G·t + z, so the true tilt is
    t = G⁻¹·(M_cur·(raw − zero_cur) − z) = M_new·(raw − zero_new) with M_new = G⁻¹·M_cur and
    zero_new = zero_cur + M_cur⁻¹·z. M_new⁻¹ = diag(1/(sign·scale))·A has the sensitive axes,
    divided by sign·scale, as rows: each row's length is 1/scale, its direction the axis.
    """
    p = np.asarray(p, dtype=float)
    m_cur = current.matrix()
    m_new = np.linalg.solve(_gmat(p), m_cur)
    zero = np.array([current.zero_x_arcsec, current.zero_y_arcsec]) + np.linalg.solve(m_cur,
                                                                                     p[4:6])
    rows = np.linalg.inv(m_new)
    a_cur = current.axes()
    out = {}
    for i, ax in enumerate("xy"):
        sign = current.sign_x if i == 0 else current.sign_y
        row = rows[i]
        scale = 1.0 / float(np.linalg.norm(row))
        a = sign * scale * row
        if a @ a_cur[i] < 0:           # the reading's sign was wrong: flip it
            sign, a = -sign, -a
        if i == 0:
            phi = math.degrees(math.atan2(a[1], a[0]))
        else:
            phi = math.degrees(math.atan2(-a[0], a[1]))
        out[f"sign_{ax}"] = int(sign)
        out[f"scale_{ax}"] = scale
        out[f"rotation_{ax}_deg"] = float(wrap_lon(phi - current.rotation_deg))
    return Tiltmeter(rotation_deg=current.rotation_deg, zero_x_arcsec=float(zero[0]),
                     zero_y_arcsec=float(zero[1]), **out)


def _tiltmeter_sigma(current, p, cov6):
    """1σ of the new table's values by numerical propagation of the parameter covariance."""
    keys = ("scale_x", "scale_y", "rotation_x_deg", "rotation_y_deg", "zero_x_arcsec",
            "zero_y_arcsec")

    def values(q):
        t = compose(current, q)
        return np.array([getattr(t, k) for k in keys])

    steps = np.array([1e-6, 1e-6, 1e-6, 1e-6, 1e-4, 1e-4])
    jac = np.empty((len(keys), 6))
    for j in range(6):
        dq = np.zeros(6)
        dq[j] = steps[j]
        jac[:, j] = (values(p + dq) - values(p - dq)) / (2 * steps[j])
    c = jac @ cov6 @ jac.T
    return {k: float(math.sqrt(max(c[i, i], 0.0))) for i, k in enumerate(keys)}


def calibrate(cycles: list[CycleAxis], current: Tiltmeter | None = None, *,
              reading_sigma_arcsec: float | None = None,
              cycle_sigma_arcsec: float | None = None, estimate_axis_scale: bool = False,
              max_iter: int = 50) -> TiltCalibration:
    """Estimate the tiltmeters' scale factors, orientations and zero offsets from a run.

    Parameters
    ----------
    cycles : the run's cycles (:func:`cycle_axes`), at least two with different tilts.
    current : the instrument file's ``[tiltmeter]`` table the readings were corrected with
        (default: none, the readings as they are).
    reading_sigma_arcsec : the tiltmeter noise per reading (arcsec); None estimates it.
    cycle_sigma_arcsec : σ (arcsec, per axis on the sky) of an error common to all frames
        of a cycle and independent between cycles — anomalous refraction common to the
        cycle, a station that wanders during the run — which no cycle fit sees (its pivot
        and station absorb it) and which adds to every axis direction. None (default)
        estimates it from the run when the run shows it: the axis directions' χ² without
        it above its 84 % quantile (:data:`CYCLE_TEST_LEVEL`); then REML (≥ 0), and every σ
        widened for the uncertainty of that estimate (Satterthwaite degrees of freedom ν,
        σ·√(ν/(ν − 2)): a σ estimated from a run's few cycles makes the errors t-distributed;
        docs/tilt-calibration.md, "Honest σ"). A number holds it.
    estimate_axis_scale : also estimate a factor on the image fits' covariances
        (multiplicative variance component; off by default: with a run's few cycles it
        adds the noise of a few-degree-of-freedom estimate to σ, docs/tilt-calibration.md).

    Returns
    -------
    TiltCalibration
    """
    if cycle_sigma_arcsec is None:
        return _calibrate_tested(cycles, current, reading_sigma_arcsec=reading_sigma_arcsec,
                                 estimate_axis_scale=estimate_axis_scale, max_iter=max_iter)
    return _calibrate(cycles, current, reading_sigma_arcsec=reading_sigma_arcsec,
                      cycle_sigma_arcsec=cycle_sigma_arcsec,
                      estimate_axis_scale=estimate_axis_scale, max_iter=max_iter)


#: significance level of the test for an error common to a cycle (:func:`calibrate`): with
#: it, a run without such an error keeps pull scatter 0.92–0.98 and one with 0.04″ 1.07–1.10
#: (docs/tilt-calibration.md, "Honest σ")
CYCLE_TEST_LEVEL = 0.16


def _calibrate_tested(cycles, current, **kw):
    """The calibration with the error common to a cycle estimated when the run shows it."""
    from scipy.stats import chi2

    held = _calibrate(cycles, current, cycle_sigma_arcsec=0.0, **kw)
    c2, dof = held.axis_chi2, held.redundancy["axes"]

    def say(note):
        i = next(i for i, n in enumerate(held.notes)
                 if n.startswith("error common to a cycle held at"))
        held.notes[i] = note

    if dof < 1.0:
        say("too little redundancy to test for an error common to a cycle: the axis "
            "directions carry their image fits' σ only")
        held.cycle_sigma_estimated = True
        held.cycle_test = {"chi2": c2, "dof": dof, "threshold": None, "significant": False}
        return held
    thr = float(chi2.ppf(1.0 - CYCLE_TEST_LEVEL, dof))
    test = {"chi2": c2, "dof": dof, "threshold": thr, "significant": bool(c2 > thr)}
    if c2 <= thr:
        say(f"no error common to a cycle shown by the run (axis directions χ² {c2:.3g} "
            f"for {dof:.3g} degrees of freedom, ≤ {thr:.3g}, the "
            f"{100 * (1 - CYCLE_TEST_LEVEL):.0f} % quantile): none added")
        held.cycle_sigma_estimated = True
        held.cycle_test = test
        return held
    cal = _calibrate(cycles, current, cycle_sigma_arcsec=None, **kw)
    cal.cycle_test = test
    return cal


def _calibrate(cycles, current, *, reading_sigma_arcsec=None, cycle_sigma_arcsec=None,
               estimate_axis_scale=False, max_iter=50) -> TiltCalibration:
    current = current or Tiltmeter()
    nc = len(cycles)
    if nc < 2:
        raise InputError("a tiltmeter calibration needs at least two cycles with different "
                         f"axis tilts (got {nc})")
    kk = np.array([c.n_frames for c in cycles])
    nk = int(kk.sum())
    npar = 8 + 2 * nc
    # reference direction: the mean axis direction
    v = np.mean([_unit(c.lon_deg, c.lat_deg) for c in cycles], axis=0)
    n_ll = tuple(float(x) for x in vector_to_lonlat(v / np.linalg.norm(v)))
    m_all = np.concatenate([c.readings for c in cycles])          # (nk, 2)
    if not np.all(np.isfinite(m_all)):
        raise InputError("non-finite tiltmeter readings in the calibration run")
    cidx = np.repeat(np.arange(nc), kk)

    def geometry(n_ll):
        enu = enu_matrix(*n_ll)
        tk = np.concatenate([np.einsum("kai,bi->kab", c.sensor_axes, enu[:2])
                             for c in cycles])                    # (nk, 2, 2)
        obs = np.array([np.array(gnomonic_standard(c.lon_deg, c.lat_deg, *n_ll)) / ARCSEC
                        for c in cycles])                         # (nc, 2) arcsec
        return tk, obs

    tk, obs = geometry(n_ll)
    # start: G = I, z = mean reading, τ_c = mean of T_kᵀ (m − z) per cycle
    p = np.zeros(npar)
    p[0], p[2] = 1.0, 1.0
    p[4:6] = m_all.mean(axis=0)
    for c in range(nc):
        sel = cidx == c
        p[8 + 2 * c: 10 + 2 * c] = np.mean(np.einsum("kba,kb->ka", tk[sel],
                                                     m_all[sel] - p[4:6]), axis=0)
    p[6:8] = np.mean(obs - p[8:].reshape(nc, 2), axis=0)
    cov_o = np.array([c.cov_arcsec2 for c in cycles])
    if np.any(~np.isfinite(cov_o)) or np.any(np.linalg.det(cov_o) <= 0):
        raise InputError("a cycle of the run has no valid axis covariance")
    var_m = (float(reading_sigma_arcsec) ** 2 if reading_sigma_arcsec is not None
             else max(float(np.median(np.sqrt(cov_o[:, [0, 1], [0, 1]]))), 0.01) ** 2)
    var_o = 1.0
    estimate_c = cycle_sigma_arcsec is None
    if not estimate_c and not (float(cycle_sigma_arcsec) >= 0):
        raise InputError("cycle_sigma_arcsec must be a non-negative number (arcsec)")
    var_c = 0.0 if estimate_c else float(cycle_sigma_arcsec) ** 2
    notes = []

    def axis_weights(var_o, var_c):
        return np.linalg.inv(cov_o * var_o + var_c * np.eye(2))     # (nc, 2, 2)

    def model(p, tk):
        g = _gmat(p)
        tau = p[8:].reshape(nc, 2)[cidx]                         # (nk, 2)
        t = np.einsum("kab,kb->ka", tk, tau)                      # sensor-frame tilt
        mm = t @ g.T + p[4:6]
        oo = p[8:].reshape(nc, 2) + p[6:8]
        return mm, oo, t

    def design(p, tk):
        gx, fx, gy, fy = p[:4]
        _, _, t = model(p, tk)
        jm = np.zeros((nk, 2, npar))
        ax = np.array([math.cos(fx), math.sin(fx)])
        ay = np.array([-math.sin(fy), math.cos(fy)])
        jm[:, 0, 0] = t @ ax
        jm[:, 0, 1] = gx * (t @ np.array([-math.sin(fx), math.cos(fx)]))
        jm[:, 1, 2] = t @ ay
        jm[:, 1, 3] = gy * (t @ np.array([-math.cos(fy), -math.sin(fy)]))
        jm[:, 0, 4] = 1.0
        jm[:, 1, 5] = 1.0
        gt = np.einsum("ab,kbc->kac", _gmat(p), tk)               # ∂m/∂τ_c
        for c in range(nc):
            sel = cidx == c
            jm[sel, :, 8 + 2 * c: 10 + 2 * c] = gt[sel]
        jo = np.zeros((nc, 2, npar))
        jo[:, 0, 6] = jo[:, 1, 7] = 1.0
        for c in range(nc):
            jo[c, :, 8 + 2 * c: 10 + 2 * c] = np.eye(2)
        return jm, jo

    it = 0
    converged = False
    for it in range(1, max_iter + 1):  # noqa: B007
        mm, oo, _ = model(p, tk)
        rm = m_all - mm
        ro = obs - oo
        jm, jo = design(p, tk)
        wo = axis_weights(var_o, var_c)
        jm2 = jm.reshape(2 * nk, npar)
        nmat = jm2.T @ jm2 / var_m + np.einsum("cai,cab,cbj->ij", jo, wo, jo)
        bvec = jm2.T @ rm.reshape(-1) / var_m + np.einsum("cai,cab,cb->i", jo, wo, ro)
        d = np.sqrt(np.diag(nmat))
        ns = nmat / d[:, None] / d[None, :]
        cond = np.linalg.cond(ns)
        if not np.isfinite(cond) or cond > 1e12:
            raise SolveError("the calibration run cannot separate the tiltmeter scale and "
                             "orientation from the station: the cycles need different axis "
                             f"tilts (condition number {cond:.2g})")
        cov = np.linalg.inv(ns) / d[:, None] / d[None, :]
        step = cov @ bvec
        p = p + step
        # variance components (Förstner): redundancy of each group
        mm, oo, _ = model(p, tk)
        rm = m_all - mm
        ro = obs - oo
        nm_ = jm2.T @ jm2 / var_m
        red_m = 2 * nk - float(np.trace(cov @ nm_))
        red_o = 2 * nc - float(np.trace(cov @ (nmat - nm_)))
        chi_m = float(np.sum(rm * rm)) / var_m
        chi_o = float(np.einsum("ca,cab,cb->", ro, wo, ro))
        new_var_m = var_m
        if reading_sigma_arcsec is None and red_m > 0.5:
            new_var_m = var_m * chi_m / red_m
        new_var_o = var_o
        if estimate_axis_scale and red_o >= 2.0:
            new_var_o = var_o * chi_o / red_o
        new_var_c = var_c
        if estimate_c and red_o >= 1.0:
            new_var_c = _cycle_component(var_c, wo, jo, cov, ro)
        # re-centre the tangent plane on the estimated plumb line
        if np.hypot(*p[6:8]) > 1e-7:
            n_ll = _offset(n_ll, p[6], p[7])
            tk, obs = geometry(n_ll)
            p[6:8] = 0.0
        small = np.all(np.abs(step) <= 1e-6 * np.sqrt(np.diag(cov)))
        vc_done = (abs(new_var_m / var_m - 1) < 1e-4 and abs(new_var_o / var_o - 1) < 1e-4
                   and abs(new_var_c - var_c) <= 1e-4 * var_c + 1e-10)
        var_m, var_o, var_c = new_var_m, new_var_o, new_var_c
        if small and vc_done:
            converged = True
            break
    if not converged:
        notes.append(f"the calibration did not converge in {max_iter} iterations")
    # final covariance at the solution
    jm, jo = design(p, tk)
    jm2 = jm.reshape(2 * nk, npar)
    wo = axis_weights(var_o, var_c)
    nmat = jm2.T @ jm2 / var_m + np.einsum("cai,cab,cbj->ij", jo, wo, jo)
    d = np.sqrt(np.diag(nmat))
    cov = np.linalg.inv(nmat / d[:, None] / d[None, :]) / d[:, None] / d[None, :]
    mm, oo, _ = model(p, tk)
    rm = m_all - mm
    ro = obs - oo
    axis_chi2 = float(np.einsum("ca,cab,cb->", ro, wo, ro))
    dof_p = None
    if estimate_c and red_o >= 1.0 and var_c > 0:
        cov, dof_p = _satterthwaite(cov, wo, jo)
    sig = np.sqrt(np.diag(cov))
    cov8 = cov[:8, :8]
    # what moves a station: the mean relative scale error and the mean orientation error
    wsc = np.array([0.5 / p[0], 0.0, 0.5 / p[2], 0.0])
    wrot = np.array([0.0, 0.5, 0.0, 0.5])
    sig_scale = float(math.sqrt(wsc @ cov8[:4, :4] @ wsc))
    sig_rot = float(math.degrees(math.sqrt(wrot @ cov8[:4, :4] @ wrot)))
    new = dataclasses.replace(compose(current, p[:6]), sigma_scale=sig_scale,
                              sigma_rotation_deg=sig_rot)
    tsig = _tiltmeter_sigma(current, p[:6], cov8[:6, :6])
    if reading_sigma_arcsec is None:
        notes.append(f"tiltmeter noise estimated: σ_t = {math.sqrt(var_m):.4g} arcsec per "
                     "reading")
    if estimate_axis_scale and red_o >= 2.0:
        notes.append(f"image-fit covariances scaled by {var_o:.4g} (variance component)")
    if estimate_c and red_o >= 1.0:
        notes.append(f"error common to a cycle (independent between cycles) estimated: "
                     f"{math.sqrt(var_c):.4g} arcsec per axis, added to every axis direction"
                     + ("" if dof_p is None else
                        f"; σ widened for its uncertainty (Satterthwaite ν ≈ "
                        f"{float(np.median(dof_p[:4])):.3g})"))
    elif estimate_c:
        notes.append("too little redundancy to estimate an error common to a cycle: the axis "
                     "directions carry their image fits' σ only")
    else:
        notes.append(f"error common to a cycle held at {math.sqrt(var_c):.4g} arcsec per axis")
    cphi = math.cos(math.radians(n_ll[1]))
    params = {"g_x": float(p[0]), "g_y": float(p[2]), "phi_x_deg": math.degrees(p[1]),
              "phi_y_deg": math.degrees(p[3]), "zero_x_arcsec": float(p[4]),
              "zero_y_arcsec": float(p[5])}
    sigma = {"g_x": float(sig[0]), "g_y": float(sig[2]), "phi_x_deg": math.degrees(sig[1]),
             "phi_y_deg": math.degrees(sig[3]), "zero_x_arcsec": float(sig[4]),
             "zero_y_arcsec": float(sig[5])}
    station = {"lon_deg": float(wrap_lon(n_ll[0])), "lat_deg": float(n_ll[1]),
               "sigma_lon_arcsec": float(sig[6]), "sigma_lat_arcsec": float(sig[7]),
               "corr_lat_lon": float(cov[6, 7] / (sig[6] * sig[7]))}
    del cphi
    out_cycles = []
    for c, cy in enumerate(cycles):
        sel = cidx == c
        te, tn = p[8 + 2 * c: 10 + 2 * c]
        s_e, s_n = sig[8 + 2 * c: 10 + 2 * c]
        r = rm[sel]
        out_cycles.append({
            "name": cy.name, "n_frames": cy.n_frames, "n_stars": cy.n_stars,
            "tilt_east_arcsec": float(te), "tilt_north_arcsec": float(tn),
            "sigma_tilt_east_arcsec": float(s_e), "sigma_tilt_north_arcsec": float(s_n),
            "tilt_arcsec": float(math.hypot(te, tn)),
            "tilt_azimuth_deg": float(math.degrees(math.atan2(te, tn)) % 360.0),
            "axis_lon_deg": cy.lon_deg, "axis_lat_deg": cy.lat_deg,
            "axis_residual_arcsec": [float(x) for x in ro[c]],
            "reading_rms_arcsec": float(np.sqrt(np.mean(r * r))),
            "cycle_rms_px": cy.rms_px, "cycle_frame_sigma_arcsec": cy.frame_sigma_arcsec,
            "axis_sigma_arcsec": float(math.sqrt(max(np.trace(cy.cov_arcsec2), 0.0) / 2.0)),
        })
    tilts = p[8:].reshape(nc, 2)
    spread = np.linalg.svd(tilts - tilts.mean(axis=0), compute_uv=False)
    if nc >= 2 and spread[0] < 10 * math.sqrt(var_m):
        notes.append("the cycles' tilts differ by little more than the tiltmeter noise: the "
                     "scale factors are weakly determined")
    return TiltCalibration(
        parameters=params, sigma=sigma, covariance=cov8, tiltmeter=new,
        tiltmeter_sigma=tsig, current=current, station=station, cycles=out_cycles,
        reading_sigma_arcsec=math.sqrt(var_m), axis_sigma_scale=math.sqrt(var_o),
        cycle_sigma_arcsec=math.sqrt(var_c), cycle_sigma_estimated=bool(estimate_c),
        axis_chi2=axis_chi2,
        sigma_dof=None if dof_p is None else {k: float(v) for k, v in zip(PARAMETERS, dof_p)},
        redundancy={"readings": red_m, "axes": red_o}, n_frames=nk, n_iter=it, notes=notes)


def _cycle_component(var_c, wo, jo, cov, ro):
    """One REML (Fisher-scoring) step for the variance of an error common to a cycle.

    The axis directions' covariance is C_c + s²·I; ``wo`` its inverse per cycle, ``jo`` the
    axis rows of the design, ``cov`` the parameters' covariance, ``ro`` the axis residuals.
    With R the residual projector of the axis block (W − W·A·N⁻¹·Aᵀ·W), the score of s² is
    ½(vᵀW·Wv − tr R) and its information ½ tr(R·R); the step is clipped at s² ≥ 0.
    """
    nc = len(wo)
    w = np.zeros((2 * nc, 2 * nc))
    for c in range(nc):
        w[2 * c:2 * c + 2, 2 * c:2 * c + 2] = wo[c]
    a = jo.reshape(2 * nc, -1)
    wa = w @ a
    r = w - wa @ cov @ wa.T
    wv = w @ ro.reshape(-1)
    info = float(np.sum(r * r))
    if not info > 0:
        return var_c
    return max(0.0, var_c + (float(wv @ wv) - float(np.trace(r))) / info)


def _satterthwaite(cov, wo, jo):
    """The covariance widened for the uncertainty of an estimated error common to a cycle.

    With θ = s_c² estimated by REML, Var(θ̂) = 2 / tr(R·R) (R the axis block's residual
    projector) and ∂cov/∂θ = cov·AᵀW·WA·cov; each parameter's variance σ² then rests on
    ν = 2σ⁴ / ((∂σ²/∂θ)²·Var(θ̂)) degrees of freedom (Satterthwaite) and its error over σ
    follows Student's t with ν: σ·√(ν/(ν − 2)) has the pull scatter 1. Returns the widened
    covariance (correlations kept) and ν per parameter.
    """
    nc = len(wo)
    w = np.zeros((2 * nc, 2 * nc))
    for c in range(nc):
        w[2 * c:2 * c + 2, 2 * c:2 * c + 2] = wo[c]
    wa = w @ jo.reshape(2 * nc, -1)
    r = w - wa @ cov @ wa.T
    var_theta = 2.0 / float(np.sum(r * r))
    dcov = cov @ (wa.T @ wa) @ cov
    d = np.diag(dcov)
    v = np.diag(cov)
    nu = 2.0 * v * v / np.maximum(d * d * var_theta, 1e-300)
    f = np.sqrt(np.where(nu > 3.0, nu / np.maximum(nu - 2.0, 1e-300), 3.0))
    return cov * f[:, None] * f[None, :], nu


# --------------------------------------------------------------------------------------------
# designing a run: the σ a design will give, and the goal
# --------------------------------------------------------------------------------------------

#: the calibration goal of issue 13: each tiltmeter's scale factor to 0.1 % and its axis
#: orientation to 0.05°, met when three times the σ is within it (a run misses by more in
#: fewer than 0.3 % of runs)
GOAL_SCALE = 0.001
GOAL_ROTATION_DEG = 0.05
GOAL_SIGMAS = 3.0


def design_sigma(n_tilted: int, tilt_arcsec: float, *, frames_per_cycle: int = 16,
                 axis_sigma_arcsec: float | None = None, cycle_sigma_arcsec: float | None = None,
                 reading_sigma_arcsec: float = 0.05, budget=None) -> dict:
    """The σ of each tiltmeter's scale factor and orientation a calibration run will give.

    The design rule (docs/tilt-calibration.md, "Designing a run"): C tilted cycles of one
    magnitude T at evenly spaced azimuths (and optionally a levelled cycle), K frames each,

        σ_scale ≈ σ_orientation [rad] ≈ √( (σ_a² + s_c²) / (C·T²) + 2·σ_t² / (C·K·T²) ),

    σ_a the σ (per axis) of a cycle's axis direction from its images, s_c an error common to
    the frames of a cycle (anomalous refraction common to it), σ_t the tiltmeter noise per
    reading. The first term is the regression of the axis directions on the tilts
    (Σ|τ_c|² = C·T²), the second the readings (a tiltmeter sees the tilt's component along
    its axis, Σ over a cycle of cos² = K/2).

    Defaults: σ_a = the ``[budget]`` per-frame error ``frame_sigma_arcsec`` / √K (0.3″/√K:
    conservative; give a typical cycle's σ, e.g. ``sigma_lat_arcsec`` of its fix.json),
    s_c = the ``[budget]`` ``refraction_arcsec`` (0.04″), σ_t 0.05″.

    Returns ``sigma_scale``, ``sigma_rotation_deg``, the goal (``goal_scale``,
    ``goal_rotation_deg``, ``goal_sigmas``), ``meets_goal`` (three σ within both),
    ``required_tilt_arcsec`` (the smallest T meeting it with C cycles) and
    ``required_cycles`` (the fewest C meeting it at T), and the inputs used.
    """
    from zenith_astrometry.budget import budget_config

    c, t, k = int(n_tilted), float(tilt_arcsec), int(frames_per_cycle)
    if c < 2 or not (math.isfinite(t) and t > 0) or k < 2:
        raise InputError("a calibration design needs at least 2 tilted cycles, a positive tilt "
                         "and at least 2 frames per cycle")
    cfg = budget_config(budget)
    sa = (cfg["frame_sigma_arcsec"] / math.sqrt(k) if axis_sigma_arcsec is None
          else float(axis_sigma_arcsec))
    sc = cfg["refraction_arcsec"] if cycle_sigma_arcsec is None else float(cycle_sigma_arcsec)
    st = float(reading_sigma_arcsec)
    if min(sa, sc, st) < 0 or not all(math.isfinite(v) for v in (sa, sc, st)):
        raise InputError("σ of a design must be non-negative numbers")
    per = sa * sa + sc * sc + 2.0 * st * st / k          # arcsec², per tilted cycle
    sig = math.sqrt(per / c) / t
    need = min(GOAL_SCALE, math.radians(GOAL_ROTATION_DEG)) / GOAL_SIGMAS
    return {"n_tilted": c, "tilt_arcsec": t, "frames_per_cycle": k,
            "axis_sigma_arcsec": sa, "cycle_sigma_arcsec": sc, "reading_sigma_arcsec": st,
            "sigma_scale": sig, "sigma_rotation_deg": math.degrees(sig),
            "goal_scale": GOAL_SCALE, "goal_rotation_deg": GOAL_ROTATION_DEG,
            "goal_sigmas": GOAL_SIGMAS,
            "meets_goal": bool(GOAL_SIGMAS * sig <= GOAL_SCALE
                               and GOAL_SIGMAS * math.degrees(sig) <= GOAL_ROTATION_DEG),
            "required_tilt_arcsec": math.sqrt(per / c) / need,
            "required_cycles": math.ceil(per / (need * t) ** 2 - 1e-9)}


def goal_report(cal: TiltCalibration) -> dict:
    """Whether a calibration reached the goal: the achieved σ of each scale factor and
    orientation against :data:`GOAL_SCALE` / :data:`GOAL_ROTATION_DEG` (three σ within), and
    what :func:`design_sigma` predicts for this run's design with the run's own σ_a, s_c, σ_t
    (with the smallest tilt that would have met the goal)."""
    s = cal.tiltmeter_sigma
    three = {k: GOAL_SIGMAS * float(s[k]) for k in ("scale_x", "scale_y", "rotation_x_deg",
                                                   "rotation_y_deg")}
    met = (max(three["scale_x"], three["scale_y"]) <= GOAL_SCALE
           and max(three["rotation_x_deg"], three["rotation_y_deg"]) <= GOAL_ROTATION_DEG)
    tilts = np.array([math.hypot(c["tilt_east_arcsec"], c["tilt_north_arcsec"])
                      for c in cal.cycles])
    tilted = tilts[tilts > 0.1 * max(float(tilts.max()), 1e-9)]
    design = None
    if len(tilted) >= 2:
        # the design's equivalent: C tilts of the RMS magnitude about the run's mean tilt
        tl = np.array([[c["tilt_east_arcsec"], c["tilt_north_arcsec"]] for c in cal.cycles])
        spread = float(np.sqrt(np.sum((tl - tl.mean(axis=0)) ** 2) / len(tilted)))
        sa = float(np.median([c["axis_sigma_arcsec"] for c in cal.cycles]))
        k = round(cal.n_frames / len(cal.cycles))
        design = design_sigma(len(tilted), spread, frames_per_cycle=max(k, 2),
                              axis_sigma_arcsec=sa, cycle_sigma_arcsec=cal.cycle_sigma_arcsec,
                              reading_sigma_arcsec=cal.reading_sigma_arcsec)
    return {"goal_scale": GOAL_SCALE, "goal_rotation_deg": GOAL_ROTATION_DEG,
            "goal_sigmas": GOAL_SIGMAS, "three_sigma": three, "met": bool(met),
            "design": design}


def fragment_toml(cal: TiltCalibration) -> str:
    """The instrument-file fragment: the new ``[tiltmeter]`` table, σ in comments."""
    t = cal.tiltmeter.to_table()
    s = cal.tiltmeter_sigma
    lines = ["# [tiltmeter] from zenith-astrometry calibrate-tilt "
             f"({len(cal.cycles)} cycles, {cal.n_frames} frames); replaces the table of the",
             "# instrument file the readings were corrected with. 1σ in the comments;",
             "# sigma_scale, sigma_rotation_deg: 1σ of the mean scale and orientation (what",
             "# moves a station; the systematic error budget uses them).",
             "[tiltmeter]"]
    for k, v in t.items():
        val = f"{int(v):d}" if k.startswith("sign_") else f"{float(v)!r}"
        com = f"  # ± {s[k]:.3g}" if k in s else ""
        lines.append(f"{k} = {val}{com}")
    return "\n".join(lines) + "\n"



def budget_table(instrument) -> dict:
    """The instrument file's ``[budget]`` table with the tiltmeter terms from its calibration.

    Where ``[tiltmeter]`` states ``sigma_scale`` / ``sigma_rotation_deg`` (written by
    ``calibrate-tilt``) and ``[budget]`` does not set ``tilt_scale`` / ``tilt_rotation_deg``,
    those become the systematic budget's tiltmeter terms (instead of the uncalibrated
    defaults of :mod:`zenith_astrometry.budget`). ``instrument``: a parsed instrument dict.
    """
    cfg = instrument or {}
    out = dict(cfg.get("budget", {}) or {})
    tm = Tiltmeter.from_table(cfg.get("tiltmeter", {}))
    if tm.sigma_scale is not None:
        out.setdefault("tilt_scale", float(tm.sigma_scale))
    if tm.sigma_rotation_deg is not None:
        out.setdefault("tilt_rotation_deg", float(tm.sigma_rotation_deg))
    return out
