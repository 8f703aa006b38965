"""A cycle at the pixel floor: `reduce` against a floor process and `solve-field`, one run.

    nice -n 10 python benchmarks/bench_speed.py [--workdir /tmp/zenith_bench_speed]
        [--frames 8 16] [--size 4096] [--seed 1] [--solve-field-frames 2]
        [--reduce-args "--workers 2"] [--compare BEFORE_fix.json] [--watch 8]

1. Simulates (once; kept in the work folder) a 16-frame `paper` cycle (docs/simulator.md,
   4096², catalogue stars from the store; `--synthetic-stars` without one).
2. For each N of ``--frames``, the first N frames (N = 8: the clockwise positions):
   * ``reduce``: ``python -m zenith_astrometry reduce FRAMES --out DIR --no-progress --json``
     in a subprocess (all its outputs written);
   * the floor: a subprocess that only reads the same frames (astropy.io.fits) and runs
     sep's background (``sep.Background``, subtracted) and ``sep.extract`` (its default
     3×3 filter, 1.5 σ of the global rms) on each, serially, with numpy's huge-page
     advice off as in our commands (``NUMPY_MADVISE_HUGEPAGE=0`` unless set);
   and their wall time, the peak RSS of the largest process of the tree and the peak of the
   summed RSS (and PSS) of the tree (psutil, sampled every 20 ms), the ratio reduce / floor,
   and the CPU seconds (user + system) of each whole tree (getrusage of the waited-for
   children): on a machine shared with other work the wall-time ratio tends to the CPU
   ratio, as the second core is not ours.
3. ``solve-field`` (astrometry.net, where installed) with position and scale hints (the
   header's zenith at mid-exposure, radius 2°, 2.9–3.3″/px; ``--downsample 2``: without
   it solve-field's own source list of these frames, with their hot pixels and 1-px stars,
   forms no quads within 300 s) on the first
   ``--solve-field-frames`` frames: wall time per frame, against reduce's per frame.
4. Linearity: the per-frame cost of reduce between N = 8 and N = 16.
5. ``--watch N``: ``zenith-astrometry watch`` on a folder fed with the first N frames, one
   every ``--cadence`` seconds from one cadence after its start (each file written in 4
   pieces, 0.1 s apart, and closed): per frame
   the latency of the per-frame work (read, extraction, identification, apparent places;
   from the frame seen complete), from the file's last write (the wait for a complete
   file: its writer's close seen through inotify, else ``--stable 0.2``), and of the cycle
   re-fit with the running outputs, and the final fix against reduce's over the same frames.
6. ``--compare``: the station fix of the 16-frame reduce against another ``fix.json`` of the
   same frames (e.g. the chain before the speed work): differences in units of σ.

The goals (issue 12): reduce ≤ 1.5 × the floor; peak RSS of one process ≤ 3 frames + 300 MiB
(≈ 490 MiB for 4096² 16-bit frames as float64), and the sum over the process tree (RSS and
PSS) reported; ≥ 5 × faster than solve-field per frame; cost linear in frames. Figures go
into docs/benchmarks.md with the machine and the load average (printed).
"""

from __future__ import annotations

import argparse
import glob
import json
import math
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.abspath(os.path.join(HERE, ".."))

FLOOR = r"""
import sys, numpy as np, sep
from astropy.io import fits
sep.set_extract_pixstack(2_000_000)
n = 0
for path in sys.argv[1:]:
    data = fits.getdata(path).astype(np.float32)
    bkg = sep.Background(data)
    bkg.subfrom(data)
    obj = sep.extract(data, 1.5, err=bkg.globalrms)
    n += len(obj)
    del data, bkg
print(n)
"""


#: peak PSS (proportional set size: shared pages divided among the processes sharing
#: them) summed over the process tree of the last :func:`run_measured`, MiB
LAST_PSS = {"sum": float("nan")}


