"""Detection modes of the sep engine: completeness, false detections, centroids and CPU cost.

  python benchmarks/bench_extraction_detection.py [--size 2048] [--frames 2] [--seed 1]
      [--modes sep,measured,sep@4.9] [--mag-limit 14.5] [--density 1500] [--threshold 5]

Frames from the simulator (``zenith_astrometry.simulate``, the paper's camera at its plate
scale, ``--size``² px: trailed Moffat stars, Poisson sky with a gradient, read noise, integer
ADU, hot pixels, cosmic rays) with synthetic stars from magnitude 8 down to ``--mag-limit``
(well below the 5σ detection limit), so the detection threshold is probed. For each
detection mode of :func:`zenith_astrometry.extraction.extract` (``detection=``) and frame:

* completeness against the truth per magnitude bin: a truth star is found when a detection
  lies within 2 px of its mid-exposure image (``truth_stars.ecsv``);
* false detections per frame: detections farther than 3 px from every truth star, not
  within 1.5 px of a truth hot pixel (``truth.json`` ``image.hot_pixels``) and not flagged
  ``sharp`` — noise peaks and cosmic-ray tracks (the tracks are not in the truth: they are
  the same for every mode);
* the centroid error against the truth (rms per axis) of the found stars with no other
  truth star within 8 px, by SNR bin, and the mean stated σ over it;
* CPU seconds per frame of ``extract`` (``time.process_time``, after a warm-up).

A mode ``NAME@T`` runs detection ``NAME`` at threshold T σ (default ``--threshold``): modes
compared at equal false-detection rates tell a better detector from a shifted threshold.

The frames are written to ``--workdir`` (a temporary folder by default) and reused when
their ``truth.json`` is there with the same settings.
"""

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))

from zenith_astrometry import simulate as S  # noqa: E402
from zenith_astrometry.extraction import FLAGS, extract  # noqa: E402
from zenith_astrometry.frames import read_frame  # noqa: E402


def frames(args):
    sc = S.scenario("paper", size=args.size, keep="scale")
    sc = dataclasses.replace(sc, positions=2, direction="cw", mag_limit=args.mag_limit,
                             faint_star_density_deg2=0.0)
    out = os.path.join(args.workdir, f"det_{args.size}_{args.seed}_{args.mag_limit}_"
                                     f"{args.density}")
    tj = os.path.join(out, "truth.json")
    if not os.path.exists(tj):
        stars = S.synthetic_star_field(sc, seed=args.seed, density_deg2=args.density,
                                       mag_min=8.0)
        t0 = time.perf_counter()
        S.simulate_cycle(sc, out, seed=args.seed, stars=stars, workers=1, progress=False)
        print(f"(simulated 2 frames of {args.size}² in {time.perf_counter() - t0:.0f} s: "
              f"{out})", file=sys.stderr)
    with open(tj) as fh:
        truth = json.load(fh)
    from astropy.table import Table

    stars = Table.read(os.path.join(out, "truth_stars.ecsv"))
    files = [os.path.join(out, f["file"]) for f in truth["frames"]][:args.frames]
    return files, truth, stars


