"""Wrong pairs of the prediction path with a nominal focal length off (issue 11: never a
wrong match).

  python benchmarks/prediction_scale_errors.py [--seeds 20] [--tolerance 0.1]

The star tables of tests/test_predict.py (50 catalogued stars + 16 spurious detections on
a 1024 × 768 frame, the site start), the nominal camera's focal length × each factor in
the range ``--tolerance`` admits and θ₀ right or 0.7° off, identified by
``identify_frame(scale_tolerance=…)``: frames, refused, pairs, wrong pairs, frames with a
wrong pair, the fewest stars matched, the path used (prediction / pattern).
"""

import argparse
import os
import sys
import time
import warnings

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--tolerance", type=float, default=0.1)
    args = p.parse_args()
    warnings.simplefilter("ignore")
    from test_predict import SHAPE, _frame

    from zenith_astrometry.exceptions import SolveError
    from zenith_astrometry.identify import identify_frame

    t = args.tolerance
    factors = [1 / (1 + t), 1 / (1 + 0.7 * t), 1 / (1 + 0.5 * t), 1 / (1 + 0.3 * t),
               1 + 0.3 * t, 1 + 0.5 * t, 1 + 0.7 * t, 1 + 0.9 * t, 1 + t]
    n = refused = pairs = wrong = bad_frames = 0
    fewest = None
    paths = {}
    t0 = time.perf_counter()
    for seed in range(args.seeds):
        for ff in factors:
            for th in (30.0, 30.7):
                det, site, tm, cat, nominal = _frame({"focal_mm": 200.0 * ff,
                                                      "theta0_deg": th}, seed=seed)
                n += 1
                try:
                    res = identify_frame(det, SHAPE, site=site, time=tm, camera=nominal,
                                         catalog=cat, scale_tolerance=t)
                except SolveError:
                    refused += 1
                    continue
                got = np.array(["" if c is None else c for c in res.stars["catalog_id"]])
                row = {round(float(v), 9): i for i, v in enumerate(det["x"])}
                truth = np.asarray(det["truth"])[[row[round(float(v), 9)]
                                                  for v in res.stars["x"]]]
                ok = got != ""
                nw = int((got[ok] != truth[ok]).sum())
                pairs += int(ok.sum())
                wrong += nw
                bad_frames += nw > 0
                fewest = int(ok.sum()) if fewest is None else min(fewest, int(ok.sum()))
                m = res.decision.get("method", "pattern")
                paths[m] = paths.get(m, 0) + 1
    print(f"scale tolerance {t}: focal factors {', '.join(f'{f:.3f}' for f in factors)}; "
          f"θ₀ 0 / 0.7° off; seeds 0–{args.seeds - 1}")
    print(f"frames {n}, refused {refused}, pairs {pairs}, wrong pairs {wrong} "
          f"(in {bad_frames} frames), fewest matched {fewest} of 50, paths {paths}, "
          f"{time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