def run_measured(cmd, env=None, cwd=None, stdout_path=None):
    """Run ``cmd``; return (wall s, peak RSS of one process MiB, peak summed RSS MiB, rc).

    RSS every 20 ms; every 5th sample also the PSS of each process (Linux smaps_rollup),
    whose summed peak is left in ``LAST_PSS["sum"]``: forked workers share the parent's
    pages, which the summed RSS counts once per process."""
    import resource

    import psutil

    out = open(stdout_path, "w") if stdout_path else subprocess.DEVNULL
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, env=env, cwd=cwd, stdout=out, stderr=subprocess.DEVNULL)
    root = psutil.Process(p.pid)
    peak_one = peak_sum = peak_pss = 0
    k = 0
    while p.poll() is None:
        try:
            procs = [root, *root.children(recursive=True)]
            rss, pss = [], []
            for q in procs:
                try:
                    rss.append(q.memory_info().rss)
                    if k % 5 == 0:
                        pss.append(getattr(q.memory_full_info(), "pss", 0))
                except (psutil.NoSuchProcess, psutil.AccessDenied):
                    pass
            if rss:
                peak_one = max(peak_one, max(rss))
                peak_sum = max(peak_sum, sum(rss))
            if pss:
                peak_pss = max(peak_pss, sum(pss))
        except psutil.NoSuchProcess:
            pass
        k += 1
        time.sleep(0.02)
    wall = time.perf_counter() - t0
    if stdout_path:
        out.close()
    mib = 1024.0 * 1024.0
    LAST_PSS["sum"] = peak_pss / mib if peak_pss else float("nan")
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    # CPU seconds (user + system) of the process and the descendants it waited for
    LAST_PSS["cpu"] = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    return wall, peak_one / mib, peak_sum / mib, p.returncode


def simulate(workdir, size, seed, synthetic):
    sim = os.path.join(workdir, f"sim_{size}_{seed}{'_syn' if synthetic else ''}")
    frames = sorted(glob.glob(os.path.join(sim, "frame_*.fits")))
    if len(frames) >= 16:
        return frames
    cmd = [sys.executable, "-m", "zenith_astrometry", "simulate", "--scenario", "paper",
           "--out", sim, "--seed", str(seed), "--positions", "16"]
    if size != 4096:
        cmd += ["--size", str(size)]
    if synthetic:
        cmd += ["--synthetic-stars"]
    print(f"simulating the cycle into {sim} ...", file=sys.stderr)
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    return sorted(glob.glob(os.path.join(sim, "frame_*.fits")))


def zenith_hint(path):
    """(ra, dec) deg of the header's geodetic zenith at mid-exposure (the solve-field hint)."""
    sys.path.insert(0, ROOT)
    from zenith_astrometry.apparent import zenith_icrs
    from zenith_astrometry.frames import read_frame

    fr = read_frame(path)
    return zenith_icrs(fr.site, fr.time)


def solve_field(path, out_dir):
    ra, dec = zenith_hint(path)
    cmd = ["solve-field", path, "--overwrite", "--no-plots", "--dir", out_dir,
           "--scale-units", "arcsecperpix", "--scale-low", "2.9", "--scale-high", "3.3",
           "--ra", f"{ra:.6f}", "--dec", f"{dec:.6f}", "--radius", "2", "--cpulimit", "300",
           "--downsample", "2", "--new-fits", "none"]
    wall, one, tot, rc = run_measured(cmd)
    solved = os.path.exists(os.path.join(out_dir, os.path.splitext(os.path.basename(path))[0]
                                         + ".solved"))
    return wall, one, tot, rc == 0 and solved


def bench_watch(frames, args, env, rows):
    import threading

    inbox = os.path.join(args.workdir, "watch_in")
    out = os.path.join(args.workdir, "watch_out")
    for d in (inbox, out):
        shutil.rmtree(d, ignore_errors=True)
    os.makedirs(inbox)

    def feed():
        # the first frame one cadence after the start (the watch is warm and watching by
        # then, as when an operator starts it before the cycle), then one every cadence;
        # each file in 4 pieces 0.1 s apart, closed right after its last piece
        for f in frames:
            time.sleep(args.cadence)
            with open(f, "rb") as fh:
                data = fh.read()
            step = len(data) // 4 + 1
            with open(os.path.join(inbox, os.path.basename(f)), "wb") as fh:
                for k in range(0, len(data), step):
                    if k:
                        time.sleep(0.1)
                    fh.write(data[k:k + step])
                    fh.flush()

    th = threading.Thread(target=feed)
    th.start()
    path = os.path.join(args.workdir, "watch.json")
    _wall, one, _tot, rc = run_measured(
        [sys.executable, "-m", "zenith_astrometry", "watch", inbox, "--out", out,
         "--max-frames", str(len(frames)), "--stable", "0.2", "--poll", "0.1", "--json"],
        env=env, cwd=args.workdir, stdout_path=path)
    th.join()
    with open(path) as fh:
        doc = json.load(fh)
    fr = doc["watch"]["frames"]
    lat = sorted(r["frame_latency_s"] for r in fr)
    upd = sorted(r["update_latency_s"] for r in fr if r.get("update_latency_s") is not None)
    arr = sorted(r["arrival_latency_s"] for r in fr if r.get("arrival_latency_s") is not None)
    print(f"\nwatch ({len(frames)} frames, one every {args.cadence:g} s; exit {rc}, peak RSS "
          f"{one:.0f} MiB): per-frame work median {lat[len(lat) // 2]:.2f} s, max "
          f"{lat[-1]:.2f} s; re-fit + outputs median {upd[len(upd) // 2]:.2f} s, max "
          f"{upd[-1]:.2f} s")
    if arr:
        print(f"  from the last write of the file (the wait for a complete file included): "
              f"median {arr[len(arr) // 2]:.2f} s, max {arr[-1]:.2f} s")
    print_watch_parts(fr)
    n = len(frames)
    ref = os.path.join(args.workdir, f"reduce_{n}.json")
    if os.path.exists(ref):
        with open(ref) as fh:
            a = json.load(fh)["station"]
        b = doc["station"]
        dlat = (b["lat_deg"] - a["lat_deg"]) * 3600
        dlon = (b["lon_deg"] - a["lon_deg"]) * 3600
        print(f"  final fix − reduce's ({n} frames): ΔΦ {dlat:+.2e}″, ΔΛ {dlon:+.2e}″")


