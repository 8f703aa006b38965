"""Tiltmeter calibration on simulated runs: accuracy, honesty of σ, and the fix bias removed.

N calibration runs (seeds 1..N) of star tables without images
(:func:`zenith_astrometry.simulate_calibration.calibration_star_tables`, the ``paper``
camera, 16 frames per cycle, 30 stars per frame, 0.1 px centroids, 0.08″ per-frame common
error, Δβ 5″ RMS, 0.05″ tiltmeter noise): a levelled cycle plus ``--settings`` deliberate
tilts of ``--tilt`` arcsec at evenly spaced azimuths, read by tiltmeters with a scale error
and misaligned axes. For each run: the estimated scale factors and axis orientations against
the truth (errors and pulls), then a ``paper``-like cycle with a 3″ axis tilt (azimuth 40°)
read by the same tiltmeters is fitted twice — readings as they are, and through the
calibrated ``[tiltmeter]`` table — and the station error of both is reported.

    python benchmarks/bench_tilt_calibration.py [--n 30] [--settings 6] [--tilt 40]
"""

import argparse
import math

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=30, help="calibration runs (seeds 1..N)")
    ap.add_argument("--settings", type=int, default=6, help="deliberate tilts per run")
    ap.add_argument("--tilt", type=float, default=40.0, help="deliberate tilt (arcsec)")
    ap.add_argument("--scale-error", type=float, default=0.01,
                    help="true scale − 1 of both tiltmeters (default 0.01: 1 %% low)")
    ap.add_argument("--no-axis-scale", action="store_true",
                    help="take the image fits' covariances as given (no variance factor)")
    a = ap.parse_args(argv)

    from zenith_astrometry import simulate as S
    from zenith_astrometry.frames import Tiltmeter
    from zenith_astrometry.simulate_calibration import (
        calibration_star_tables,
        calibration_tilts,
    )
    from zenith_astrometry.solver import fit_cycle
    from zenith_astrometry.tiltcal import calibrate, cycle_axis

    sc = S.scenario("paper")
    cam = sc.camera()
    model0 = cam.replace(focal_mm=sc.focal_mm, xc=None, yc=None)
    true = Tiltmeter(scale_x=1 + a.scale_error, scale_y=1 + a.scale_error * 0.6,
                     rotation_x_deg=0.4, rotation_y_deg=-0.25)
    keys = ("scale_x", "scale_y", "rotation_x_deg", "rotation_y_deg")
    err = {k: [] for k in keys}
    pull = {k: [] for k in keys}
    fix_raw, fix_cal, fix_sig = [], [], []
    cphi = math.cos(math.radians(cam.lat_deg))
    for seed in range(1, a.n + 1):
        tabs = calibration_star_tables(cam, calibration_tilts(a.settings, a.tilt), true,
                                       seed=seed)
        cal = calibrate([cycle_axis(t, model0, name=str(i)) for i, t in enumerate(tabs)],
                        estimate_axis_scale=not a.no_axis_scale)
        for k in keys:
            e = getattr(cal.tiltmeter, k) - getattr(true, k)
            err[k].append(e)
            pull[k].append(e / cal.tiltmeter_sigma[k])
        # a normal cycle with the paper's 3″ axis tilt, the same tiltmeters
        az = math.radians(40.0)
        (tab,) = calibration_star_tables(cam, [[3 * math.sin(az), 3 * math.cos(az)]], true,
                                         seed=10_000 + seed)
        out = []
        for tm in (Tiltmeter(), cal.tiltmeter):
            t = tab.copy()
            raw = np.asarray(tab.meta["raw_readings_arcsec"])
            rx, ry = tm.correct(raw[:, 0], raw[:, 1])
            k = np.array([int(f[-2:]) for f in tab["frame"]])
            t["tilt_x"], t["tilt_y"] = rx[k], ry[k]
            sol = fit_cycle(t, model0, per_frame=False)
            out.append(((sol.model.lon_deg - cam.lon_deg) * 3600 * cphi,
                        (sol.model.lat_deg - cam.lat_deg) * 3600))
            s = sol.station()
        fix_raw.append(out[0])
        fix_cal.append(out[1])
        fix_sig.append((s["sigma_lon_arcsec"], s["sigma_lat_arcsec"]))
        print(f"seed {seed:3d}: scale_x {cal.tiltmeter.scale_x - true.scale_x:+.5f} ± "
              f"{cal.tiltmeter_sigma['scale_x']:.5f}, rot_x "
              f"{cal.tiltmeter.rotation_x_deg - true.rotation_x_deg:+.4f}° ± "
              f"{cal.tiltmeter_sigma['rotation_x_deg']:.4f}°; fix error raw "
              f"({out[0][0]:+.4f}, {out[0][1]:+.4f})″, calibrated ({out[1][0]:+.4f}, "
              f"{out[1][1]:+.4f})″", flush=True)
    n = a.n
    print(f"\n{n} runs, {a.settings} tilts of {a.tilt}″ + a levelled cycle, 16 frames each")
    for k in keys:
        e = np.array(err[k])
        p = np.array(pull[k])
        unit = "" if k.startswith("scale") else "°"
        print(f"  {k:15s} RMS error {np.sqrt(np.mean(e**2)):.5f}{unit}  max |error| "
              f"{np.max(np.abs(e)):.5f}{unit}  pulls mean {p.mean():+.2f} scatter "
              f"{p.std(ddof=1):.2f} (bounds ±{3 / math.sqrt(n):.2f}, "
              f"1 ± {3 / math.sqrt(2 * (n - 1)):.2f})")
    fr, fc, fs = np.array(fix_raw), np.array(fix_cal), np.array(fix_sig)
    for name, f in (("readings as they are", fr), ("calibrated", fc)):
        print(f"  fix error, {name:21s}: mean ({f[:, 0].mean():+.4f}, {f[:, 1].mean():+.4f})″ "
              f"± ({f[:, 0].std(ddof=1) / math.sqrt(n):.4f}, "
              f"{f[:, 1].std(ddof=1) / math.sqrt(n):.4f})″ (Λ·cos Φ, Φ)")
    print(f"  median fix σ ({np.median(fs[:, 0]):.4f}, {np.median(fs[:, 1]):.4f})″")


if __name__ == "__main__":
    main()
