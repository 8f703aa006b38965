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

The defaults are what a user gets: the simulator's default calibration design
(``calibration_tilts()``: 10 tilts of 80″ and a levelled cycle, chosen by the design rule of
docs/tilt-calibration.md) under the budget's default error common to a cycle (0.04″ of
anomalous refraction, ``--cycle-sigma``). The goal (0.1 % and 0.05°) is checked per run
(its three σ, ``TiltCalibration.goal()``) and over the runs (RMS and worst error), beside
the σ the design rule predicts (``tiltcal.design_sigma``) with the runs' own axis σ.

    nice -n 10 env PYTHONPATH=. python benchmarks/bench_tilt_calibration.py [--n 30]
        [--settings 10] [--tilt 80] [--cycle-sigma 0.04] [--hold-cycle-sigma 0] [--no-pool]
        [--seed0 1] [--workers 2]
"""

import argparse
import math

import numpy as np


def one_run(job):
    """One calibration run and the 3″-tilt cycle fitted before/after: a dict of results."""
    seed, a = job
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
    true = true_tiltmeter(a)
    tabs = calibration_star_tables(cam, calibration_tilts(a.settings, a.tilt), true,
                                   cycle_sigma_arcsec=a.cycle_sigma, seed=seed)
    axes = cycle_axes([(str(i), t, model0) for i, t in enumerate(tabs)], pool=not a.no_pool)
    cal = calibrate(axes, estimate_axis_scale=a.axis_scale,
                    cycle_sigma_arcsec=a.hold_cycle_sigma)
    out = {"seed": seed, "cycle_sigma": cal.cycle_sigma_arcsec, "err": {}, "sig": {},
           "goal": cal.goal()}
    for k in KEYS:
        out["err"][k] = getattr(cal.tiltmeter, k) - getattr(true, k)
        out["sig"][k] = cal.tiltmeter_sigma[k]
    # a normal cycle with the paper's 3″ axis tilt, the same tiltmeters
    cphi = math.cos(math.radians(cam.lat_deg))
    az = math.radians(40.0)
    (tab,) = calibration_star_tables(cam, [[3 * math.sin(az), 3 * math.cos(az)]], true,
                                     seed=10_000 + seed)
    fix = []
    for tm in (Tiltmeter(), cal.tiltmeter):
        t = tab.copy()
        raw = np.asarray(tab.meta["raw_readings_arcsec"])
        rx, ry = tm.correct(raw[:, 0], raw[:, 1])
        k = np.array([int(f[-2:]) for f in tab["frame"]])
        t["tilt_x"], t["tilt_y"] = rx[k], ry[k]
        sol = fit_cycle(t, model0, per_frame=False)
        fix.append(((sol.model.lon_deg - cam.lon_deg) * 3600 * cphi,
                    (sol.model.lat_deg - cam.lat_deg) * 3600))
        s = sol.station()
    out["fix_raw"], out["fix_cal"] = fix
    out["fix_sig"] = (s["sigma_lon_arcsec"], s["sigma_lat_arcsec"])
    return out


KEYS = ("scale_x", "scale_y", "rotation_x_deg", "rotation_y_deg")


def true_tiltmeter(a):
    from zenith_astrometry.frames import Tiltmeter

    return Tiltmeter(scale_x=1 + a.scale_error, scale_y=1 + a.scale_error * 0.6,
                     rotation_x_deg=0.4, rotation_y_deg=-0.25)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=30, help="calibration runs (seeds seed0..)")
    ap.add_argument("--settings", type=int, default=10, help="deliberate tilts per run (10)")
    ap.add_argument("--tilt", type=float, default=80.0, help="deliberate tilt (arcsec; 80)")
    ap.add_argument("--scale-error", type=float, default=0.01,
                    help="true scale − 1 of tiltmeter X (default 0.01: 1 %% low; Y 0.6 of it)")
    ap.add_argument("--axis-scale", action="store_true",
                    help="also estimate a factor on the image fits' covariances")
    ap.add_argument("--cycle-sigma", type=float, default=0.04,
                    help="inject an error common to each cycle (arcsec per axis; 0.04: the "
                    "budget's default common anomalous refraction)")
    ap.add_argument("--hold-cycle-sigma", type=float, default=None,
                    help="hold the calibration's cycle-common σ (default: estimate it)")
    ap.add_argument("--no-pool", action="store_true",
                    help="each cycle's own per-frame error components (not pooled)")
    ap.add_argument("--seed0", type=int, default=1, help="first seed")
    ap.add_argument("--workers", type=int, default=1, help="processes (one run each)")
    a = ap.parse_args(argv)

    from zenith_astrometry.tiltcal import GOAL_ROTATION_DEG, GOAL_SCALE, design_sigma

    jobs = [(seed, a) for seed in range(a.seed0, a.seed0 + a.n)]
    if a.workers > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        with ProcessPoolExecutor(max_workers=a.workers, mp_context=ctx) as ex:
            runs = list(ex.map(one_run, jobs))
    else:
        runs = [one_run(j) for j in jobs]
    true = true_tiltmeter(a)
    for r in runs:
        print(f"seed {r['seed']:4d}: scale_x {r['err']['scale_x']:+.5f} ± "
              f"{r['sig']['scale_x']:.5f}, rot_x {r['err']['rotation_x_deg']:+.4f}° ± "
              f"{r['sig']['rotation_x_deg']:.4f}°; fix error raw ({r['fix_raw'][0]:+.4f}, "
              f"{r['fix_raw'][1]:+.4f})″, calibrated ({r['fix_cal'][0]:+.4f}, "
              f"{r['fix_cal'][1]:+.4f})″; cycle σ {r['cycle_sigma']:.4f}″; goal "
              f"{'met' if r['goal']['met'] else 'NOT met'}")
    n = a.n
    csig = [r["cycle_sigma"] for r in runs]
    print(f"\n{n} runs (seeds {a.seed0}..{a.seed0 + n - 1}), {a.settings} tilts of {a.tilt}″ + "
          f"a levelled cycle, 16 frames each; true scale_x {true.scale_x}, scale_y "
          f"{true.scale_y}, rotation_x {true.rotation_x_deg}°, rotation_y "
          f"{true.rotation_y_deg}°; injected cycle-common error {a.cycle_sigma}″, "
          "calibration's cycle σ "
          + ("estimated" if a.hold_cycle_sigma is None else f"held at {a.hold_cycle_sigma}″")
          + f": median {np.median(csig):.4f}″, mean {np.mean(csig):.4f}″")
    ok = True
    for k in KEYS:
        e = np.array([r["err"][k] for r in runs])
        p = e / np.array([r["sig"][k] for r in runs])
        goal = GOAL_SCALE if k.startswith("scale") else GOAL_ROTATION_DEG
        worst = float(np.max(np.abs(e)))
        ok &= worst <= goal
        unit, f = ("%", 100.0) if k.startswith("scale") else ("°", 1.0)
        print(f"  {k:15s} RMS error {f * np.sqrt(np.mean(e**2)):.4f}{unit}  worst |error| "
              f"{f * worst:.4f}{unit} (goal {f * goal:g}{unit}: "
              f"{'within' if worst <= goal else 'MISSED'}; within in "
              f"{100 * np.mean(np.abs(e) <= goal):.0f} % of runs)  pulls mean {p.mean():+.2f} "
              f"scatter {p.std(ddof=1):.2f} (± {1 / math.sqrt(n):.2f}, "
              f"± {1 / math.sqrt(2 * (n - 1)):.2f})")
    met = np.mean([r["goal"]["met"] for r in runs])
    d = [r["goal"]["design"] for r in runs if r["goal"]["design"] is not None]
    if d:
        pr = design_sigma(a.settings, a.tilt,
                          axis_sigma_arcsec=float(np.median([x["axis_sigma_arcsec"] for x in d])),
                          cycle_sigma_arcsec=a.cycle_sigma)
        print(f"  design rule (median axis σ of the cycles {pr['axis_sigma_arcsec']:.4f}″, "
              f"s_c {pr['cycle_sigma_arcsec']}″): σ(scale) {100 * pr['sigma_scale']:.4f} %, "
              f"σ(orientation) {pr['sigma_rotation_deg']:.4f}° — "
              f"{'meets' if pr['meets_goal'] else 'does not meet'} the goal at 3σ")
    print(f"  goal reached (3σ of every value within it) in {100 * met:.0f} % of the runs")
    fr = np.array([r["fix_raw"] for r in runs])
    fc = np.array([r["fix_cal"] for r in runs])
    fs = np.array([r["fix_sig"] for r in runs])
    for name, f in (("readings as they are", fr), ("calibrated", fc)):
        print(f"  fix error, {name:21s}: mean ({f[:, 0].mean():+.4f}, {f[:, 1].mean():+.4f})″ "
              f"± ({f[:, 0].std(ddof=1) / math.sqrt(n):.4f}, "
              f"{f[:, 1].std(ddof=1) / math.sqrt(n):.4f})″ (Λ·cos Φ, Φ)")
    print(f"  median fix σ ({np.median(fs[:, 0]):.4f}, {np.median(fs[:, 1]):.4f})″")
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
