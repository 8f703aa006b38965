"""Monte Carlo of the compensator: pulls of the station fix over >= 1000 fixed seeds.

    PYTHONPATH=. python benchmarks/bench_solver_mc.py [--n 1000] [--stars 30]

Four configurations (issue 5): one frame and a 16-frame cycle (8 positions CW + CCW), each
without and with a per-frame common error (σ_f = 0.1″ per axis on the sky). Star tables are
simulated by unprojecting random pixels with a truth camera (paper set-up: f = 600 mm,
9 µm, 4096², 108° E / 33° N, here with θ₀ = 12°, s = −1, p = −1, pivot off-centre,
f = 600.3 mm); centroid noise 0.1 px. One frame: pivot held at the truth (prior σ 0), σ_f
given (it cannot be estimated there); cycle: σ_f estimated by REML (by direction when the
likelihood ratio asks for it). Prints the mean and scatter of
the pulls (Φ̂ − Φ)/σ_Φ and (Λ̂ − Λ)cos Φ/σ_Λcos Φ with their standard errors, the criterion
|mean| < 0.1 and |scatter − 1| < 0.1, and the time per fit.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np
from tqdm import tqdm

from zenith_astrometry.camera import CameraModel
from zenith_astrometry.simstars import cycle_rotations, simulate_star_table
from zenith_astrometry.solver import fit_cycle

NOMINAL = CameraModel(lon_deg=108.0, lat_deg=33.0)
TRUTH = CameraModel(lon_deg=108.0 + 0.9 / 3600, lat_deg=33.0 - 1.7 / 3600, theta0_deg=12.0,
                    sense=-1, parity=-1, xc=2049.8, yc=2046.1, focal_mm=600.3)


def run(rotations, n, frame_sigma, stars, seed0):
    one = len(rotations) == 1
    m0 = NOMINAL.replace(xc=TRUTH.xc, yc=TRUTH.yc) if one else NOMINAL
    pulls, sf, t_fit, n_rej = [], [], 0.0, 0
    label = f"{len(rotations)} frame(s), σ_f = {frame_sigma}″"
    for seed in tqdm(range(seed0, seed0 + n), desc=label, file=sys.stderr, leave=False):
        t = simulate_star_table(TRUTH, rotations, n_per_frame=stars, sigma_px=0.1,
                                frame_sigma_arcsec=frame_sigma, seed=seed)
        t0 = time.perf_counter()
        # one frame: the pivot is held at the truth, so its prior σ is 0 (docs/solver.md)
        sol = fit_cycle(t, m0, frame_sigma_arcsec=frame_sigma if one else None,
                        per_frame=False, budget={"pivot_sigma_px": 0.0} if one else None)
        t_fit += time.perf_counter() - t0
        st = sol.station()
        cphi = math.cos(math.radians(st["lat_deg"]))
        pulls.append(((st["lat_deg"] - TRUTH.lat_deg) * 3600 / st["sigma_lat_arcsec"],
                      (st["lon_deg"] - TRUTH.lon_deg) * 3600 * cphi / st["sigma_lon_arcsec"]))
        sf.append(sol.frame_sigma_arcsec)
        n_rej += len(sol.rejected)
    p = np.array(pulls)
    return p, np.array(sf), t_fit / n, n_rej


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--stars", type=int, default=30)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    n = args.n
    print(f"N = {n} realisations per configuration, {args.stars} stars/frame, σ = 0.1 px")
    print(f"criterion: |mean| < 0.1 (SE {1 / math.sqrt(n):.3f}), |scatter − 1| < 0.1 "
          f"(SE {1 / math.sqrt(2 * n):.3f})")
    hdr = (f"{'configuration':<28} {'mean Φ':>8} {'sd Φ':>7} {'mean Λ':>8} {'sd Λ':>7} "
           f"{'σ_f est':>8} {'rej':>5} {'ms/fit':>7}  ok")
    print(hdr)
    ok_all = True
    for rot, fs in (([0.0], 0.0), ([0.0], 0.1), (list(cycle_rotations()), 0.0),
                    (list(cycle_rotations()), 0.1)):
        p, sf, tf, nrej = run(rot, n, fs, args.stars, args.seed)
        m, s = p.mean(axis=0), p.std(axis=0, ddof=1)
        ok = bool(np.all(np.abs(m) < 0.1) and np.all(np.abs(s - 1) < 0.1))
        ok_all &= ok
        name = f"{len(rot)} frame(s), σ_f = {fs}″"
        print(f"{name:<28} {m[0]:8.3f} {s[0]:7.3f} {m[1]:8.3f} {s[1]:7.3f} "
              f"{np.mean(sf):8.4f} {nrej:5d} {tf * 1000:7.1f}  {'yes' if ok else 'NO'}")
    print("all criteria met" if ok_all else "SOME CRITERIA FAILED")
    return 0 if ok_all else 1


if __name__ == "__main__":
    raise SystemExit(main())
