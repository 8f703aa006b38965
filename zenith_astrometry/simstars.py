"""Simulated solver star tables with a known truth (no catalogue, no images).

Star directions are made by unprojecting random pixels with a truth
:class:`~zenith_astrometry.camera.CameraModel`, so the table is exactly consistent with
the truth; the observed pixels then carry Gaussian centroid noise and, optionally, a
per-frame common error (a random shift of the frame's apparent zenith direction on the
sky, like anomalous refraction, tiltmeter noise or time-tag jitter). Pixel coordinates are
0-based, x = column. The full image simulator is :mod:`zenith_astrometry.simulate`.
"""

from __future__ import annotations

import math

import numpy as np
from astropy.table import Table

from zenith_astrometry.camera import (
    ARCSEC,
    CameraModel,
    FrameState,
    enu_matrix,
    unit_vector,
    vector_to_lonlat,
)

#: Earth rotation rate against the stars (rad/s)
EARTH_ROTATION_RAD_S = 7.292115146706979e-5

__all__ = ["cycle_rotations", "ground_tilt_readings", "simulate_budget_cycle",
           "simulate_star_table"]


def cycle_rotations(n_positions=8, both_senses=True, start_deg=0.0):
    """Turntable angles (deg) of a cycle: ``n_positions`` symmetric positions clockwise,
    then (``both_senses``) the same positions counter-clockwise, e.g. 8 → 16 frames."""
    cw = start_deg + np.arange(n_positions) * 360.0 / n_positions
    return np.concatenate([cw, cw[::-1]]) if both_senses else cw


