"""CPU cost of the extraction of a 4096² frame against sep's floor, in one process.

    nice -n 10 python benchmarks/bench_extraction_cost.py [--sim DIR] [--frames 4]
        [--steps] [--detection auto]

The frames are those of ``bench_speed.py`` (a 16-frame ``paper`` cycle, 4096², 16-bit, the
catalogue store's stars, seed 1; simulated into ``--sim`` when it holds none). Each frame
is read once (``frames.read_frame``, not timed), then, alternately in one process:

* the floor: the float32 copy, ``sep.Background`` subtracted and ``sep.extract`` with its
  default 3×3 filter at 1.5 σ of the global rms — the per-frame work of ``bench_speed.py``'s
  floor process without its read;
* ``extraction.extract(frame)`` as the chain calls it (FWHM estimated, ``detection``
  ``auto``), the caller's array kept (one copy, as the floor's).

CPU seconds (``time.process_time``) per frame for each, their ratio (the goal of issue 12:
extraction ≤ 1.5 × the floor), the first frame (the process's first touch of its arrays)
apart from the median of the others. ``--steps`` adds the CPU of each step of ``extract``
(background, matched filter, noise tiles, mesh, sep.extract, measurement, …) per frame.
numpy's huge-page advice is off (``NUMPY_MADVISE_HUGEPAGE=0`` unless set), as in the
chain's processes. The ratio of CPU seconds in one process is the figure least sensitive
to the other work on a shared machine; the load average is printed.
"""

from __future__ import annotations

import argparse
import collections
import functools
import os
import sys
import tempfile
import time

# as in a command's process and the chain's workers (cli, chain.worker_init): numpy's
# transparent-huge-page advice off, before numpy is imported
os.environ.setdefault("NUMPY_MADVISE_HUGEPAGE", "0")

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))


def floor_extract(data):
    """The floor's per-frame work (bench_speed.py's FLOOR without the read)."""
    import sep

    d = data.astype(np.float32)
    bkg = sep.Background(d)
    bkg.subfrom(d)
    return len(sep.extract(d, 1.5, err=bkg.globalrms))


def timed_steps():
    """Wrap the steps of the sep engine to accumulate their CPU seconds."""
    import sep

    from zenith_astrometry import extraction as ex

    acc = collections.defaultdict(float)
    steps = [(ex, n) for n in ("noise_floor", "_background", "_matched_filter",
                                "_filtered_noise", "_sampled_mesh", "_scale_by_cells",
                                "_measure_sep", "sharp_events", "_window_sigma_and_moments")]
    steps += [(sep, n) for n in ("extract", "winpos", "flux_radius", "sum_circle")]
    for mod, name in steps:
        if not hasattr(mod, name):
            continue
        f = getattr(mod, name)

        def wrapped(*a, _f=f, _k=f"{'sep.' if mod is sep else ''}{name}", **k):
            t0 = time.process_time()
            try:
                return _f(*a, **k)
            finally:
                acc[_k] += time.process_time() - t0

        setattr(mod, name, functools.wraps(f)(wrapped))
    return acc


def main():
    import bench_speed

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sim", default=os.path.join(tempfile.gettempdir(), "zenith_bench_speed"),
                   help="folder holding (or receiving) sim_4096_1 of bench_speed.py")
    p.add_argument("--frames", type=int, default=4)
    p.add_argument("--steps", action="store_true")
    p.add_argument("--detection", default="auto")
    args = p.parse_args()

    from zenith_astrometry import extraction, frames

    paths = bench_speed.simulate(args.sim, 4096, 1, False)[:args.frames]
    acc = timed_steps() if args.steps else None
    print(f"load average at start {os.getloadavg()}; {len(paths)} frames of {args.sim}")
    ours, floor, rows = [], [], []
    for i, path in enumerate(paths):
        fd = frames.read_frame(path)
        order = ("ours", "floor") if i % 2 else ("floor", "ours")
        for which in order:
            if acc is not None:
                acc.clear()
            t0 = time.process_time()
            if which == "floor":
                n_floor = floor_extract(fd.data)
            else:
                t = extraction.extract(fd, detection=args.detection)
            dt = time.process_time() - t0
            (floor if which == "floor" else ours).append(dt)
            if which == "ours" and acc is not None:
                rows.append(" ".join(f"{k} {v:.3f}" for k, v in acc.items()))
        print(f"{os.path.basename(path)}: ours {ours[-1]:.3f} s ({len(t)} detections, "
              f"{int((t['flags'] & extraction.FLAGS['sharp'] > 0).sum())} sharp, detection "
              f"{t.meta['detection']}, FWHM filter {t.meta['fwhm_filter']:.2f} px), floor "
              f"{floor[-1]:.3f} s ({n_floor} objects)")
        if rows:
            print("   steps:", rows[-1])
    o, f = np.array(ours), np.array(floor)
    print(f"first frame: ours {o[0]:.3f} s, floor {f[0]:.3f} s")
    if len(o) > 1:
        print(f"median of the others: ours {np.median(o[1:]):.3f} s, floor "
              f"{np.median(f[1:]):.3f} s, ratio {np.median(o[1:]) / np.median(f[1:]):.2f} "
              f"(goal ≤ 1.5)")
    print(f"all frames: ours {o.mean():.3f} s, floor {f.mean():.3f} s a frame, ratio "
          f"{o.sum() / f.sum():.2f}; load average at end {os.getloadavg()}")


if __name__ == "__main__":
    main()
