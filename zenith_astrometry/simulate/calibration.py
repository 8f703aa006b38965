"""Simulated tiltmeter calibration runs: cycles between which the axis is tilted on purpose
(part of :mod:`zenith_astrometry.simulate`; :mod:`zenith_astrometry.simulate_calibration`
re-exports it).

A calibration run (docs/tilt-calibration.md) is a set of cycles at one station, the
turntable's rotation axis tilted deliberately (or re-levelled) between them, read by
tiltmeters whose true scale factors and axis orientations differ from what the instrument
file says. Two forms:

* :func:`calibration_star_tables`: solver star tables (no images) from
  :func:`zenith_astrometry.simstars.simulate_star_table`, one per cycle — fast, for tests
  and benchmarks;
* :func:`simulate_calibration_run`: FITS frames, one folder per cycle, from
  :func:`zenith_astrometry.simulate.simulate_cycle` with the scenario's axis tilt set per
  cycle; the headers' ``TILTX``/``TILTY`` are then what the true tiltmeters read.

The true tiltmeters are a :class:`zenith_astrometry.frames.Tiltmeter` (the table that would
turn their raw readings into the true tilt): the raw readings are ``true.readings(t)`` plus
Gaussian noise, t the true tilt along the sensor axes (``simulate.axis_tilt_components``).
Angles in degrees unless a name says ``_arcsec``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os

import numpy as np

from zenith_astrometry import atomic
from zenith_astrometry.camera import CameraModel, FrameState
from zenith_astrometry.frames import Tiltmeter
from zenith_astrometry.simulate.scenarios import cycle_rotations as _scenario_rotations
from zenith_astrometry.simulate.sky import axis_tilt_components


def cycle_rotations_of(sc) -> np.ndarray:
    """The turntable angles of one cycle of a scenario."""
    return _scenario_rotations(sc.positions, sc.direction)

__all__ = ["calibration_star_tables", "calibration_tilts", "simulate_calibration_run"]


def calibration_tilts(n_settings: int = 10, magnitude_arcsec: float = 80.0, *,
                      level: bool = True, start_azimuth_deg: float = 0.0) -> np.ndarray:
    """Deliberate axis tilts (east, north; arcsec) of a run: ``n_settings`` tilts of one
    magnitude at evenly spaced azimuths (from north through east), plus a levelled cycle
    (zero tilt) first when ``level``.

    The default, 10 tilts of 80″, follows the design rule (``tiltcal.design_sigma``,
    docs/tilt-calibration.md) for 16-frame cycles whose axis direction is known to ≈ 0.025″
    under the budget's default 0.04″ of anomalous refraction common to a cycle: σ 0.020 %
    and 0.011°, three σ within the goal of 0.1 % and 0.05° with room for the widening of an
    estimated σ and for axis σ up to ≈ 0.035″ (10 × 60″ gives 0.015°, three σ 0.046°:
    at the edge; 6 × 40″, the default before, 0.030°: three σ miss the goal)."""
    az = np.radians(start_azimuth_deg + np.arange(n_settings) * 360.0 / n_settings)
    t = magnitude_arcsec * np.stack([np.sin(az), np.cos(az)], axis=1)
    return np.vstack([[[0.0, 0.0]], t]) if level else t


def _true_tilts(truth, rotations, dbeta, tilt_en):
    return np.array([axis_tilt_components(truth, FrameState(rotation_deg=float(r),
                                                            dbeta_arcsec=float(d)),
                                          *tilt_en) for r, d in zip(rotations, dbeta)])


def calibration_star_tables(truth: CameraModel, tilts_en, true_tiltmeter: Tiltmeter, *,
                            current: Tiltmeter | None = None, rotations=None,
                            n_per_frame: int = 30, sigma_px: float = 0.1,
                            frame_sigma_arcsec: float = 0.08, dbeta_rms_arcsec: float = 5.0,
                            reading_noise_arcsec: float = 0.05,
                            cycle_sigma_arcsec: float = 0.0, seed: int = 0) -> list:
    """Star tables of a calibration run, one per tilt setting.

    Parameters
    ----------
    truth : the true camera (station = the plumb line; pivot, F, θ₀, s, p…).
    tilts_en : (C, 2) axis tilt of each cycle, (east, north) arcsec (:func:`calibration_tilts`).
    true_tiltmeter : the tiltmeters as they really are (the table that would correct them).
    current : the ``[tiltmeter]`` table of the instrument file the readings are corrected
        with (default: none); the ``tilt_x``, ``tilt_y`` columns are ``current.correct(raw)``.
    rotations : turntable angles per cycle (default 8 positions cw + ccw, 16 frames).
    n_per_frame, sigma_px, frame_sigma_arcsec : as :func:`simstars.simulate_star_table`.
    dbeta_rms_arcsec : σ of the per-frame turntable error Δβ.
    reading_noise_arcsec : σ of each raw tiltmeter reading.
    cycle_sigma_arcsec : σ (per axis, on the sky) of a shift of the apparent zenith common
        to all frames of a cycle and drawn anew for every cycle (anomalous refraction common
        to the cycle, a station that wanders during the run); ``meta["cycle_shift_arcsec"]``.
    seed : seeds every draw.

    Returns
    -------
    list of astropy Tables; each has ``meta["tilt_en_arcsec"]`` and
    ``meta["true_tilt_arcsec"]`` (K, 2) (the true tilt along the sensor axes per frame) and
    the ``tilt_x``, ``tilt_y`` columns hold the readings.
    """
    from zenith_astrometry.simstars import cycle_rotations, simulate_star_table

    current = current or Tiltmeter()
    rot = cycle_rotations(8) if rotations is None else np.asarray(rotations, dtype=float)
    tilts_en = np.atleast_2d(np.asarray(tilts_en, dtype=float))
    seqs = np.random.SeedSequence(int(seed)).spawn(len(tilts_en))
    out = []
    for c, (ten, seq) in enumerate(zip(tilts_en, seqs)):
        rng = np.random.default_rng(seq)
        dbeta = rng.normal(0.0, dbeta_rms_arcsec, len(rot)) if dbeta_rms_arcsec > 0 else \
            np.zeros(len(rot))
        t_true = _true_tilts(truth, rot, dbeta, ten)
        shift = (rng.normal(0.0, cycle_sigma_arcsec, 2) if cycle_sigma_arcsec > 0 else
                 np.zeros(2))
        tab = simulate_star_table(truth, rot, n_per_frame=n_per_frame, sigma_px=sigma_px,
                                  frame_sigma_arcsec=frame_sigma_arcsec, dbeta_arcsec=dbeta,
                                  tilt_arcsec=t_true, rng=rng,
                                  common={"shift_arcsec": shift} if cycle_sigma_arcsec > 0
                                  else None)
        raw = np.stack(true_tiltmeter.readings(t_true[:, 0], t_true[:, 1]), axis=1)
        raw = raw + rng.normal(0.0, reading_noise_arcsec, raw.shape)
        rx, ry = current.correct(raw[:, 0], raw[:, 1])
        k = np.asarray(tab["frame"], dtype=int)
        tab["tilt_x"] = np.asarray(rx)[k]
        tab["tilt_y"] = np.asarray(ry)[k]
        tab["frame"] = [f"c{c:02d}f{int(i):02d}" for i in k]
        tab.meta["tilt_en_arcsec"] = [float(v) for v in ten]
        tab.meta["true_tilt_arcsec"] = t_true.tolist()
        tab.meta["raw_readings_arcsec"] = raw.tolist()
        tab.meta["cycle_shift_arcsec"] = shift.tolist()
        out.append(tab)
    return out


def simulate_calibration_run(sc, out_dir, tilts_en=None, true_tiltmeter: Tiltmeter | None = None,
                             *,
                             seed: int = 0, stars=None, workers=None, progress: bool = False,
                             relevel_s: float = 600.0) -> list:
    """FITS frames of a calibration run: ``out_dir/cycle_NN/`` per tilt setting.

    Each cycle is :func:`zenith_astrometry.simulate.simulate_cycle` of the scenario ``sc``
    with its axis tilt set to the setting (seed ``seed + c``), starting ``relevel_s`` (the
    time to re-tilt the axis) after the previous cycle ended; then every frame's ``TILTX``,
    ``TILTY`` are replaced by what the true tiltmeters read (``true.readings(t) + noise``,
    the noise the simulator drew) and ``truth.json`` gains ``true_tiltmeter`` and the new
    readings. Files are rewritten atomically. Returns the list of ``SimulatedCycle``.
    ``tilts_en`` default: :func:`calibration_tilts` (the design rule's 10 × 60″ and a
    levelled cycle); ``true_tiltmeter`` default: perfect tiltmeters.
    """
    from astropy.io import fits

    from zenith_astrometry.simulate.cycle import simulate_cycle

    true_tiltmeter = true_tiltmeter or Tiltmeter()
    tilts_en = np.atleast_2d(np.asarray(calibration_tilts() if tilts_en is None else tilts_en,
                                        dtype=float))
    if not sc.tiltmeters:
        raise ValueError("a calibration run needs tiltmeters (Scenario.tiltmeters)")
    out = []
    for c, (te, tn) in enumerate(tilts_en):
        mag = math.hypot(te, tn)
        az = math.degrees(math.atan2(te, tn)) % 360.0
        from astropy.time import Time, TimeDelta

        n_frames = len(cycle_rotations_of(sc))
        start = Time(sc.start_utc, scale="utc") + TimeDelta(
            c * (n_frames * sc.frame_interval_s + relevel_s), format="sec")
        scc = dataclasses.replace(sc, axis_tilt_arcsec=float(mag), axis_tilt_azimuth_deg=az,
                                  start_utc=start.isot)
        folder = os.path.join(out_dir, f"cycle_{c:02d}")
        cyc = simulate_cycle(scc, folder, seed=int(seed) + c, stars=stars, workers=workers,
                             progress=progress)
        for path, fr in zip(cyc.files, cyc.truth["frames"]):
            true = (fr["tilt_x_arcsec"], fr["tilt_y_arcsec"])
            noise = (fr["tiltx_reading_arcsec"] - true[0], fr["tilty_reading_arcsec"] - true[1])
            rx, ry = true_tiltmeter.readings(*true)
            rx, ry = float(rx) + noise[0], float(ry) + noise[1]
            with fits.open(path) as hdul:
                hdul[0].header["TILTX"] = (round(rx, 4), "[arcsec] raw tiltmeter X reading")
                hdul[0].header["TILTY"] = (round(ry, 4), "[arcsec] raw tiltmeter Y reading")
                with atomic.atomic_path(path, suffix=".fits") as tmp:
                    hdul.writeto(tmp, overwrite=True)
            fr["tiltx_reading_arcsec"] = round(rx, 4)
            fr["tilty_reading_arcsec"] = round(ry, 4)
        cyc.truth["true_tiltmeter"] = true_tiltmeter.to_table()
        atomic.write_text(cyc.truth_path, json.dumps(cyc.truth, indent=1))
        out.append(cyc)
    return out
