"""Simulated cycles: the frame plan, the headers, the rendering of every frame and the
truth document (part of :mod:`zenith_astrometry.simulate`, which re-exports every name).

:func:`simulate_cycle` is the entry point: it places the frames of a scenario in time and
turntable angle, draws the per-frame errors (Δβ, tilt readings, time-tag jitter, anomalous
refraction), renders the frames (in worker processes) and writes ``truth.json`` and the
star tables.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from zenith_astrometry._version import __version__
from zenith_astrometry.camera import (
    ARCSEC,
    FrameState,
    enu_matrix,
    vector_to_lonlat,
)
from zenith_astrometry.simulate.render import (
    _publish,
    _render_frame_job,
    saturation_adu,
    sky_electrons_per_px,
)
from zenith_astrometry.simulate.scenarios import (
    EARTH_ROTATION_RAD_S,
    GPS_MINUS_TAI_S,
    Scenario,
    cycle_rotations,
)
from zenith_astrometry.simulate.sky import (
    _apparent_vectors,
    _catalog_stars,
    _cycle_times,
    _earth_rotate,
    _site,
    _tangent_shift,
    axis_tilt_components,
    refract,
)


@dataclass
class SimulatedCycle:
    """The result of :func:`simulate_cycle`: file paths and the truth document."""

    files: list
    truth: dict
    truth_path: str | None = None
    stars: object = None  #: astropy Table of the rendered stars' true positions per frame


def _header_time_strings(t_mid_header, exptime_s, timesys):
    """DATE-OBS (start) and DATE-AVG (mid) in the header's time scale (ISO, µs)."""
    from astropy import units as u

    start = t_mid_header - exptime_s / 2.0 * u.s

    def fmt(t):
        if timesys == "UTC":
            tt = t.utc
        elif timesys == "TAI":
            tt = t.tai
        elif timesys == "TT":
            tt = t.tt
        else:  # GPS = TAI − 19 s, written as a TAI-like calendar string
            tt = t.tai + GPS_MINUS_TAI_S * u.s
        tt.precision = 6
        return tt.isot

    return fmt(start), fmt(t_mid_header)


def _isot(t):
    """UTC ISO string with µs precision."""
    t = t.utc
    t.precision = 6
    return t.isot


def _frame_plan(sc: Scenario, rng):
    """Per-frame truth that does not need the stars: angles, Δβ, tilt, times, shifts."""
    rot = cycle_rotations(sc.positions, sc.direction)
    n = len(rot)
    t_true = _cycle_times(sc)
    if sc.dbeta_fixed_arcsec is not None:
        dbeta = np.full(n, float(sc.dbeta_fixed_arcsec))
    else:
        dbeta = rng.normal(0.0, sc.dbeta_rms_arcsec, n) if sc.dbeta_rms_arcsec > 0 else np.zeros(n)
    jitter = (rng.normal(0.0, sc.time_jitter_ms / 1000.0, n) if sc.time_jitter_ms > 0
              else np.zeros(n))
    ar_sig = np.array([sc.anomalous_refraction_arcsec if v is None else v for v in
                       (sc.anomalous_refraction_east_arcsec,
                        sc.anomalous_refraction_north_arcsec)], dtype=float)
    ar = rng.normal(0.0, 1.0, (n, 2)) * ar_sig if np.any(ar_sig > 0) else np.zeros((n, 2))
    # anomalous refraction common to the cycle (the same shift in every frame)
    ar = ar + np.array([sc.common_refraction_east_arcsec, sc.common_refraction_north_arcsec])
    tilt_noise = (rng.normal(0.0, sc.tiltmeter_noise_arcsec, (n, 2))
                  if sc.tiltmeter_noise_arcsec > 0 else np.zeros((n, 2)))
    az = math.radians(sc.axis_tilt_azimuth_deg)
    tilt_e = sc.axis_tilt_arcsec * math.sin(az)
    tilt_n = sc.axis_tilt_arcsec * math.cos(az)
    return {"rotation": rot, "dbeta": dbeta, "t_true": t_true, "jitter": jitter, "ar": ar,
            "tilt_noise": tilt_noise, "tilt_en": (tilt_e, tilt_n)}


