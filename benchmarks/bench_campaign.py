"""Campaign throughput on dask.distributed with 1 and 2 workers (and serial), same fixes.

Run: ``PYTHONPATH=. python benchmarks/bench_campaign.py [--cycles 6] [--size 512]
[--positions 16] [--workdir DIR]``

Simulates ``--cycles`` cycles of one station over a night (the ``paper`` scenario resized to
``--size`` pixels, ``--positions`` frames each, 10 minutes apart, one seed per cycle; not
timed), then reduces the campaign serially, on a LocalCluster of 1 worker and of 2 workers
(single-threaded workers, BLAS pinned to one thread each) and prints the wall time, the
throughput in frames per second (cluster start-up excluded and included), the speed-up of 2
workers over 1 and whether all three runs give identical fixes. The machine's load average
is printed too: other processes on the 2 cores lower the speed-up.
"""

from __future__ import annotations

import os

# One BLAS / OpenMP thread in this process too (before numpy is imported), so that the
# serial run does the same work per core as the pinned workers.
for _k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS"):
    os.environ.setdefault(_k, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from astropy.time import Time, TimeDelta  # noqa: E402


def simulate_night(folder, n_cycles, size, positions):
    from zenith_astrometry import simulate

    t0 = Time("2025-07-15T14:00:00", scale="utc")
    direction = "cw+ccw" if positions == 16 else "cw"
    for k in range(n_cycles):
        start = (t0 + TimeDelta(600.0 * k, format="sec")).isot
        sc = simulate.scenario("paper", size=size, start_utc=start, positions=positions,
                               direction=direction)
        simulate.simulate_cycle(sc, folder, seed=100 + k, workers=2, progress=False,
                                prefix=f"c{k:02d}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cycles", type=int, default=6)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--positions", type=int, default=16, choices=(2, 8, 16))
    ap.add_argument("--workdir", default=None, help="keep the simulated night here")
    ap.add_argument("--no-serial", action="store_true", help="skip the serial run")
    args = ap.parse_args()

    from zenith_astrometry import campaign

    work = args.workdir or tempfile.mkdtemp(prefix="bench-campaign-")
    night = os.path.join(work, "night")
    if not os.path.isdir(night) or not os.listdir(night):
        os.makedirs(night, exist_ok=True)
        t = time.perf_counter()
        simulate_night(night, args.cycles, args.size, args.positions)
        print(f"simulated {args.cycles} cycles x {args.positions} frames of {args.size}^2 px "
              f"in {time.perf_counter() - t:.1f} s (not part of the timing)")
    files = campaign.find_frames([night])
    cycles = campaign.group_cycles([campaign.header_info(f) for f in files])
    n_frames = sum(len(c.files) for c in cycles)
    print(f"{len(cycles)} cycles, {n_frames} frames; load average before: "
          f"{' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    runs = {}
    plan = (("serial", 0), ("1 worker", 1), ("2 workers", 2))
    if args.no_serial:
        plan = plan[1:]
    for label, workers in plan:
        out = os.path.join(work, f"out-{workers}")
        s = campaign.run_campaign(cycles, out, workers=workers, progress=False)
        runs[label] = s
        net = s["wall_s"] - s["startup_s"]
        cpu = sum(c["cpu_s"] or 0.0 for c in s["cycles"])
        s["cores"] = cpu / net
        print(f"{label:>9}: {s['wall_s']:6.1f} s wall ({s['startup_s']:.1f} s start-up), "
              f"{n_frames / net:5.2f} frames/s, {len(cycles) / net * 60:5.1f} cycles/min; "
              f"{s['n_ok']}/{s['n_cycles']} cycles solved; task CPU {cpu:.1f} s = "
              f"{s['cores']:.2f} cores obtained")
    one, two = runs["1 worker"], runs["2 workers"]
    speedup = (one["wall_s"] - one["startup_s"]) / (two["wall_s"] - two["startup_s"])
    speedup_all = one["wall_s"] / two["wall_s"]
    keys = ("lat_deg", "lon_deg", "sigma_lat_arcsec", "sigma_lon_arcsec", "xi_arcsec",
            "eta_arcsec", "n_stars", "n_rejected", "rms_px")
    ref = runs.get("serial", one)
    same = all(a[k] == b[k] == c[k] for a, b, c in zip(ref["cycles"], one["cycles"],
                                                     two["cycles"])
               for k in keys)
    print(f"speed-up 2 workers / 1 worker: {speedup:.2f}x (start-up excluded), "
          f"{speedup_all:.2f}x (included); cores obtained {one['cores']:.2f} -> "
          f"{two['cores']:.2f} (other processes on the machine take the rest)")
    print(f"fixes identical in all {len(runs)} runs: {same}")
    xi = np.array([c["xi_arcsec"] for c in two["cycles"] if c["status"] == "ok"], float)
    eta = np.array([c["eta_arcsec"] for c in two["cycles"] if c["status"] == "ok"], float)
    print(f"per-cycle xi = {np.mean(xi):.3f} +- {np.std(xi, ddof=1):.3f}\" (truth 4.0), "
          f"eta = {np.mean(eta):.3f} +- {np.std(eta, ddof=1):.3f}\" (truth -3.0), "
          f"scatter over {len(xi)} cycles")
    print(f"load average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    print(json.dumps({"speedup": speedup, "speedup_with_startup": speedup_all,
                      "identical": same, "frames": n_frames, "cycles": len(cycles)}))


if __name__ == "__main__":
    main()
