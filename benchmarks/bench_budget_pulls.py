"""Pulls of the station fix against the statistical and the total σ (issue 13), on rendered
frames reduced through the one chain.

Every cycle is rendered by the simulator (``simulate.simulate_cycle``: the ``paper`` scenario
resized to ``--size`` px with the same field, its Table 5 camera errors, a 3″ axis tilt in a
random azimuth read by tiltmeters with 0.05″ noise) and reduced exactly as ``reduce`` does it
(``chain.reduce_frames`` → ``chain.solve_cycle``: extraction, identification against the
catalogue store, apparent places, screening, the cycle fit with its σ budget). Two cases:

* ``stat``: no error common to the cycle; anisotropic per-frame errors (a time-tag jitter
  of ``--jitter-ms`` per frame, which moves the stars along the diurnal motion, i.e.
  east–west only, plus anomalous refraction of ``--ar-east``/``--ar-north`` per frame);
  pulls (fix − truth) / statistical σ.
* ``total``: the same per-frame errors and every cycle-common term drawn once per cycle at
  the budget the reduction states (the ``[budget]`` defaults with ``eop_age_days = 5``):
  a clock offset (2 ms), a UT1 error (5-day prediction, as a rotation about the Earth's axis),
  a pole error (per axis), a catalogue frame rotation (1 mas per axis), anomalous refraction
  common to the cycle (0.04″ per axis), a tiltmeter scale error (1 %) and orientation error
  (1°). Pulls (fix − truth) / total σ (and, for comparison only, / statistical σ).

The truth is the scenario's plumb line (Φ, Λ); Λ errors are on the sky (× cos Φ).
Pass: for each of Φ, Λ, scatter within 1 ± 0.1 and ``|mean|`` < 0.15 (the issue's bounds);
the standard errors of the scatter and the mean are printed beside them.

Cycles run in ``--workers`` processes (one cycle per process, frames serial inside).

    nice -n 10 env PYTHONPATH=. python benchmarks/bench_budget_pulls.py --n 400 --workers 2
    nice -n 10 env PYTHONPATH=. python benchmarks/bench_budget_pulls.py --n 40 --case stat
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time

import numpy as np

#: the reduction's [budget] table (and the level the common errors are drawn at)
BUDGET = {"eop_age_days": 5.0}


def draw_common(rng) -> dict:
    """Cycle-common errors drawn at the budget the reduction states (Scenario fields)."""
    from zenith_astrometry.budget import EARTH_ROTATION_ARCSEC_S, budget_config, eop_sigmas

    cfg = budget_config(BUDGET)
    ut1_ms, pole_mas, _ = eop_sigmas(cfg, None)
    rot = np.zeros(3)
    rot[2] += EARTH_ROTATION_ARCSEC_S * 1e-3 * rng.normal(0.0, ut1_ms)    # UT1 error
    rot[:2] += rng.normal(0.0, pole_mas * 1e-3, 2)                         # pole error
    rot += rng.normal(0.0, cfg["catalog_arcsec"], 3)                       # catalogue frame
    sh = rng.normal(0.0, cfg["refraction_arcsec"], 2)
    return {"clock_offset_ms": float(rng.normal(0.0, cfg["time_offset_ms"])),
            "sky_rotation_arcsec": tuple(float(v) for v in rot),
            "common_refraction_east_arcsec": float(sh[0]),
            "common_refraction_north_arcsec": float(sh[1]),
            "tiltmeter_scale_error": float(rng.normal(0.0, cfg["tilt_scale"])),
            "tiltmeter_rotation_error_deg": float(rng.normal(0.0, cfg["tilt_rotation_deg"]))}


def cycle_scenario(case, seed, args):
    """The scenario of one cycle of a case (its random draws from ``seed``)."""
    from zenith_astrometry import simulate

    rng = np.random.default_rng([int(seed), 13])
    kw = {"positions": args.positions,
          "direction": "cw+ccw" if args.positions == 16 else "cw",
          "time_jitter_ms": args.jitter_ms,
          "anomalous_refraction_east_arcsec": args.ar_east,
          "anomalous_refraction_north_arcsec": args.ar_north,
          "axis_tilt_arcsec": args.axis_tilt,
          "axis_tilt_azimuth_deg": float(rng.uniform(0.0, 360.0)),
          "mag_limit": args.mag_limit}
    if case == "total":
        kw.update(draw_common(rng))
    return simulate.scenario("paper", size=args.size, **kw)


def run_cycle(job) -> dict:
    """Render one cycle into a temporary folder, reduce it through the chain, return the
    errors of the fix and its σ."""
    case, seed, args = job
    from zenith_astrometry import chain, simulate

    sc = cycle_scenario(case, seed, args)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="pulls-", dir=args.tmp) as d:
        cyc = simulate.simulate_cycle(sc, d, seed=int(seed), workers=1, progress=False)
        opts = chain.ChainOptions(instrument={"budget": dict(BUDGET)}, workers=1, tan=False,
                                  plots=False, progress=False,
                                  solver={} if args.components is None else
                                  {"frame_components": args.components})
        try:
            frames, skipped = chain.reduce_frames(cyc.files, opts)
            res = chain.solve_cycle(frames, opts, skipped=skipped)
        except Exception as exc:   # counted and named, never hidden
            return {"case": case, "seed": int(seed), "failed": f"{type(exc).__name__}: {exc}"}
    sol = res.solution
    st = sol.station()
    cphi = math.cos(math.radians(sc.lat_deg))
    e_lat = (st["lat_deg"] - sc.lat_deg) * 3600.0
    dlon = (st["lon_deg"] - sc.lon_deg + 180.0) % 360.0 - 180.0
    e_lon = dlon * 3600.0 * cphi
    return {"case": case, "seed": int(seed), "e_lat": e_lat, "e_lon": e_lon,
            "s_lat": st["sigma_lat_arcsec"], "s_lon": st["sigma_lon_arcsec"],
            "t_lat": st["sigma_lat_total_arcsec"], "t_lon": st["sigma_lon_total_arcsec"],
            "components": sol.frame_components, "n_frames": len(res.frames),
            "n_skipped": len(res.skipped), "n_stars": int(sol.n_stars),
            "frame_east": sol.frame_sigma_east_arcsec,
            "frame_north": sol.frame_sigma_north_arcsec,
            "seconds": time.perf_counter() - t0}


def pull_stats(p) -> dict:
    """Mean and scatter of pulls with their standard errors (normal theory)."""
    p = np.asarray(p, dtype=float)
    n = len(p)
    m, s = float(p.mean()), float(p.std(ddof=1))
    return {"n": n, "mean": m, "se_mean": s / math.sqrt(n), "scatter": s,
            "se_scatter": s / math.sqrt(2.0 * (n - 1))}


def judge(name, rows, kind) -> bool:
    ok = True
    parts = []
    for coord, e, s in (("Φ", "e_lat", f"{kind}_lat"), ("Λ·cos Φ", "e_lon", f"{kind}_lon")):
        st = pull_stats([r[e] / r[s] for r in rows])
        good = abs(st["mean"]) < 0.15 and abs(st["scatter"] - 1.0) < 0.1
        ok &= good
        parts.append(f"{coord} mean {st['mean']:+.3f} ± {st['se_mean']:.3f}, scatter "
                     f"{st['scatter']:.3f} ± {st['se_scatter']:.3f}{'' if good else ' (OUT)'}")
    print(f"  {name}: " + "; ".join(parts))
    return ok


def run_case(case, args):
    jobs = [(case, args.seed + (0 if case == "stat" else 1_000_000) + i, args)
            for i in range(args.n)]
    t0 = time.perf_counter()
    if args.workers > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        from zenith_astrometry import apparent

        apparent.iers_version()
        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        with ProcessPoolExecutor(max_workers=args.workers, mp_context=ctx) as ex:
            rows = list(ex.map(run_cycle, jobs, chunksize=1))
    else:
        rows = [run_cycle(j) for j in jobs]
    wall = time.perf_counter() - t0
    return rows, wall


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=400, help="cycles per case (400)")
    ap.add_argument("--case", choices=("stat", "total", "both"), default="both")
    ap.add_argument("--seed", type=int, default=100000)
    ap.add_argument("--size", type=int, default=512, help="sensor size (px; 512)")
    ap.add_argument("--positions", type=int, default=8, choices=(8, 16),
                    help="frames per cycle (8 clockwise, or 16 = 8 cw + 8 ccw)")
    ap.add_argument("--jitter-ms", type=float, default=10.0,
                    help="σ of the per-frame time-tag error (ms): east–west per-frame error")
    ap.add_argument("--ar-east", type=float, default=0.05,
                    help="σ of the per-frame anomalous refraction east–west (arcsec)")
    ap.add_argument("--ar-north", type=float, default=0.05,
                    help="σ of the per-frame anomalous refraction north–south (arcsec)")
    ap.add_argument("--axis-tilt", type=float, default=3.0, help="axis tilt (arcsec)")
    ap.add_argument("--mag-limit", type=float, default=9.5,
                    help="catalogue depth of the simulated sky (9.5: ≈ 40 stars per frame)")
    ap.add_argument("--components", default=None,
                    choices=("auto", "isotropic", "directional"),
                    help="the solver's frame_components (default: the chain's default)")
    ap.add_argument("--workers", type=int, default=1, help="processes (one cycle each)")
    ap.add_argument("--tmp", default=None, help="folder for the temporary frames")
    ap.add_argument("--json", default=None, help="write every cycle's row to this file")
    args = ap.parse_args(argv)
    ok = True
    all_rows = []
    for case in (("stat", "total") if args.case == "both" else (args.case,)):
        rows, wall = run_case(case, args)
        all_rows += rows
        failed = [r for r in rows if "failed" in r]
        good = [r for r in rows if "failed" not in r]
        print(f"case {case}: {len(good)} of {len(rows)} cycles reduced "
              f"({args.size}² px, {args.positions} frames each), {wall:.0f} s wall, "
              f"{np.mean([r['seconds'] for r in good]):.1f} s per cycle in a worker")
        for r in failed[:5]:
            print(f"  failed seed {r['seed']}: {r['failed']}")
        if not good:
            ok = False
            continue
        frac = np.mean([r["components"] == "directional" for r in good])
        med = {k: float(np.median([r[k] for r in good])) for k in
               ("s_lat", "s_lon", "t_lat", "t_lon", "frame_east", "frame_north", "n_stars")}
        print(f"  directional per-frame components in {100 * frac:.0f} % of cycles; median "
              f"per-frame σ east {med['frame_east']:.3f}″, north {med['frame_north']:.3f}″; "
              f"median stars per cycle {med['n_stars']:.0f}")
        print(f"  median σ (Φ, Λ·cos Φ): statistical {med['s_lat']:.4f}″ / {med['s_lon']:.4f}″,"
              f" total {med['t_lat']:.4f}″ / {med['t_lon']:.4f}″; RMS error "
              f"{math.sqrt(np.mean([r['e_lat']**2 for r in good])):.4f}″ / "
              f"{math.sqrt(np.mean([r['e_lon']**2 for r in good])):.4f}″")
        if case == "stat":
            ok &= judge("pulls / statistical σ", good, "s")
        else:
            ok &= judge("pulls / total σ", good, "t")
            judge("pulls / statistical σ (for comparison, not a criterion)", good, "s")
        if failed:
            ok = False
    if args.json:
        with open(args.json, "w") as f:
            json.dump(all_rows, f, indent=1)
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
