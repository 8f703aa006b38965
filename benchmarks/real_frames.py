"""Identification of every real frame against the reference solutions (issue 11 must-show).

  python benchmarks/real_frames.py [--data DIR] [--method sep|photutils] [--store PATH]
      [--markdown]

Every frame under the real-data folder (globbed; tests/realcheck.py): from ``--radec`` at
the reference centre and ``--scale`` (the reference's) only. astrometry.net frames: our
matched count against the ``.corr`` count, the largest deviation of our identified stars
inside the hull of the ``.corr`` stars from the reference WCS (bound max(3 px, 4 × their
rms)), the TAN-SIP rms of our stars against theirs (the 2-D rms of their ``.corr`` stars
through their WCS), and both on equal terms (each in-sample RMS divided by √(1 − p/2n), p its
fit's parameters, n its stars: the unbiased per-star scatter; the must-show bound
max(theirs, 0.7 px) applies to these, tests/realcheck.py); tetra3 frames (cedar-solve 0.5.1): centre
and roll differences, the largest residual (≤ 1 px), rms against theirs (RMSE/scale). The
decision: ln odds against chance, the threshold (ln 1e9 + ln trials) and the second-best
hypothesis. ``--markdown`` prints the table of docs/frames.md.
"""

import argparse
import os
import sys
import warnings

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

import realcheck  # noqa: E402


def _f(v, fmt):
    return "—" if v is None else format(v, fmt)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=os.environ.get("ZENITH_REAL_DATA",
                                                    "/work/shared/data/real"))
    p.add_argument("--method", choices=("sep", "photutils"), default="sep")
    p.add_argument("--store", help="catalogue store (default location otherwise)")
    p.add_argument("--markdown", action="store_true")
    args = p.parse_args()
    warnings.simplefilter("ignore")
    rows = []
    for path in realcheck.astrometry_net_frames(args.data):
        rows.append(realcheck.check_astrometry_net(path, method=args.method,
                                                   store=args.store))
    for path, ref in realcheck.tetra3_frames(args.data):
        rows.append(realcheck.check_tetra3(path, ref, method=args.method, store=args.store))
    if args.markdown:
        print(f"| frame ({args.method}) | matched ours / ref | max dev. in hull (px) / bound "
              "| rms ours / ref (px) | equal terms ours / ref (px) "
              "| Δcentre ″ / Δroll ° / max resid px | ln odds / "
              "threshold (trials) | 2nd best | t identify s | must-show |")
        print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        name = os.path.relpath(r["frame"], args.data)
        bad = realcheck.failures(r)
        if r["kind"] == "astrometry.net":
            dev = f"{r['max_dev_px']:.2f} / {r['dev_bound_px']:.2f}"
            t3 = "—"
        else:
            dev = "—"
            t3 = (f"{r['d_centre_arcsec']:.2f} / {r['d_roll_deg']:+.3f} / "
                  f"{r['max_resid_px']:.2f}")
        if args.markdown:
            print(f"| {name} | {r['n_ours']} / {r['n_ref']} | {dev} | "
                  f"{r['rms_ours']:.3f} / {r['rms_ref']:.3f} | "
                  f"{r['rms_ours_eq']:.3f} / {r['rms_ref_eq']:.3f} | {t3} | "
                  f"{r['log_odds']:.1f} / {r['threshold']:.1f} ({r['trials']}) | "
                  f"{_f(r['second_log_odds'], '.1f')} | {r['t_identify_s']:.2f} | "
                  f"{'pass' if not bad else 'FAIL: ' + '; '.join(bad)} |")
        else:
            print(f"{name:60} ours {r['n_ours']:4d} ref {r['n_ref']:3d}  dev {dev:>13}  "
                  f"rms {r['rms_ours']:.3f}/{r['rms_ref']:.3f} "
                  f"eq {r['rms_ours_eq']:.3f}/{r['rms_ref_eq']:.3f}  {t3:>24}  "
                  f"lnL {r['log_odds']:7.1f} thr {r['threshold']:5.1f} "
                  f"2nd {_f(r['second_log_odds'], '.1f'):>6}  t {r['t_identify_s']:.2f}s  "
                  f"{'ok' if not bad else bad}")


if __name__ == "__main__":
    main()
