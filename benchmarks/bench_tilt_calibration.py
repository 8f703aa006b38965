"""Tiltmeter calibration on simulated runs: accuracy, honesty of σ, and the fix bias removed.

N calibration runs (seeds 1..N) of star tables without images
(:func:`zenith_astrometry.simulate_calibration.calibration_star_tables`, the ``paper``
camera, 16 frames per cycle, 30 stars per frame, 0.1 px centroids, 0.08″ per-frame common
error, Δβ 5″ RMS, 0.05″ tiltmeter noise, and ``--cycle-sigma`` of error common to each
cycle, drawn anew per cycle): a levelled cycle plus ``--settings`` deliberate tilts of
``--tilt`` arcsec at evenly spaced azimuths, read by tiltmeters with a scale error and
misaligned axes. The cycles are fitted with their per-frame error components pooled over the
run (``tiltcal.cycle_axes``); the calibration estimates the error common to a cycle unless
``--hold-cycle-sigma`` holds it. For each run: the estimated scale factors and axis
orientations against the truth (errors and pulls), then a ``paper``-like cycle with a 3″
axis tilt (azimuth 40°) read by the same tiltmeters is fitted twice — readings as they are,
and through the calibrated ``[tiltmeter]`` table — and the station error of both is reported.

    python benchmarks/bench_tilt_calibration.py [--n 30] [--settings 6] [--tilt 40]
        [--cycle-sigma 0.04] [--hold-cycle-sigma 0] [--no-pool] [--seed0 1]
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
    ap.add_argument("--axis-scale", action="store_true",
                    help="also estimate a factor on the image fits' covariances")
    ap.add_argument("--cycle-sigma", type=float, default=0.0,
                    help="inject an error common to each cycle (arcsec per axis)")
    ap.add_argument("--hold-cycle-sigma", type=float, default=None,
                    help="hold the calibration's cycle-common σ (default: estimate it)")
    ap.add_argument("--no-pool", action="store_true",
                    help="each cycle's own per-frame error components (not pooled)")
    ap.add_argument("--seed0", type=int, default=1, help="first seed")
    a = ap.parse_args(argv)

    from zenith_astrometry import simulate as S
    from zenith_astrometry.frames import Tiltmeter
    from zenith_astrometry.simulate_calibration import (
        calibration_star_tables,
        calibration_tilts,
    )
    from zenith_astrometry.solver import fit_cycle
    from zenith_astrometry.tiltcal import calibrate, cycle_axes

    sc = S.scenario("paper")
    cam = sc.camera()
    model0 = cam.replace(focal_mm=sc.focal_mm, xc=None, yc=None)
    true = Tiltmeter(scale_x=1 + a.scale_error, scale_y=1 + a.scale_error * 0.6,
                     rotation_x_deg=0.4, rotation_y_deg=-0.25)
    keys = ("scale_x", "scale_y", "rotation_x_deg", "rotation_y_deg")
    err = {k: [] for k in keys}
    pull = {k: [] for k in keys}
    fix_raw, fix_cal, fix_sig, csig = [], [], [], []
    cphi = math.cos(math.radians(cam.lat_deg))
    for seed in range(a.seed0, a.seed0 + a.n):
        tabs = calibration_star_tables(cam, calibration_tilts(a.settings, a.tilt), true,
                                       cycle_sigma_arcsec=a.cycle_sigma, seed=seed)
        axes = cycle_axes([(str(i), t, model0) for i, t in enumerate(tabs)],
                          pool=not a.no_pool)
        cal = calibrate(axes, estimate_axis_scale=a.axis_scale,
                        cycle_sigma_arcsec=a.hold_cycle_sigma)
        csig.append(cal.cycle_sigma_arcsec)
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
              f"{out[1][1]:+.4f})″; cycle σ {cal.cycle_sigma_arcsec:.4f}″", flush=True)
    n = a.n
    print(f"\n{n} runs (seeds {a.seed0}..{a.seed0 + n - 1}), {a.settings} tilts of {a.tilt}″ + "
          f"a levelled cycle, 16 frames each; injected cycle-common error {a.cycle_sigma}″, "
          f"calibration's cycle σ "
          + ("estimated" if a.hold_cycle_sigma is None else f"held at {a.hold_cycle_sigma}″")
          + f": median {np.median(csig):.4f}″, mean {np.mean(csig):.4f}″")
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