def run(args):
    from scipy.spatial import cKDTree

    files, truth, stars = frames(args)
    hp = truth["image"].get("hot_pixels", {"x": [], "y": []})
    hot = np.column_stack([hp["x"], hp["y"]]) if len(hp["x"]) else np.empty((0, 2))
    modes = args.modes.split(",")
    bins = np.arange(8.0, args.mag_limit + 0.5, 0.5)
    snr_bins = [0, 5, 10, 20, 50, 200, 1e9]
    res = {m: {"found": np.zeros(len(bins) - 1), "n": np.zeros(len(bins) - 1), "false": [],
               "cpu": [], "err": [[] for _ in snr_bins[1:]],
               "stated": [[] for _ in snr_bins[1:]]} for m in modes}
    for k, path in enumerate(files):
        fr = read_frame(path)
        st = stars[np.asarray(stars["frame"]) == k]
        sxy = np.column_stack([st["x_mid"], st["y_mid"]])
        h, w = fr.shape
        on = (sxy[:, 0] > 3) & (sxy[:, 0] < w - 4) & (sxy[:, 1] > 3) & (sxy[:, 1] < h - 4)
        # isolated: no other truth star within 8 px (for the centroid errors)
        d2, _ = cKDTree(sxy).query(sxy, k=2)
        alone = (d2[:, 1] > 8.0)[on]
        for m in modes:
            mode, _, thr = m.partition("@")
            thr = float(thr) if thr else args.threshold
            extract(fr, detection=mode, threshold=thr)  # warm-up (imports, caches)
            c0 = time.process_time()
            t = extract(fr, detection=mode, threshold=thr)
            r = res[m]
            r["cpu"].append(time.process_time() - c0)
            dxy = np.column_stack([t["x"], t["y"]])
            tree = cKDTree(dxy)
            d, j = tree.query(sxy[on])
            found = d < 2.0
            mag = np.asarray(st["mag"], float)[on]
            r["n"] += np.histogram(mag, bins)[0]
            r["found"] += np.histogram(mag[found], bins)[0]
            ds, _ = cKDTree(sxy).query(dxy)
            dh = cKDTree(hot).query(dxy)[0] if len(hot) else np.full(len(dxy), np.inf)
            sharp = (np.asarray(t["flags"]) & FLAGS["sharp"]) != 0
            r["false"].append(int(((ds > 3.0) & (dh > 1.5) & ~sharp).sum()))
            jj = j[found]
            ex = np.asarray(t["x"])[jj] - sxy[on][found, 0]
            ey = np.asarray(t["y"])[jj] - sxy[on][found, 1]
            snr = np.asarray(t["snr"])[jj]
            sig = np.hypot(np.asarray(t["sigma_x"])[jj], np.asarray(t["sigma_y"])[jj]) / 2**0.5
            clean = ((np.asarray(t["flags"])[jj] & (FLAGS["blended"] | FLAGS["saturated"]
                                                   | FLAGS["edge"])) == 0) & alone[found]
            for b in range(len(snr_bins) - 1):
                s = clean & (snr >= snr_bins[b]) & (snr < snr_bins[b + 1])
                r["err"][b].extend(np.concatenate([ex[s], ey[s]]).tolist())
                r["stated"][b].extend(sig[s].tolist())
        print(f"frame {k}: done", file=sys.stderr)
    print(f"\n{len(files)} frame(s) {args.size}², stars 8 … {args.mag_limit} mag "
          f"({args.density}/deg²), threshold {args.threshold} σ")
    print("completeness (found / on the frame) per magnitude bin:")
    print(f"{'mag':>11} {'n':>6} " + " ".join(f"{m:>12}" for m in modes))
    for i in range(len(bins) - 1):
        n = res[modes[0]]["n"][i]
        if n == 0:
            continue
        cols = []
        for m in modes:
            f = res[m]["found"][i] / n
            cols.append(f"{f:.3f}±{(max(f * (1 - f), 1.0 / n) / n) ** 0.5:.3f}")
        print(f"{bins[i]:5.1f}–{bins[i + 1]:4.1f} {int(n):6d} " + " ".join(
            f"{c:>12}" for c in cols))
    print("\nfalse detections per frame (not a truth star, hot pixel or sharp): "
          + ", ".join(f"{m} {np.mean(res[m]['false']):.1f} {res[m]['false']}" for m in modes))
    print("\ncentroid error (rms per axis, px) / mean stated σ, by SNR:")
    print(f"{'SNR':>10} " + " ".join(f"{m:>22}" for m in modes))
    for b in range(len(snr_bins) - 1):
        cols = []
        for m in modes:
            e = np.asarray(res[m]["err"][b])
            if len(e) < 4:
                cols.append("—")
                continue
            rms = float(np.sqrt(np.mean(e**2)))
            cols.append(f"{rms:.4f} / {np.mean(res[m]['stated'][b]):.4f} (n {len(e) // 2})")
        print(f"{snr_bins[b]:4.0f}–{snr_bins[b + 1]:<5.0f} " + " ".join(
            f"{c:>22}" for c in cols))
    print("\nCPU s per frame (extract): " + ", ".join(
        f"{m} {np.mean(res[m]['cpu']):.2f}" for m in modes))
    try:
        print(f"(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
    except OSError:
        pass


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=int, default=2048)
    p.add_argument("--frames", type=int, default=2, choices=(1, 2))
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--modes", default="sep,measured")
    p.add_argument("--mag-limit", type=float, default=14.5)
    p.add_argument("--density", type=float, default=1500.0, help="stars per deg²")
    p.add_argument("--threshold", type=float, default=5.0)
    p.add_argument("--workdir", default=None)
    args = p.parse_args()
    if args.workdir is None:
        args.workdir = os.path.join(tempfile.gettempdir(), "zenith_bench_detection")
    os.makedirs(args.workdir, exist_ok=True)
    run(args)


if __name__ == "__main__":
    main()
