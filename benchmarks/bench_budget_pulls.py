"""Pulls of the station fix against the statistical and the total σ (issue 13).

Simulated 16-frame cycles (8 positions CW + CCW) of star tables (``simstars``; the paper
camera's plate scale, 30 stars per frame, 0.05 px per star), two cases:

* ``stat``: no cycle-common error, a per-frame error of 0.15 px east–west only (issue 13's
  failing case); pulls (fix − truth) / statistical σ;
* ``total``: every cycle-common term drawn at the budget (``simstars.simulate_budget_cycle``:
  clock 2 ms, UT1 and pole of a 5-day-old prediction, common anomalous refraction 0.04″,
  tiltmeter scale 1 % and orientation 1° on a 3″ axis tilt in a random azimuth, catalogue
  frame 1 mas) and an anisotropic per-frame error (0.10″ east, 0.03″ north); pulls
  (fix − truth) / total σ (and, for comparison, / statistical σ).

Pass: for each of Φ, Λ, |mean| < 0.15 and scatter within 1 ± 0.1 (the issue's bounds;
with N = 400 the standard errors are 0.05 and 0.035).

    nice -n 10 env PYTHONPATH=. python benchmarks/bench_budget_pulls.py --n 400
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from zenith_astrometry.camera import CameraModel
from zenith_astrometry.simstars import cycle_rotations, simulate_budget_cycle
from zenith_astrometry.solver import fit_cycle

NOMINAL = CameraModel(lon_deg=108.0, lat_deg=33.0)
TRUTH = CameraModel(lon_deg=108.0 + 0.9 / 3600, lat_deg=33.0 - 1.7 / 3600, theta0_deg=12.0,
                    sense=-1, parity=-1, xc=2049.8, yc=2046.1, focal_mm=600.3)
BUDGET = {"eop_age_days": 5}


def run(case, n, seed0, components="auto"):
    rot = cycle_rotations()
    east = 0.15 * TRUTH.scale_arcsec
    out = {"total": [], "stat": [], "sigma": [], "frame": []}
    t0 = time.perf_counter()
    for i in range(n):
        if case == "stat":
            t = simulate_budget_cycle(TRUTH, rot, common=False, axis_tilt_arcsec=0.0,
                                      n_per_frame=30, sigma_px=0.05,
                                      frame_sigma_arcsec=(east, 0.0), seed=seed0 + i)
        else:
            t = simulate_budget_cycle(TRUTH, rot, budget=BUDGET, n_per_frame=30,
                                      sigma_px=0.05, frame_sigma_arcsec=(0.10, 0.03),
                                      seed=seed0 + i)
        sol = fit_cycle(t, NOMINAL, per_frame=False, budget=BUDGET,
                        frame_components=components)
        st = sol.station()
        cphi = math.cos(math.radians(st["lat_deg"]))
        e = ((st["lat_deg"] - TRUTH.lat_deg) * 3600,
             (st["lon_deg"] - TRUTH.lon_deg) * 3600 * cphi)
        out["total"].append((e[0] / st["sigma_lat_total_arcsec"],
                             e[1] / st["sigma_lon_total_arcsec"]))
        out["stat"].append((e[0] / st["sigma_lat_arcsec"], e[1] / st["sigma_lon_arcsec"]))
        out["sigma"].append((st["sigma_lat_arcsec"], st["sigma_lon_arcsec"],
                             st["sigma_lat_total_arcsec"], st["sigma_lon_total_arcsec"]))
        out["frame"].append(sol.frame_components)
    dt = (time.perf_counter() - t0) / n
    return {k: np.array(v) for k, v in out.items()}, dt


def report(name, p):
    ok = True
    parts = []
    for k, coord in enumerate(("Φ", "Λ")):
        m, s = float(p[:, k].mean()), float(p[:, k].std(ddof=1))
        good = abs(m) < 0.15 and abs(s - 1) < 0.1
        ok &= good
        parts.append(f"{coord} mean {m:+.3f} scatter {s:.3f}{'' if good else ' (out)'}")
    print(f"  {name}: " + "; ".join(parts))
    return ok


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=400, help="cycles per case (400)")
    ap.add_argument("--seed", type=int, default=100000)
    ap.add_argument("--components", default="auto",
                    help="fit_cycle frame_components (auto, isotropic, directional)")
    args = ap.parse_args(argv)
    ok = True
    for case in ("stat", "total"):
        res, dt = run(case, args.n, args.seed + (0 if case == "stat" else 10**6),
                      args.components)
        frac = np.mean(res["frame"] == "directional")
        sig = res["sigma"]
        print(f"case {case}: {args.n} cycles, {dt * 1000:.0f} ms per cycle; directional "
              f"per-frame components in {100 * frac:.0f} %; median σ (Φ, Λ·cos Φ) "
              f"statistical {np.median(sig[:, 0]):.4f}″ / {np.median(sig[:, 1]):.4f}″, total "
              f"{np.median(sig[:, 2]):.4f}″ / {np.median(sig[:, 3]):.4f}″")
        if case == "stat":
            ok &= report("pulls / statistical σ", res["stat"])
        else:
            ok &= report("pulls / total σ", res["total"])
            report("pulls / statistical σ (for comparison, not a criterion)", res["stat"])
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
