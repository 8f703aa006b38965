"""End-to-end accuracy: are the reported σ of the station fix honest?

Simulates N cycles (fixed seeds 1..N) of the ``paper`` scenario (16 frames; real catalogue
stars; all error factors, tilt, anomalous refraction, jitter), reduces each through the full
chain (``zenith_astrometry.chain.reduce_cycle``, the one chain behind ``reduce``, ``annotate``,
``campaign``, the stage API and the demo: extraction, identification, apparent
places, compensator) and prints the pulls (fix − truth) / σ per coordinate: their mean must
satisfy |mean| < 3/√N and their scatter 1 ± 3/√(2N).

    python benchmarks/bench_end_to_end.py [--n 40] [--size 4096] [--out DIR] [--json]

``--size`` below 4096 keeps the field (shorter focal length), so the star count is the same.
"""

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import time

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=40)
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--size", type=int, default=4096)
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--out", default=None, help="keep a per-seed table here (ECSV)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)

    from astropy.table import Table

    from zenith_astrometry import chain
    from zenith_astrometry.camera import wrap_lon
    from zenith_astrometry.simulate import scenario, simulate_cycle

    sc = scenario(a.scenario, size=a.size if a.size != 4096 else None)
    rows = []
    t0 = time.perf_counter()
    for seed in range(a.first_seed, a.first_seed + a.n):
        d = tempfile.mkdtemp(prefix="zbench-")
        try:
            cyc = simulate_cycle(sc, d, seed=seed, progress=False)
            red = chain.reduce_cycle(cyc.files, None, chain.ChainOptions(), write=False)
        finally:
            shutil.rmtree(d, ignore_errors=True)
        st = red.solution.station()
        tr = cyc.truth["station"]
        cphi = math.cos(math.radians(tr["lat_deg"]))
        elat = (st["lat_deg"] - tr["lat_deg"]) * 3600
        elon = float(wrap_lon(st["lon_deg"] - tr["lon_deg"])) * 3600 * cphi
        rows.append((seed, elat, elon, st["sigma_lat_arcsec"], st["sigma_lon_arcsec"],
                     elat / st["sigma_lat_arcsec"], elon / st["sigma_lon_arcsec"],
                     red.solution.n_stars, red.solution.frame_sigma_arcsec))
        print(f"seed {seed:3d}: ΔΦ {elat:+.4f}″ (σ {st['sigma_lat_arcsec']:.4f}) "
              f"ΔΛcosΦ {elon:+.4f}″ (σ {st['sigma_lon_arcsec']:.4f}) "
              f"pulls {rows[-1][5]:+.2f} {rows[-1][6]:+.2f}", file=sys.stderr)
    t = Table(rows=rows, names=("seed", "err_lat_arcsec", "err_lon_arcsec", "sigma_lat_arcsec",
                                "sigma_lon_arcsec", "pull_lat", "pull_lon", "n_stars",
                                "frame_sigma_arcsec"))
    n = len(t)
    out = {"n": n, "size": a.size, "scenario": a.scenario,
           "wall_s": time.perf_counter() - t0,
           "mean_pull_bound": 3 / math.sqrt(n), "scatter_bound": 3 / math.sqrt(2 * n)}
    ok = True
    for c in ("lat", "lon"):
        p = np.asarray(t[f"pull_{c}"])
        out[c] = {"mean_pull": float(p.mean()), "std_pull": float(p.std(ddof=1)),
                  "rms_error_arcsec": float(np.sqrt(np.mean(np.asarray(t[f"err_{c}_arcsec"])
                                                             ** 2))),
                  "median_sigma_arcsec": float(np.median(t[f"sigma_{c}_arcsec"]))}
        out[c]["mean_ok"] = abs(out[c]["mean_pull"]) < out["mean_pull_bound"]
        out[c]["scatter_ok"] = abs(out[c]["std_pull"] - 1) < out["scatter_bound"]
        ok &= out[c]["mean_ok"] and out[c]["scatter_ok"]
    out["pass"] = bool(ok)
    if a.out:
        os.makedirs(a.out, exist_ok=True)
        t.write(os.path.join(a.out, "end_to_end_pulls.ecsv"), overwrite=True)
    if a.json:
        print(json.dumps(out))
    else:
        for c in ("lat", "lon"):
            o = out[c]
            print(f"{c}: mean pull {o['mean_pull']:+.3f} (bound ±{out['mean_pull_bound']:.3f}), "
                  f"scatter {o['std_pull']:.3f} (1 ± {out['scatter_bound']:.3f}), rms error "
                  f"{o['rms_error_arcsec']:.4f}″, median σ {o['median_sigma_arcsec']:.4f}″")
        print(f"N = {n}, size {a.size}, wall {out['wall_s']:.0f} s: "
              f"{'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
