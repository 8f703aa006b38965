"""The paper's Table 5 error parameters injected into simulated 16-frame cycles: recovery.

    PYTHONPATH=. python benchmarks/bench_solver_table5.py [--n 200] [--stars 100]

Set-up of the design note (f = 600 mm, 9 µm, 4096², 108° E / 33° N, 8 symmetric positions
CW + CCW). Injected: ΔΛ = 1.27″, ΔΦ = 2.36″ (station against the nominal/initial values),
Δf = 0.30 mm, Δx′ = 2.32 px, Δy′ = −1.09 px (pivot against the sensor centre) and a turntable
error Δβ = +5.04″ on the clockwise, −5.04″ on the counter-clockwise frames; centroid noise
0.1 px, per-frame common error 0.08″. For each parameter: mean and scatter of the pulls
(estimate − truth)/σ and the fraction within 3σ, for the default solver (lm, REML) and the
paper's iteration; then the time per cycle fit for 30, 100 and 200 stars per frame.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
from tqdm import tqdm

from zenith_astrometry.camera import CameraModel
from zenith_astrometry.simstars import cycle_rotations, simulate_star_table
from zenith_astrometry.solver import fit_cycle

T5 = {"dlon": 1.27, "dlat": 2.36, "dfocal": 0.30, "dxc": 2.32, "dyc": -1.09}
NOM = CameraModel(lon_deg=108.0, lat_deg=33.0)
TRUTH = NOM.replace(lon_deg=108.0 + T5["dlon"] / 3600, lat_deg=33.0 + T5["dlat"] / 3600,
                    focal_mm=600.0 + T5["dfocal"], xc=NOM.xc + T5["dxc"],
                    yc=NOM.yc + T5["dyc"])
DBETA = np.where(np.arange(16) < 8, 5.04, -5.04)


def one(seed, stars, mode):
    t = simulate_star_table(TRUTH, cycle_rotations(), n_per_frame=stars, sigma_px=0.1,
                            frame_sigma_arcsec=0.08, dbeta_arcsec=DBETA, seed=seed)
    t0 = time.perf_counter()
    sol = fit_cycle(t, NOM, mode=mode, per_frame=False)
    dt = time.perf_counter() - t0
    tab = {r["key"]: (r["value"], r["sigma"]) for r in sol.error_table()}
    pulls = {k: (tab[k][0] - v) / tab[k][1] for k, v in T5.items()}
    db = np.array(sol.parameters["dbeta_arcsec"])
    sdb = np.array(sol.sigma["dbeta_arcsec"])
    pulls["dbeta"] = (db - DBETA) / sdb
    return pulls, dt, tab


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--stars", type=int, default=100)
    args = ap.parse_args(argv)
    print(f"{args.n} cycles, {args.stars} stars/frame, σ = 0.1 px, σ_f = 0.08″")
    for mode in ("lm", "paper"):
        acc = {k: [] for k in [*T5, "dbeta"]}
        times = []
        last = None
        for seed in tqdm(range(args.n), desc=mode, file=sys.stderr, leave=False):
            p, dt, tab = one(seed, args.stars, mode)
            times.append(dt)
            last = tab
            for k, v in p.items():
                acc[k].append(v)
        print(f"mode {mode}: {np.mean(times) * 1000:.0f} ms per fit")
        print(f"  {'parameter':<8} {'truth':>8} {'example':>18} {'mean pull':>10} "
              f"{'sd pull':>8} {'within 3σ':>10}")
        for k in [*T5, "dbeta"]:
            a = np.concatenate([np.atleast_1d(x) for x in acc[k]])
            ex = (f"{last[k][0]:8.3f} ± {last[k][1]:.3f}" if k in last else "per frame")
            tr = f"{T5[k]:8.2f}" if k in T5 else "  ±5.04"
            print(f"  {k:<8} {tr:>8} {ex:>18} {a.mean():10.3f} {a.std(ddof=1):8.3f} "
                  f"{np.mean(np.abs(a) < 3):10.4f}")
    print("time per 16-frame cycle fit (lm, REML, robust, per-frame fixes included):")
    for stars in (30, 100, 200):
        t = simulate_star_table(TRUTH, cycle_rotations(), n_per_frame=stars, sigma_px=0.1,
                                frame_sigma_arcsec=0.08, dbeta_arcsec=DBETA, seed=1)
        t0 = time.perf_counter()
        for _ in range(5):
            fit_cycle(t, NOM)
        print(f"  {stars:4d} stars/frame: {(time.perf_counter() - t0) / 5 * 1000:7.1f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