def simulate_star_table(truth: CameraModel, rotations, *, n_per_frame=30, sigma_px=0.1,
                        frame_sigma_arcsec=0.0, dbeta_arcsec=None, tilt_arcsec=None,
                        outlier_fraction=0.0, outlier_px=(5.0, 50.0), margin_px=20.0,
                        common=None, tilt_scale_error=0.0, tilt_rotation_error_deg=0.0,
                        seed=None, rng=None) -> Table:
    """A star table for :func:`zenith_astrometry.solver.fit_cycle` with known truth.

    Parameters
    ----------
    truth : the true camera (station, F, θ₀, s, p, pivot, distortion, axis offset).
    rotations : turntable angles β (deg), one per frame.
    n_per_frame : stars per frame.
    sigma_px : centroid noise per axis (px); written as the ``sigma`` column.
    frame_sigma_arcsec : 1σ on the sky of the per-frame common shift of the apparent zenith
        direction (arcsec): one number (per axis) or an (east, north) pair.
    dbeta_arcsec : true Δβ per frame (arcsec), default 0.
    tilt_arcsec : (K, 2) true axis tilt per frame (arcsec, sensor +x / +y); the truth uses
        it, and the readings written to the ``tilt_x``, ``tilt_y`` columns are it with the
        tiltmeter errors below.
    common : errors common to the whole cycle, in the directions the solver is given
        (``lon``, ``lat``): a dict with any of ``time_s`` (a clock or UT1 error: every
        direction turned about the Earth's axis by ω·t), ``pole_arcsec`` (x, y: turned about
        the Earth-fixed x and y axes, a polar-motion error), ``catalog_arcsec`` (x, y, z: a
        catalogue frame rotation) and ``shift_arcsec`` (east, north: a shift of every frame's
        apparent zenith, anomalous refraction common to the cycle).
    tilt_scale_error, tilt_rotation_error_deg : the tiltmeter readings are
        (1 + scale error)·R(rotation error)·true tilt (a calibration error).
    outlier_fraction : fraction of stars displaced by a random ``outlier_px`` range (px)
        in a random direction (flagged in the ``outlier`` column).
    seed, rng : random generator or its seed.

    Returns
    -------
    Table with ``id``, ``frame``, ``rotation``, ``x``, ``y``, ``lon``, ``lat``, ``sigma``,
    ``tilt_x``, ``tilt_y``, ``outlier``, and ``x_true``, ``y_true`` (noise-free).
    ``meta["frame_shift_arcsec"]`` holds the drawn per-frame shifts (east, north),
    ``meta["common"]`` the cycle-common errors.
    """
    rng = rng if rng is not None else np.random.default_rng(seed)
    rot = np.asarray(rotations, dtype=float)
    k = len(rot)
    dbeta = np.zeros(k) if dbeta_arcsec is None else np.broadcast_to(
        np.asarray(dbeta_arcsec, dtype=float), (k,))
    tilt = np.zeros((k, 2)) if tilt_arcsec is None else np.asarray(tilt_arcsec, dtype=float)
    n = int(n_per_frame)
    fidx = np.repeat(np.arange(k), n)
    w, h = truth.width, truth.height
    xt = rng.uniform(margin_px, w - 1 - margin_px, k * n)
    yt = rng.uniform(margin_px, h - 1 - margin_px, k * n)
    fs = FrameState(rotation_deg=rot[fidx], dbeta_arcsec=dbeta[fidx],
                    tilt_x_arcsec=tilt[fidx, 0], tilt_y_arcsec=tilt[fidx, 1])
    lon, lat = truth.unproject(xt, yt, fs)
    fsig = np.broadcast_to(np.asarray(frame_sigma_arcsec, dtype=float), (2,))
    shifts = rng.normal(0.0, 1.0, (k, 2)) * fsig
    common = dict(common or {})
    shifts = shifts + np.asarray(common.get("shift_arcsec", (0.0, 0.0)), dtype=float)
    xo, yo = xt.copy(), yt.copy()
    if np.any(shifts != 0):
        cphi = math.cos(math.radians(truth.lat_deg))
        for i in range(k):
            sel = fidx == i
            # the frame sees every star shifted by (east, north) on the sky: the same as a
            # station shifted the other way
            m = truth.replace(lon_deg=truth.lon_deg - shifts[i, 0] / 3600.0 / cphi,
                              lat_deg=truth.lat_deg - shifts[i, 1] / 3600.0)
            fsi = FrameState(rotation_deg=rot[i], dbeta_arcsec=dbeta[i],
                             tilt_x_arcsec=tilt[i, 0], tilt_y_arcsec=tilt[i, 1])
            xo[sel], yo[sel] = m.project(lon[sel], lat[sel], fsi)
    # the directions the solver is given carry the cycle-common errors (rigid rotations)
    rotvec = np.zeros(3)
    rotvec[2] += EARTH_ROTATION_RAD_S * float(common.get("time_s", 0.0))
    rotvec[:2] += np.asarray(common.get("pole_arcsec", (0.0, 0.0)), dtype=float) * ARCSEC
    rotvec += np.asarray(common.get("catalog_arcsec", (0.0, 0.0, 0.0)), dtype=float) * ARCSEC
    if np.any(rotvec != 0):
        from scipy.spatial.transform import Rotation

        v = Rotation.from_rotvec(rotvec).apply(unit_vector(lon, lat))
        lon, lat = vector_to_lonlat(v)
    # tiltmeter readings with a scale and orientation error
    a = math.radians(tilt_rotation_error_deg)
    rmat = (1.0 + tilt_scale_error) * np.array([[math.cos(a), -math.sin(a)],
                                                [math.sin(a), math.cos(a)]])
    reading = tilt @ rmat.T
    x_true, y_true = xo.copy(), yo.copy()
    xo = xo + rng.normal(0.0, sigma_px, k * n)
    yo = yo + rng.normal(0.0, sigma_px, k * n)
    outlier = np.zeros(k * n, dtype=bool)
    if outlier_fraction > 0:
        n_out = round(outlier_fraction * k * n)
        idx = rng.choice(k * n, n_out, replace=False)
        amp = rng.uniform(outlier_px[0], outlier_px[1], n_out)
        ang = rng.uniform(0, 2 * np.pi, n_out)
        xo[idx] += amp * np.cos(ang)
        yo[idx] += amp * np.sin(ang)
        outlier[idx] = True
    t = Table()
    t["id"] = [f"S{i:05d}" for i in range(k * n)]
    t["frame"] = fidx
    t["rotation"] = rot[fidx]
    t["x"] = xo
    t["y"] = yo
    t["lon"] = lon
    t["lat"] = lat
    t["sigma"] = np.full(k * n, float(sigma_px))
    t["tilt_x"] = reading[fidx, 0]
    t["tilt_y"] = reading[fidx, 1]
    t["outlier"] = outlier
    t["x_true"] = x_true
    t["y_true"] = y_true
    t.meta["frame_shift_arcsec"] = shifts.tolist()
    t.meta["common"] = {k_: np.asarray(v).tolist() for k_, v in common.items()}
    return t


