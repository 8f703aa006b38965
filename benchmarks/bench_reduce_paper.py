"""End to end on the full-size `paper` scenario: simulate a 16-frame cycle, reduce it.

    PYTHONPATH=. python benchmarks/bench_reduce_paper.py [--seed 7] [--workdir /tmp/zbench]

Prints the wall times, the fix against the truth (pulls), the TAN-based fix, the error
parameters, the error budget, and the realised per-frame common errors of the simulation
(mean anomalous refraction and tiltmeter noise over the cycle, from truth.json): the
fix error should equal minus their mean (a common shift of the stars is an opposite shift of
the station) — what is left is the solver's own error. Synthetic catalogue stars (the
embedded catalogue's density) so that no catalogue store is needed.
"""

from __future__ import annotations

import argparse
import glob
import json
import math
import os
import time

import numpy as np

from zenith_astrometry.reduce import reduce_cycle
from zenith_astrometry.simulate import scenario, simulate_cycle, synthetic_star_field


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--workdir", default="/tmp/zenith_bench_reduce")
    args = ap.parse_args(argv)
    sc = scenario("paper")
    sim_dir = os.path.join(args.workdir, f"sim{args.seed}")
    out_dir = os.path.join(args.workdir, f"red{args.seed}")
    t0 = time.time()
    cat = synthetic_star_field(sc, seed=1)
    simulate_cycle(sc, sim_dir, seed=args.seed, stars=cat)
    t1 = time.time()
    res = reduce_cycle(sorted(glob.glob(os.path.join(sim_dir, "frame_*.fits"))), out_dir,
                       catalog=cat)
    t2 = time.time()
    d = res.doc
    with open(os.path.join(sim_dir, "truth.json")) as fh:
        truth = json.load(fh)
    tr, st = truth["station"], d["station"]
    c = math.cos(math.radians(tr["lat_deg"]))
    err_lat = (st["lat_deg"] - tr["lat_deg"]) * 3600
    err_lon = (st["lon_deg"] - tr["lon_deg"]) * 3600 * c
    print(f"simulate {t1 - t0:.0f} s, reduce {t2 - t1:.0f} s; {d['n_frames']} frames, "
          f"{d['n_stars']} stars, {len(d['rejected'])} rejected, RMS {d['rms_px']:.4f} px")
    print(f"fix error  Φ {err_lat:+.4f}″ ± {st['sigma_lat_arcsec']:.4f}″ (pull "
          f"{err_lat / st['sigma_lat_arcsec']:+.2f})   Λ·cos Φ {err_lon:+.4f}″ ± "
          f"{st['sigma_lon_arcsec']:.4f}″ (pull {err_lon / st['sigma_lon_arcsec']:+.2f})")
    if d["tan_fix"]:
        tf = d["tan_fix"]
        print(f"TAN-based fix error  Φ {(tf['lat_deg'] - tr['lat_deg']) * 3600:+.3f}″   "
              f"Λ·cos Φ {(tf['lon_deg'] - tr['lon_deg']) * 3600 * c:+.3f}″ "
              "(no tiltmeter correction, no shared model)")
    print(f"per-frame error σ_f {d['frame_sigma_arcsec']:.4f}″ (simulated: anomalous "
          f"refraction {truth['errors']['anomalous_refraction_arcsec']}″, tiltmeters "
          f"{truth['errors']['tiltmeter_noise_arcsec']}″), σ scale {d['sigma_scale']:.3f}, "
          f"floor {d['floor_px']:.4f} px")
    fr = truth["frames"]
    ar = np.array([[f["anomalous_refraction_east_arcsec"], f["anomalous_refraction_north_arcsec"]]
                   for f in fr])
    print(f"realised mean anomalous refraction east/north {ar[:, 0].mean():+.4f}″ / "
          f"{ar[:, 1].mean():+.4f}″ (each frame's stars shifted; the station error is about "
          "minus this plus the tiltmeter-noise mean)")
    for k, v in d["error_parameters"].items():
        print(f"  {k:<10} {v['value']:+10.4f} ± {v['sigma']:.4f} {v['unit']}")
    b = d["error_budget"]
    print(f"σ_Φ predicted from centroids {b['predicted']['sigma_lat_arcsec']:.4f}″, achieved "
          f"{b['achieved']['sigma_lat_arcsec']:.4f}″")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
