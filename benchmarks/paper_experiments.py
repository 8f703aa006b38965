"""The paper's positioning experiments end to end (its Figs. 7 and 8 and its precision table).

For each error case (none, dbeta, tilt, focal, principal-point, composite; docs/simulator.md)
simulate N cycles (seeds 1..N; 16 frames, real catalogue stars, anomalous refraction and
jitter as in the ``paper`` scenario), reduce every cycle through the full chain
(``zenith_astrometry.chain.reduce_cycle``, the one chain behind ``reduce``, ``annotate``,
``campaign``, the stage API and the demo) and compute the station fix

* **with compensation**: the compensator (all of Δβ_k, Λ, Φ, f, pivot, θ₀ fitted);
* **without compensation**: the same stars and apparent places, only Λ, Φ and θ₀ fitted with
  the nominal camera (header focal length, pivot at the sensor centre, Δβ = 0), as a
  reduction that ignores the error factors would do.

Writes per case a plot of the fix per cycle (Λ and Φ minus truth, with and without
compensation) and a Markdown table of the precision (RMS of fix − truth over the cycles,
arcsec on the sky) into ``--out``:

    python benchmarks/paper_experiments.py --out out/experiments [--n 8] [--size 1024]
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

CASES = ["none", "dbeta", "tilt", "focal", "principal-point", "composite"]


def uncompensated_fix(stars, solution):
    """Λ, Φ, θ₀ fitted with the nominal camera (no error parameters); returns (lon, lat)."""
    from scipy.optimize import least_squares

    from zenith_astrometry.camera import FrameState

    nom = solution.nominal.replace(sense=solution.model.sense, parity=solution.model.parity,
                                   axis_x_arcsec=0.0, axis_y_arcsec=0.0, k1=0.0, k2=0.0)
    keep = ~np.asarray(solution.residuals["rejected"], bool)
    t = stars[keep]
    x, y = np.asarray(t["x"], float), np.asarray(t["y"], float)
    sig = np.asarray(t["sigma"], float)
    fs = FrameState(rotation_deg=np.asarray(t["rotation"], float),
                    tilt_x_arcsec=np.asarray(t["tilt_x"], float),
                    tilt_y_arcsec=np.asarray(t["tilt_y"], float))
    lon, lat = np.asarray(t["lon"], float), np.asarray(t["lat"], float)
    m0 = solution.model

    def resid(p):
        m = nom.replace(lon_deg=m0.lon_deg + p[0] / 3600, lat_deg=m0.lat_deg + p[1] / 3600,
                        theta0_deg=m0.theta0_deg + p[2] / 3600)
        px, py = m.project(lon, lat, fs)
        return np.concatenate([(px - x) / sig, (py - y) / sig])

    r = least_squares(resid, np.zeros(3), x_scale=1.0, method="lm")
    return m0.lon_deg + r.x[0] / 3600, m0.lat_deg + r.x[1] / 3600


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--n", type=int, default=8, help="cycles per case")
    ap.add_argument("--size", type=int, default=1024, help="sensor size (field kept)")
    ap.add_argument("--cases", default=",".join(CASES))
    a = ap.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from zenith_astrometry import chain
    from zenith_astrometry.camera import wrap_lon
    from zenith_astrometry.simulate import scenario, simulate_cycle

    os.makedirs(a.out, exist_ok=True)
    results = {}
    t0 = time.perf_counter()
    for case in a.cases.split(","):
        sc = scenario(case, size=a.size if a.size != 4096 else None)
        rec = []
        for seed in range(1, a.n + 1):
            d = tempfile.mkdtemp(prefix="zexp-")
            try:
                cyc = simulate_cycle(sc, d, seed=seed, progress=False)
                red = chain.reduce_cycle(cyc.files, None, chain.ChainOptions(), write=False)
            finally:
                shutil.rmtree(d, ignore_errors=True)
            sol = red.solution
            st = sol.station()
            ulon, ulat = uncompensated_fix(red.stars, sol)
            tr = cyc.truth["station"]
            c = math.cos(math.radians(tr["lat_deg"]))
            rec.append({"seed": seed,
                        "comp_lon": float(wrap_lon(st["lon_deg"] - tr["lon_deg"])) * 3600 * c,
                        "comp_lat": (st["lat_deg"] - tr["lat_deg"]) * 3600,
                        "sigma_lon": st["sigma_lon_arcsec"], "sigma_lat": st["sigma_lat_arcsec"],
                        "unc_lon": float(wrap_lon(ulon - tr["lon_deg"])) * 3600 * c,
                        "unc_lat": (ulat - tr["lat_deg"]) * 3600})
            print(f"{case} seed {seed}: compensated {rec[-1]['comp_lon']:+.3f}/"
                  f"{rec[-1]['comp_lat']:+.3f}″, uncompensated {rec[-1]['unc_lon']:+.3f}/"
                  f"{rec[-1]['unc_lat']:+.3f}″", file=sys.stderr)
        results[case] = rec
        fig, axs = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
        k = [r["seed"] for r in rec]
        for ax, co in zip(axs, ("lon", "lat")):
            ax.plot(k, [r[f"unc_{co}"] for r in rec], "s-", color="C3",
                    label="without compensation")
            ax.errorbar(k, [r[f"comp_{co}"] for r in rec], yerr=[r[f"sigma_{co}"] for r in rec],
                        fmt="o-", color="C0", capsize=2, label="with compensation")
            ax.axhline(0, color="k", lw=0.8)
            ax.set_ylabel(("Λ" if co == "lon" else "Φ") + " − truth (″)")
        axs[0].legend(fontsize=8)
        axs[0].set_title(f"positioning per cycle: case {case}")
        axs[1].set_xlabel("cycle (seed)")
        fig.savefig(os.path.join(a.out, f"fix_per_cycle_{case}.png"), dpi=110,
                    bbox_inches="tight")
        plt.close(fig)

    def rms(v):
        return float(np.sqrt(np.mean(np.square(v))))

    lines = ["| case | Λ without (″) | Φ without (″) | Λ with (″) | Φ with (″) | median σ_Λ | "
             "median σ_Φ |", "|---|---|---|---|---|---|---|"]
    table = {}
    for case, rec in results.items():
        row = {q: rms([r[q] for r in rec]) for q in ("unc_lon", "unc_lat", "comp_lon", "comp_lat")}
        row["median_sigma_lon"] = float(np.median([r["sigma_lon"] for r in rec]))
        row["median_sigma_lat"] = float(np.median([r["sigma_lat"] for r in rec]))
        table[case] = row
        lines.append(f"| {case} | {row['unc_lon']:.3f} | {row['unc_lat']:.3f} | "
                     f"{row['comp_lon']:.3f} | {row['comp_lat']:.3f} | "
                     f"{row['median_sigma_lon']:.3f} | {row['median_sigma_lat']:.3f} |")
    md = ("# The paper's experiments end to end\n\n"
          f"{a.n} cycles per case, {a.size}² frames (field kept), 16 frames per cycle. "
          "RMS over cycles of fix − truth, arcsec on the sky (Λ as (Λ − truth)·cos Φ). "
          "The paper (real cycle, July 2017): 0.30″ / 0.27″ (Λ / Φ) without, 0.24″ / 0.22″ "
          f"with compensation.\n\n" + "\n".join(lines) + "\n\n"
          + "".join(f"![{c}](fix_per_cycle_{c}.png)\n" for c in results)
          + f"\nWall time {time.perf_counter() - t0:.0f} s.\n")
    with open(os.path.join(a.out, "experiments.md"), "w") as f:
        f.write(md)
    with open(os.path.join(a.out, "experiments.json"), "w") as f:
        json.dump({"cases": results, "precision": table, "n": a.n, "size": a.size}, f, indent=1)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