def ground_tilt_readings(truth: CameraModel, rotations, east_arcsec, north_arcsec,
                         dbeta_arcsec=None) -> np.ndarray:
    """(K, 2) components along the sensor's +x, +y of a rotation-axis tilt fixed to the
    ground (the direction the axis leans to: east, north components in arcsec) in each frame:
    what ideal tiltmeters on the turntable read (design note section 4)."""
    rot = np.asarray(rotations, dtype=float)
    k = len(rot)
    dbeta = np.zeros(k) if dbeta_arcsec is None else np.broadcast_to(
        np.asarray(dbeta_arcsec, dtype=float), (k,))
    plain = truth.replace(axis_x_arcsec=0.0, axis_y_arcsec=0.0)
    enu = enu_matrix(truth.lon_deg, truth.lat_deg)
    tau = east_arcsec * enu[0] + north_arcsec * enu[1]
    out = np.empty((k, 2))
    for i in range(k):
        m = plain.rotation_matrix(FrameState(rotation_deg=rot[i], dbeta_arcsec=dbeta[i]))
        out[i] = m[0] @ tau, m[1] @ tau
    return out


def simulate_budget_cycle(truth: CameraModel, rotations, *, budget=None, common=True,
                          axis_tilt_arcsec=3.0, n_per_frame=30, sigma_px=0.05,
                          frame_sigma_arcsec=0.0, seed=None, rng=None) -> Table:
    """A star table whose cycle-common errors are drawn at the systematic budget.

    ``budget``: a ``[budget]`` table (docs/frames.md; defaults as in
    :mod:`zenith_astrometry.budget`, the Earth-orientation σ from ``eop_age_days`` or the
    rapid-value level). With ``common`` every term is drawn once for the cycle: a clock offset
    and a UT1 error (time, σ ``time_offset_ms`` and the UT1 σ), a pole error (σ per axis), a
    catalogue frame rotation (σ per axis), anomalous refraction common to the cycle (σ per
    axis) and the tiltmeter scale and orientation errors on a ground-fixed axis tilt of
    ``axis_tilt_arcsec`` in a random azimuth (the truth uses the true tilt, the table's
    readings carry the errors). Without ``common`` the tilt is read exactly and nothing else is
    added. ``frame_sigma_arcsec``: the per-frame error, one number or an (east, north) pair.
    ``meta["common"]`` holds the drawn values.
    """
    from zenith_astrometry.budget import budget_config, eop_sigmas

    rng = rng if rng is not None else np.random.default_rng(seed)
    cfg = budget_config(budget)
    ut1_ms, pole_mas, _ = eop_sigmas(cfg, None)
    az = rng.uniform(0.0, 2.0 * np.pi)
    east, north = axis_tilt_arcsec * math.sin(az), axis_tilt_arcsec * math.cos(az)
    tilt = ground_tilt_readings(truth, rotations, east, north)
    draws = {}
    scale_err = rot_err = 0.0
    if common:
        draws = {
            "time_s": 1e-3 * (rng.normal(0.0, cfg["time_offset_ms"]) + rng.normal(0.0, ut1_ms)),
            "pole_arcsec": rng.normal(0.0, pole_mas * 1e-3, 2),
            "catalog_arcsec": rng.normal(0.0, cfg["catalog_arcsec"], 3),
            "shift_arcsec": rng.normal(0.0, cfg["refraction_arcsec"], 2),
        }
        scale_err = float(rng.normal(0.0, cfg["tilt_scale"]))
        rot_err = float(rng.normal(0.0, cfg["tilt_rotation_deg"]))
    t = simulate_star_table(truth, rotations, n_per_frame=n_per_frame, sigma_px=sigma_px,
                            frame_sigma_arcsec=frame_sigma_arcsec, tilt_arcsec=tilt,
                            common=draws, tilt_scale_error=scale_err,
                            tilt_rotation_error_deg=rot_err, rng=rng)
    t.meta["common"].update({"tilt_scale_error": scale_err, "tilt_rotation_error_deg": rot_err,
                             "axis_tilt_east_arcsec": east, "axis_tilt_north_arcsec": north})
    return t