def _write_json(path, doc):
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".json", dir=d)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(doc, f, indent=1, allow_nan=False)
            f.write("\n")
        _publish(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _make_header(sc: Scenario, k, n, rotation, t_mid_header, tilt_reading, seed):
    from astropy.io import fits

    date_obs, date_avg = _header_time_strings(t_mid_header, sc.exptime_s, sc.timesys.upper())
    h = fits.Header()
    h["OBJECT"] = ("ZENITH", "zenith camera frame")
    h["IMAGETYP"] = ("LIGHT", "frame type")
    h["INSTRUME"] = ("zenith_astrometry simulator", "simulated digital zenith camera")
    h["ORIGIN"] = (f"zenith_astrometry {__version__}", "software that wrote the file")
    h["TIMESYS"] = (sc.timesys.upper(), "time scale of DATE-OBS and DATE-AVG")
    if sc.time_keywords in ("both", "date-obs"):
        h["DATE-OBS"] = (date_obs, "start of exposure (TIMESYS)")
        h["EXPTIME"] = (sc.exptime_s, "[s] exposure time")
    if sc.time_keywords in ("both", "date-avg"):
        h["DATE-AVG"] = (date_avg, "mid-exposure (TIMESYS)")
        if "EXPTIME" not in h:
            h["EXPTIME"] = (sc.exptime_s, "[s] exposure time")
    h["OBSGEO-B"] = (sc.geodetic_lat_deg, "[deg] geodetic latitude (WGS84)")
    h["OBSGEO-L"] = (sc.geodetic_lon_deg, "[deg] geodetic longitude, east positive")
    h["OBSGEO-H"] = (sc.height_m, "[m] ellipsoidal height")
    h["FOCALLEN"] = (sc.focal_mm, "[mm] nominal focal length")
    h["XPIXSZ"] = (sc.pixel_um, "[um] pixel size along x")
    h["YPIXSZ"] = (sc.pixel_um, "[um] pixel size along y")
    h["XBINNING"] = (1, "binning along x")
    h["YBINNING"] = (1, "binning along y")
    h["ROTANGLE"] = (float(rotation), "[deg] nominal turntable angle")
    if sc.tiltmeters:
        h["TILTX"] = (round(float(tilt_reading[0]), 4), "[arcsec] axis tilt along sensor +x")
        h["TILTY"] = (round(float(tilt_reading[1]), 4), "[arcsec] axis tilt along sensor +y")
    h["PRESSURE"] = (sc.pressure_hpa, "[hPa] ambient pressure")
    h["AMBTEMP"] = (sc.temperature_c, "[degC] ambient temperature")
    h["RELHUM"] = (sc.humidity_pct, "[%] relative humidity")
    h["GAIN"] = (sc.gain_e_adu, "[e-/ADU] gain")
    h["RDNOISE"] = (sc.read_noise_e, "[e-] read noise")
    h["PEDESTAL"] = (sc.bias_adu, "[ADU] bias level")
    h["SATURATE"] = (saturation_adu(sc), "[ADU] saturation level")
    h["CYCLEPOS"] = (k, "index of the frame in its cycle (0-based)")
    h["CYCLELEN"] = (n, "frames in the cycle")
    h["SIMULATE"] = (True, "simulated frame (truth in truth.json)")
    h["SIMSCEN"] = (sc.name, "simulation scenario")
    h["SIMSEED"] = (int(seed), "simulation seed")
    return h


def simulate_cycle(sc: Scenario, out_dir, seed: int = 0, stars=None, workers: int | None = None,
                   progress: bool = True, prefix: str = "frame") -> SimulatedCycle:
    """Simulate one cycle: write its FITS frames, ``truth.json`` and ``truth_stars.ecsv``.

    Parameters
    ----------
    sc : Scenario
        The set-up (see :func:`scenario`).
    out_dir : str
        Output folder (created); files ``<prefix>_NN.fits``, ``truth.json``,
        ``truth_stars.ecsv``. Each file is written atomically.
    seed : int
        Seeds every random draw (the same seed gives the same files).
    stars : astropy Table or None
        Catalogue stars in the contract of docs/architecture.md; ``None`` queries
        ``zenith_astrometry.catalog.cone`` around the zenith.
    workers : int or None
        Processes for the rendering (default: up to 2; 1 renders in this process).
    progress : bool
        Show a tqdm bar on stderr.

    Returns
    -------
    SimulatedCycle
    """
    from astropy import units as u
    from astropy.table import Table

    sc.validate()
    os.makedirs(out_dir, exist_ok=True)
    ss = np.random.SeedSequence(int(seed))
    cyc_seq, cat_seq, hot_seq, *frame_seqs = ss.spawn(3 + sc.positions)
    rng = np.random.default_rng(cyc_seq)
    plan = _frame_plan(sc, rng)
    site = _site(sc)
    cam = sc.camera()
    n = len(plan["rotation"])
    stars, cone = _catalog_stars(sc, site, plan["t_true"], np.random.default_rng(cat_seq), stars)
    mags = np.asarray(stars["mag"], float)
    flux_e = 10.0 ** (-0.4 * (mags - sc.zeropoint_mag)) * sc.exptime_s

    # hot pixels: fixed for the camera (the same pixels in every frame of the cycle)
    hrng = np.random.default_rng(hot_seq)
    n_hot = round(sc.hot_pixel_fraction * sc.width * sc.height)
    hot_idx = hrng.choice(sc.width * sc.height, size=n_hot, replace=False) if n_hot else None
    hot_e_s = hrng.uniform(200.0, 60000.0, n_hot) if n_hot else None

    fwhm = sc.fwhm_px()
    # sub-steps: trail step ≤ 0.2 px
    trail_px = (EARTH_ROTATION_RAD_S * sc.exptime_s / ARCSEC
                * math.cos(math.radians(sc.lat_deg)) / sc.plate_scale_arcsec)
    n_sub = max(5, math.ceil(trail_px / 0.2))
    tau = ((np.arange(n_sub) + 0.5) / n_sub - 0.5) * sc.exptime_s

    enu = enu_matrix(cam.lon_deg, cam.lat_deg)
    east, north, zen = enu[0], enu[1], enu[2]
    t_header = plan["t_true"] + (plan["jitter"] + sc.clock_offset_ms / 1000.0) * u.s
    sky_rot = _sky_rotation(sc.sky_rotation_arcsec)
    tilt_cal = _tiltmeter_error_matrix(sc)

    jobs, frames_truth, star_rows = [], [], []
    for k in range(n):
        t_k = plan["t_true"][k]
        v_mid = _apparent_vectors(stars, site, t_k)
        if sky_rot is not None:
            v_mid = v_mid @ sky_rot.T
        v = _earth_rotate(v_mid, tau)                               # (n_star, n_sub, 3)
        v = refract(v, zen, sc.pressure_hpa, sc.temperature_c, sc.humidity_pct, sc.wavelength_um)
        de, dn = plan["ar"][k] * ARCSEC
        v = _tangent_shift(v, east, north, de, dn)
        state0 = FrameState(rotation_deg=float(plan["rotation"][k]),
                            dbeta_arcsec=float(plan["dbeta"][k]))
        tx, ty = axis_tilt_components(cam, state0, *plan["tilt_en"])
        state = dataclasses.replace(state0, tilt_x_arcsec=tx, tilt_y_arcsec=ty)
        x, y = cam.project_vectors(v, state)
        # the mid-exposure image of each star (refracted, shifted)
        vm = refract(v_mid, zen, sc.pressure_hpa, sc.temperature_c, sc.humidity_pct,
                     sc.wavelength_um)
        vm = _tangent_shift(vm, east, north, de, dn)
        xm, ym = cam.project_vectors(vm, state)
        margin = 3 * fwhm + trail_px
        inside = (np.isfinite(xm) & (xm > -margin) & (xm < sc.width - 1 + margin)
                  & (ym > -margin) & (ym < sc.height - 1 + margin))
        rx, ry = tilt_cal @ np.array([tx, ty])
        reading = (rx + plan["tilt_noise"][k, 0], ry + plan["tilt_noise"][k, 1])
        path = os.path.join(out_dir, f"{prefix}_{k:02d}.fits")
        header = _make_header(sc, k, n, plan["rotation"][k], t_header[k], reading, seed)
        jobs.append({"scenario": sc, "seed": frame_seqs[k], "x": x[inside], "y": y[inside],
                     "flux": flux_e[inside], "fwhm": fwhm, "hot_idx": hot_idx,
                     "hot_e_s": hot_e_s, "header": header, "path": path})
        zx, zy = cam.zenith_pixel(state)
        on = inside & (xm >= 0) & (xm <= sc.width - 1) & (ym >= 0) & (ym <= sc.height - 1)
        t_true_iso = _isot(t_k)
        frames_truth.append({
            "file": os.path.basename(path),
            "rotation_deg": float(plan["rotation"][k]),
            "theta_deg": float(cam.theta_deg(state)),
            "dbeta_arcsec": float(plan["dbeta"][k]),
            "tilt_x_arcsec": tx, "tilt_y_arcsec": ty,
            "tiltx_reading_arcsec": header.get("TILTX"),
            "tilty_reading_arcsec": header.get("TILTY"),
            "time_utc_mid": t_true_iso,
            "time_utc_mid_header": _isot(t_header[k]),
            "time_jitter_s": float(plan["jitter"][k]),
            "date_obs": header.get("DATE-OBS"), "date_avg": header.get("DATE-AVG"),
            "anomalous_refraction_east_arcsec": float(plan["ar"][k, 0]),
            "anomalous_refraction_north_arcsec": float(plan["ar"][k, 1]),
            "zenith_pixel": [float(zx), float(zy)],
            "optical_axis_pixel": [float(c) for c in cam.optical_axis_pixel()],
            "n_stars_on_sensor": int(np.sum(on & np.asarray(stars["catalogued"]))),
            "n_faint_on_sensor": int(np.sum(on & ~np.asarray(stars["catalogued"]))),
        })
        lon_m, lat_m = vector_to_lonlat(vm)
        for i in np.nonzero(on)[0]:
            star_rows.append((k, str(stars["id"][i]), bool(stars["catalogued"][i]),
                              float(xm[i]), float(ym[i]), float(np.mean(x[i])),
                              float(np.mean(y[i])), float(lon_m[i]), float(lat_m[i]),
                              float(mags[i]), float(flux_e[i])))

    _run_jobs(jobs, workers, progress)
    star_tab = Table(rows=star_rows, names=("frame", "id", "catalogued", "x_mid", "y_mid",
                                             "x_trail", "y_trail", "lon", "lat", "mag",
                                             "flux_e"))
    star_tab.meta["comment"] = ("true image positions at mid-exposure (0-based px) and the "
                                "apparent refracted Earth-fixed directions (deg)")
    _write_table(os.path.join(out_dir, "truth_stars.ecsv"), star_tab)
    truth = _truth_doc(sc, seed, cam, plan, frames_truth, stars, cone, fwhm, trail_px, n_sub)
    hy, hx = np.divmod(np.asarray(hot_idx if n_hot else [], dtype=np.int64), sc.width)
    truth["image"]["hot_pixels"] = {"x": hx.tolist(), "y": hy.tolist(),
                                    "dark_e_s": [] if not n_hot else
                                    [float(v) for v in hot_e_s]}
    tpath = os.path.join(out_dir, "truth.json")
    _write_json(tpath, truth)
    return SimulatedCycle(files=[j["path"] for j in jobs], truth=truth, truth_path=tpath,
                          stars=star_tab)


def _sky_rotation(rotvec_arcsec):
    """The rotation matrix of a small rotation vector (arcsec), or None for none."""
    r = np.asarray(rotvec_arcsec, dtype=float) * ARCSEC
    if not np.any(r):
        return None
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(r).as_matrix()


def _tiltmeter_error_matrix(sc: Scenario) -> np.ndarray:
    """(1 + scale error)·R(rotation error): true tilt (sensor x, y) → reading."""
    a = math.radians(sc.tiltmeter_rotation_error_deg)
    return (1.0 + sc.tiltmeter_scale_error) * np.array([[math.cos(a), -math.sin(a)],
                                                        [math.sin(a), math.cos(a)]])


def _write_table(path, tab):
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".ecsv", dir=d)
    os.close(fd)
    try:
        tab.write(tmp, format="ascii.ecsv", overwrite=True)
        _publish(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _run_jobs(jobs, workers, progress):
    from tqdm import tqdm

    if workers is None:
        workers = min(2, os.cpu_count() or 1, len(jobs))
    bar = tqdm(total=len(jobs), desc="simulate frames", unit="frame", disable=not progress,
               leave=False)
    try:
        if workers <= 1:
            for j in jobs:
                _render_frame_job(j)
                bar.update()
        else:
            import multiprocessing as mp

            # numpy's Poisson generator holds the GIL, so threads do not help: processes.
            # "fork" needs no importable __main__ (scripts without a main guard work).
            methods = mp.get_all_start_methods()
            ctx = mp.get_context("fork" if "fork" in methods else "spawn")
            with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as ex:
                for _ in ex.map(_render_frame_job, jobs):
                    bar.update()
    finally:
        bar.close()


def _truth_doc(sc, seed, cam, plan, frames_truth, stars, cone, fwhm, trail_px, n_sub):
    from astropy import units as u

    tt = plan["t_true"]
    t_mean = tt[0] + np.mean((tt - tt[0]).to_value("s")) * u.s
    te, tn = plan["tilt_en"]
    return {
        "software_version": __version__,
        "scenario": sc.name,
        "description": sc.description,
        "seed": int(seed),
        "station": {
            "lat_deg": sc.lat_deg, "lon_deg": sc.lon_deg,
            "geodetic_lat_deg": sc.geodetic_lat_deg, "geodetic_lon_deg": sc.geodetic_lon_deg,
            "height_m": sc.height_m,
            "xi_arcsec": sc.dov_xi_arcsec, "eta_arcsec": sc.dov_eta_arcsec,
        },
        "camera": {
            "focal_mm": cam.focal_mm, "focal_mm_nominal": sc.focal_mm,
            "focal_px": cam.focal_px, "pixel_um": cam.pixel_um,
            "plate_scale_arcsec": cam.scale_arcsec,
            "width": cam.width, "height": cam.height,
            "theta0_deg": cam.theta0_deg, "sense": cam.sense, "parity": cam.parity,
            "xc": cam.xc, "yc": cam.yc,
            "axis_x_arcsec": cam.axis_x_arcsec, "axis_y_arcsec": cam.axis_y_arcsec,
            "k1": cam.k1, "k2": cam.k2, "ppx": cam.ppx, "ppy": cam.ppy,
        },
        "errors": {
            "dfocal_mm": sc.dfocal_mm, "dpixel_um": sc.dpixel_um,
            "dfocal_equivalent_mm": cam.focal_px * sc.pixel_um / 1000.0 - sc.focal_mm,
            "pivot_dx_px": sc.pivot_dx_px,
            "pivot_dy_px": sc.pivot_dy_px, "axis_x_arcsec": sc.axis_x_arcsec,
            "axis_y_arcsec": sc.axis_y_arcsec, "dbeta_rms_arcsec": sc.dbeta_rms_arcsec,
            "dbeta_fixed_arcsec": sc.dbeta_fixed_arcsec,
            "anomalous_refraction_arcsec": sc.anomalous_refraction_arcsec,
            "time_jitter_s": sc.time_jitter_ms / 1000.0,
            "tiltmeter_noise_arcsec": sc.tiltmeter_noise_arcsec,
            "anomalous_refraction_east_arcsec": sc.anomalous_refraction_east_arcsec,
            "anomalous_refraction_north_arcsec": sc.anomalous_refraction_north_arcsec,
        },
        "common_errors": {
            "clock_offset_ms": sc.clock_offset_ms,
            "refraction_east_arcsec": sc.common_refraction_east_arcsec,
            "refraction_north_arcsec": sc.common_refraction_north_arcsec,
            "sky_rotation_arcsec": [float(v) for v in sc.sky_rotation_arcsec],
            "tiltmeter_scale_error": sc.tiltmeter_scale_error,
            "tiltmeter_rotation_error_deg": sc.tiltmeter_rotation_error_deg,
        },
        "axis_tilt": {"arcsec": sc.axis_tilt_arcsec, "azimuth_deg": sc.axis_tilt_azimuth_deg,
                      "east_arcsec": te, "north_arcsec": tn, "tiltmeters": sc.tiltmeters},
        "atmosphere": {"pressure_hpa": sc.pressure_hpa, "temperature_c": sc.temperature_c,
                       "humidity_pct": sc.humidity_pct, "wavelength_um": sc.wavelength_um},
        "image": {"fwhm_px": fwhm, "moffat_beta": sc.moffat_beta,
                  "seeing_arcsec": sc.seeing_arcsec, "defocus_px": sc.defocus_px,
                  "trail_px": trail_px, "trail_substeps": n_sub,
                  "sky_e_per_px": sky_electrons_per_px(sc), "gain_e_adu": sc.gain_e_adu,
                  "read_noise_e": sc.read_noise_e, "bias_adu": sc.bias_adu,
                  "saturate_adu": saturation_adu(sc), "full_well_e": sc.full_well_e,
                  "zeropoint_mag": sc.zeropoint_mag, "exptime_s": sc.exptime_s},
        "catalog": {"source": str(stars.meta.get("source", "")),
                    "release": str(stars.meta.get("release", "")),
                    "epoch": float(stars.meta.get("epoch", 2016.0)),
                    "cone_ra_deg": cone[0], "cone_dec_deg": cone[1], "cone_radius_deg": cone[2],
                    "mag_limit": sc.mag_limit, "n_stars": int(np.sum(stars["catalogued"])),
                    "n_faint_uncatalogued": int(np.sum(~np.asarray(stars["catalogued"])))},
        "timesys": sc.timesys.upper(),
        "time_utc": _isot(t_mean),
        "frames": frames_truth,
        "settings": sc.to_dict(),
    }