def _median(v):
    v = sorted(x for x in v if x is not None)
    if not v:
        return float("nan")
    m = len(v) // 2
    return v[m] if len(v) % 2 else 0.5 * (v[m - 1] + v[m])


def print_watch_parts(records):
    """The per-frame latency of `watch` in its parts (medians over the frames; wall and
    CPU seconds of the watching process): the wait for a complete file, the frame's
    steps (chain.FRAME_STEPS), what is left of the latency outside them, and how many
    frames were taken while a re-fit process ran beside them."""
    red = [r for r in records if r.get("status") == "reduced"]
    if not red:
        return
    print(f"  per-frame latency in parts (median of {len(red)} frames, wall / CPU s):")
    wait = _median(r.get("wait_s") for r in red)
    check = _median(r.get("complete_check_s") for r in red)
    by_close = sum(r.get("complete_by") == "close" for r in red)
    print(f"    wait for a complete file (the writer's close or --stable, polling, check) "
          f"{wait:.3f} (the structure check {check:.3f}; taken at the writer's close: "
          f"{by_close} of {len(red)})")
    for k in red[0].get("steps", {}):
        w = _median(r["steps"].get(k, {}).get("wall_s") for r in red)
        c = _median(r["steps"].get(k, {}).get("cpu_s") for r in red)
        print(f"    {k:15s} {w:6.3f} / {c:6.3f}")
    outside = _median(r["frame_latency_s"] - sum(v["wall_s"] for v in r.get("steps", {}).values())
                      for r in red)
    work = _median(r["frame_latency_s"] for r in red)
    cpu = _median(r.get("frame_cpu_s") for r in red)
    beside = sum(bool(r.get("refit_running")) for r in red)
    print(f"    outside the steps {outside:.3f}; the frame's work {work:.2f} wall / {cpu:.2f} "
          f"CPU s; taken while a re-fit ran: {beside} of {len(red)}")
    print("    per frame (wall s): " + ", ".join(f"{r['frame_latency_s']:.2f}" for r in red))


