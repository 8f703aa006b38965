"""False-accept rate of the identification decision, measured (issue 11).

  nice -n 10 python benchmarks/bench_false_alarms.py [--groups 100] [--per-group 30]
      [--sparse 0] [--images 1000] [--verify 20000] [--seed 1] [--json OUT]
  nice -n 10 python benchmarks/bench_false_alarms.py --merge A.json B.json … [--json OUT]

(Several runs with different seeds and a share of the trials each, e.g. 4 × ``--groups 25
--images 250 --verify 5000``, can run in parallel and be pooled with ``--merge``: the
elapsed time reported is then the sum of theirs.)

Trials where the right answer is "not identified" (tests/falsealarm.py): full-pipeline
source lists against a wrong field, at a wrong plate scale (10–40 % off) and against a
shuffled catalogue (groups × per-group each, 5–40 stars + up to as many spurious; and
``--sparse`` groups × per-group each of the cheap trials of the CI: 5–10 stars + up to as
many spurious on 512 × 384 px at 40″/px, reported as ``sparse_<kind>``),
small frames of pure noise (hot pixels, cosmic-ray streaks) or of a star field against a
wrong field, and the decision statistic alone on exact chance hypotheses. Reports the
accepted count, the measured false-accept rate with its one-sided 95 % upper bound
(Clopper–Pearson; 3/N for none) beside the stated bound (≤ 1e-9 per frame: accept iff
ln Λ − ln trials ≥ ln 1e9), the largest margin ln Λ − threshold met, and the tail
P(ln Λ ≥ t) of the statistic against its bound e^(−t).
"""

import argparse
import json
import math
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

import falsealarm  # noqa: E402


def upper95(k, n):
    """One-sided 95 % Clopper–Pearson upper bound of a rate with k events in n trials."""
    from scipy.stats import beta

    return 1.0 if k >= n else float(beta.ppf(0.95, k + 1, n - k))


def run(args):
    """The trials of one process: {kind: [(accepted, margin), ...]}, the chance-hypothesis
    statistics, the elapsed time."""
    rng = np.random.default_rng(args.seed)
    rows = {}
    t0 = time.perf_counter()
    for kind in falsealarm.KINDS:
        out = []
        for _ in range(args.groups):
            out += falsealarm.source_list_trials(kind, rng, args.per_group)
        rows[kind] = out
        print(f"{kind}: {len(out)} trials, {sum(a for a, _ in out)} accepted "
              f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
    for kind in falsealarm.KINDS if args.sparse else ():
        out = []
        for _ in range(args.sparse):
            out += falsealarm.source_list_trials(kind, rng, args.per_group, shape=(384, 512),
                                                 scale=40.0, max_real=10)
        rows["sparse_" + kind] = out
        print(f"sparse_{kind}: {len(out)} trials, {sum(a for a, _ in out)} accepted "
              f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
    for kind in ("noise", "stars_wrong_field"):
        out = []
        n_groups = max(1, args.images // 2 // 10)
        for _ in range(n_groups):
            field = falsealarm.wrong_field(rng)
            out += [falsealarm.image_trial(kind, rng, field=field) for _ in range(10)]
        rows[kind] = out
        print(f"{kind}: {len(out)} trials, {sum(a for a, _ in out)} accepted "
              f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
    L = [float(falsealarm.verify_trial(rng)) for _ in range(args.verify)]
    return rows, L, time.perf_counter() - t0


def report(rows, L, elapsed, out_json=None, raw=None):
    L = np.asarray(L, float)
    n_all = sum(len(v) for v in rows.values())
    k_all = sum(a for v in rows.values() for a, _ in v)
    margins = [m for v in rows.values() for _, m in v if m is not None]
    print(f"\n{'trials':22} {'n':>6} {'accepted':>8} {'rate':>8} {'95% upper':>10} "
          f"{'stated':>8} {'max margin (nats)':>18}")
    doc = {"kinds": {}, "elapsed_s": elapsed}
    for kind, v in rows.items():
        if not v:  # a kind this run did not try (e.g. --groups 0)
            continue
        k = sum(a for a, _ in v)
        mm = [m for _, m in v if m is not None]
        print(f"{kind:22} {len(v):6d} {k:8d} {k / len(v):8.1e} {upper95(k, len(v)):10.1e} "
              f"{1e-9:8.0e} {max(mm) if mm else float('nan'):18.1f}")
        doc["kinds"][kind] = {"n": len(v), "accepted": k, "upper95": upper95(k, len(v)),
                              "max_margin": max(mm) if mm else None,
                              "refused_before_scoring": sum(m is None for _, m in v)}
    print(f"{'all':22} {n_all:6d} {k_all:8d} {k_all / n_all:8.1e} "
          f"{upper95(k_all, n_all):10.1e} {1e-9:8.0e} {max(margins):18.1f}")
    print(f"\ndecision statistic on {len(L)} exact chance hypotheses:")
    print(f"{'t (nats)':>9} {'P(ln Λ ≥ t)':>12} {'bound e^-t':>11}")
    tails = []
    for t in (0.5, 1, 2, 3, 5, 7, 10):
        frac = float(np.mean(L >= t))
        tails.append({"t": t, "frac": frac, "bound": math.exp(-t)})
        print(f"{t:9.1f} {frac:12.2e} {math.exp(-t):11.2e}")
    print(f"largest ln Λ: {L.max():.2f}; {elapsed:.0f} s")
    doc.update(n=n_all, accepted=k_all, upper95=upper95(k_all, n_all), stated=1e-9,
               max_margin=max(margins), verify_tail=tails, verify_max=float(L.max()),
               n_verify=len(L))
    if raw is not None:
        doc["raw"] = raw
    if out_json:
        with open(out_json, "w") as fh:
            json.dump(doc, fh, indent=1)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--groups", type=int, default=100)
    p.add_argument("--per-group", type=int, default=30)
    p.add_argument("--sparse", type=int, default=0,
                   help="groups per kind of the cheap sparse source lists (as in CI)")
    p.add_argument("--images", type=int, default=1000)
    p.add_argument("--verify", type=int, default=20000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--json", metavar="OUT")
    p.add_argument("--merge", nargs="+", metavar="JSON",
                   help="no trials: pool the --json outputs of runs with different seeds "
                        "(run in parallel) and report them together")
    args = p.parse_args()
    import warnings

    warnings.simplefilter("ignore")
    if args.merge:
        rows, L, elapsed = {}, [], 0.0
        for fn in args.merge:
            with open(fn) as fh:
                d = json.load(fh)["raw"]
            for kind, v in d["rows"].items():
                rows.setdefault(kind, []).extend((bool(a), m) for a, m in v)
            L += d["L"]
            elapsed += d["elapsed_s"]
        report(rows, L, elapsed, args.json)
        return
    rows, L, elapsed = run(args)
    raw = {"seed": args.seed, "rows": {k: [[bool(a), None if m is None else float(m)]
                                           for a, m in v]
                                       for k, v in rows.items()},
           "L": L, "elapsed_s": elapsed}
    report(rows, L, elapsed, args.json, raw=raw)


if __name__ == "__main__":
    main()