def machine():
    import platform

    import psutil

    info = {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
            "memory_gib": psutil.virtual_memory().total / 2**30,
            "python": platform.python_version()}
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    info["cpu"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return info


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", default=os.path.join(tempfile.gettempdir(),
                                                      "zenith_bench_speed"))
    ap.add_argument("--frames", type=int, nargs="+", default=[8, 16])
    ap.add_argument("--size", type=int, default=4096)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--synthetic-stars", action="store_true")
    ap.add_argument("--solve-field-frames", type=int, default=2)
    ap.add_argument("--reduce-args", default="", help="extra arguments for reduce")
    ap.add_argument("--compare", help="fix.json of the same 16 frames to compare with")
    ap.add_argument("--watch", type=int, default=0, metavar="N",
                    help="feed N frames to `watch` and measure its latencies")
    ap.add_argument("--cadence", type=float, default=4.0, help="seconds between frames")
    args = ap.parse_args(argv)
    os.makedirs(args.workdir, exist_ok=True)
    frames = simulate(args.workdir, args.size, args.seed, args.synthetic_stars)
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    # the pre-parsed Earth-orientation table is made once per installation (its first
    # run); made here, so that every measured run finds it
    subprocess.run([sys.executable, "-c", "from zenith_astrometry import apparent; "
                    "apparent.parsed_iers_table()"], env=env, cwd=args.workdir, check=True)
    m = machine()
    print(f"machine: {m['cpu']}, {m['cores']} cores, {m['memory_gib']:.1f} GiB, Python "
          f"{m['python']}; load average at start {os.getloadavg()}")
    print(f"frames: {args.size}² paper scenario, seed {args.seed}, {len(frames)} simulated")
    rows = {}
    for n in args.frames:
        sel = frames[:n]
        out = os.path.join(args.workdir, f"reduce_{n}")
        shutil.rmtree(out, ignore_errors=True)
        red = run_measured([sys.executable, "-m", "zenith_astrometry", "reduce", *sel,
                            "--out", out, "--no-progress", "--json",
                            *shlex.split(args.reduce_args)], env=env, cwd=args.workdir,
                           stdout_path=os.path.join(args.workdir, f"reduce_{n}.json"))
        red_pss, red_cpu = LAST_PSS["sum"], LAST_PSS["cpu"]
        # the floor under the same memory setting as our commands (cli sets
        # NUMPY_MADVISE_HUGEPAGE=0: docs/benchmarks.md); without it, its first touch of each
        # frame's arrays pays the kernel's huge-page compaction, which would flatter the ratio
        flo = run_measured([sys.executable, "-c", FLOOR, *sel], cwd=args.workdir,
                           env=dict(env, NUMPY_MADVISE_HUGEPAGE=env.get(
                               "NUMPY_MADVISE_HUGEPAGE", "0")))
        flo_cpu = LAST_PSS["cpu"]
        rows[n] = (red, flo)
        print(f"\n{n} frames")
        print(f"  reduce : {red[0]:7.1f} s  {red[0] / n:6.2f} s/frame  peak RSS one process "
              f"{red[1]:6.0f} MiB, summed {red[2]:6.0f} MiB (PSS summed {red_pss:6.0f} MiB)"
              f"  (exit {red[3]})")
        print(f"  floor  : {flo[0]:7.1f} s  {flo[0] / n:6.2f} s/frame  peak RSS one process "
              f"{flo[1]:6.0f} MiB, summed {flo[2]:6.0f} MiB")
        print(f"  reduce / floor = {red[0] / flo[0]:.2f} (goal ≤ 1.5); CPU s (user + system, "
              f"whole tree): reduce {red_cpu:.1f}, floor {flo_cpu:.1f}, ratio "
              f"{red_cpu / max(flo_cpu, 1e-9):.2f}")
    if len(rows) >= 2:
        (n1, (r1, _)), (n2, (r2, _)) = sorted(rows.items())[:2]
        print(f"\nlinearity: {(r2[0] - r1[0]) / (n2 - n1):.2f} s per added frame "
              f"({n1} → {n2}), {r1[0] / n1:.2f} s/frame at {n1}, {r2[0] / n2:.2f} at {n2}")
    if args.solve_field_frames and shutil.which("solve-field"):
        sf_dir = os.path.join(args.workdir, "solve_field")
        os.makedirs(sf_dir, exist_ok=True)
        walls = []
        for path in frames[:args.solve_field_frames]:
            w, one, _tot, ok = solve_field(path, sf_dir)
            walls.append(w)
            print(f"\nsolve-field {os.path.basename(path)}: {w:.1f} s, peak RSS {one:.0f} MiB"
                  f" ({'solved' if ok else 'NOT solved'})")
        per = sum(walls) / len(walls)
        nmax = max(rows)
        ours = rows[nmax][0][0] / nmax
        print(f"solve-field {per:.1f} s per frame; reduce {ours:.2f} s per frame "
              f"({nmax}-frame cycle): {per / ours:.1f}× faster (goal ≥ 5)")
    elif args.solve_field_frames:
        print("\nsolve-field: not installed (Debian packages astrometry.net, "
              "astrometry-data-tycho2-*)")
    if args.compare and 16 in rows:
        with open(args.compare) as fh:
            a = json.load(fh)["station"]
        with open(os.path.join(args.workdir, "reduce_16.json")) as fh:
            b = json.load(fh)["station"]
        c = math.cos(math.radians(a["lat_deg"]))
        dl = (b["lat_deg"] - a["lat_deg"]) * 3600
        dn = (b["lon_deg"] - a["lon_deg"]) * 3600 * c
        print(f"\nfix against {args.compare}: ΔΦ {dl:+.4f}″ ({dl / a['sigma_lat_arcsec']:+.3f} σ), "
              f"ΔΛ·cos Φ {dn:+.4f}″ ({dn / a['sigma_lon_arcsec']:+.3f} σ)")
    if args.watch:
        bench_watch(frames[:args.watch], args, env, rows)
    print(f"\nload average at end {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
