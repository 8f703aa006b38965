"""Degradation study: new frames made from the real ones, solved by astrometry.net's
``solve-field`` and by our ``identify`` (issue 11, "unseen data decides").

  nice -n 10 python benchmarks/degradation.py [--data DIR] [--frames GLOB ...]
      [--variants noise2,rot90,...] [--cpulimit 60] [--markdown] [--json OUT]

For every real frame with an astrometry.net reference (``.wcs`` + ``.corr`` beside it; with
``--tetra3`` also the tetra3 frames, against solve-field's solution of the original) and
every variant of tests/degrade.py (added noise at 2× and 4× the frame's own noise, 8-bit
requantisation, the central half, 90° rotation, mirror, 2 × 2 binning, a saturated bright
object, a planet-like blob, a hot column, …; and the kinds of unseen frames: shorter
exposures, higher gains, thin cloud, stronger distortion, a star-like planet, a hint 5° or
half the field off, the scale hint 8 % off — see tests/degrade.py): the variant is
written as a FITS file (with
SATURATE), then

- ``solve-field`` (astrometry.net, the Tycho-2 indexes installed) with the same hints we get:
  ``--ra/--dec`` the reference's sky position of the variant's centre, ``--radius`` the
  field diagonal, ``--scale-low/high`` ±10 % of the reference scale, ``--cpulimit``;
  ``--no-plots`` (the hint variants: their poorer centre and scale, ``--radius`` their
  search radius). Solved = a WCS whose sky position of the variant's centre agrees with the
  reference within the frame's bound max(3 px, 4 × the reference rms); its matched count and
  rms from its ``.corr``.
- ours: extraction (sep) + ``identify_frame`` from ``--radec`` (the same centre) and
  ``--scale`` (the reference's). Right = identified and no identified star inside the hull
  of the reference's matched stars off the reference (mapped onto the variant) by more
  than the bound, the planet and the saturated object never paired.

A variant astrometry.net solves that we refuse or get wrong is a defect of ours
(``verdict`` "BUG"). Prints one row per (frame, variant); ``--markdown`` the table of
docs/frames.md.
"""

import argparse
import glob
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
import warnings

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

import degrade  # noqa: E402
import realcheck  # noqa: E402

#: folder of solve-field results by the content of the frame and the hints (``--an-cache``):
#: astrometry.net's side of the study does not change with our code, so a re-run of ours
#: need not re-solve it
AN_CACHE = None


def _an_key(path, args):
    import hashlib

    hsh = hashlib.sha256()
    with open(path, "rb") as fh:
        hsh.update(fh.read())
    hsh.update(" ".join(args).encode())
    return hsh.hexdigest()[:32]


def run_solve_field(path, ra, dec, scale, radius, cpulimit, workdir):
    """solve-field with hints; (solved, wcs or None, n matched, rms px, wall s); from the
    cache folder :data:`AN_CACHE` when it holds this frame with these hints."""
    hints = [f"{scale / 1.1:.4f}", f"{scale * 1.1:.4f}", f"{ra:.6f}", f"{dec:.6f}",
             f"{radius:.3f}", str(cpulimit)]
    key = _an_key(path, hints) if AN_CACHE else None
    if key is not None and os.path.exists(os.path.join(AN_CACHE, key + ".json")):
        with open(os.path.join(AN_CACHE, key + ".json")) as fh:
            c = json.load(fh)
        w = degrade.read_wcs(os.path.join(AN_CACHE, key + ".wcs")) if c["solved"] else None
        if c["solved"]:  # the caller may read the .wcs/.corr from workdir (tetra3_reference)
            for ext in (".wcs", ".corr"):
                if os.path.exists(os.path.join(AN_CACHE, key + ext)):
                    shutil.copy(os.path.join(AN_CACHE, key + ext),
                                os.path.join(workdir, "an" + ext))
        return c["solved"], w, c["n"], c["rms"], c["t"]
    out = _run_solve_field(path, ra, dec, scale, radius, cpulimit, workdir)
    if key is not None:
        os.makedirs(AN_CACHE, exist_ok=True)
        if out[0]:
            for ext in (".wcs", ".corr"):
                if os.path.exists(os.path.join(workdir, "an" + ext)):
                    shutil.copy(os.path.join(workdir, "an" + ext),
                                os.path.join(AN_CACHE, key + ext))
        with open(os.path.join(AN_CACHE, key + ".json"), "w") as fh:
            json.dump({"solved": out[0], "n": out[2], "rms": out[3], "t": out[4]}, fh)
    return out


def _run_solve_field(path, ra, dec, scale, radius, cpulimit, workdir):
    base = os.path.join(workdir, "an")
    cmd = ["solve-field", path, "--overwrite", "--no-plots", "--dir", workdir,
           "--temp-dir", workdir, "--out", "an",
           "--scale-units", "arcsecperpix", "--scale-low", f"{scale / 1.1:.4f}",
           "--scale-high", f"{scale * 1.1:.4f}", "--ra", f"{ra:.6f}", "--dec", f"{dec:.6f}",
           "--radius", f"{radius:.3f}", "--cpulimit", str(cpulimit),
           "--new-fits", "none", "--rdls", "none", "--index-xyls", "none",
           "--match", "none", "--corr", base + ".corr", "--wcs", base + ".wcs",
           "--solved", base + ".solved"]
    t0 = time.perf_counter()
    try:
        subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                       timeout=cpulimit * 4 + 60, check=False)
    except subprocess.TimeoutExpired:
        return False, None, 0, None, time.perf_counter() - t0
    dt = time.perf_counter() - t0
    if not os.path.exists(base + ".solved") or not os.path.exists(base + ".wcs"):
        return False, None, 0, None, dt
    from zenith_astrometry.interop import read_sources

    w = degrade.read_wcs(base + ".wcs")
    try:
        corr = read_sources(base + ".corr")
        px, py = w.all_world2pix(corr["ra"], corr["dec"], 0)
        rms = float(np.sqrt(np.mean((px - corr["x"]) ** 2 + (py - corr["y"]) ** 2)))
        n = len(corr)
    except Exception:  # a solve without a readable .corr
        n, rms = 0, None
    return True, w, n, rms, dt


def tetra3_reference(path, r, cpulimit, workdir):
    """solve-field's solution of an original tetra3 frame (whose own reference, cedar-solve,
    gives centre, roll and field only), from cedar-solve's centre and field: the base path
    of its .wcs/.corr, or None."""
    from zenith_astrometry.frames import read_frame

    fr = read_frame(path)
    h, w = fr.shape
    fits_path = os.path.join(workdir, "original.fits")
    degrade.write_fits(fr.data, fr.saturation, fits_path)
    scale = r["FOV"] * 3600.0 / w
    ok, _w, _n, _rms, _t = run_solve_field(fits_path, r["RA"], r["Dec"], scale,
                                           math.hypot(w, h) * scale / 3600.0, cpulimit,
                                           workdir)
    return os.path.join(workdir, "an") if ok else None


def study(path, variants, cpulimit, log=print, solution=None, method="sep"):
    fr, ref, rms_ref, scale0, hull = degrade.reference(path, solution)
    h0, w0 = fr.shape
    psf_sigma, fmax, xy, det0 = degrade.frame_facts(fr, with_detections=True)
    rows = []
    work = tempfile.mkdtemp(prefix="zenith-degrade-")
    try:
        for name in variants:
            arr, sat, extra = degrade.make_variant(name, fr.data, saturation=fr.saturation,
                                                   psf_sigma=psf_sigma, star_flux_max=fmax,
                                                   stars_xy=xy, det=det0)
            f = degrade.scale_factor(name)
            h, w = arr.shape
            fx, fy = degrade.from_variant(name, (w - 1) / 2, (h - 1) / 2, (h0, w0))
            ra, dec = (float(v) for v in ref.all_pix2world(fx, fy, 0))
            scale = scale0 * f
            bound = max(3.0, 4.0 * rms_ref) / f
            vdir = os.path.join(work, name)
            os.makedirs(vdir)
            fits_path = os.path.join(vdir, "frame.fits")
            degrade.write_fits(arr, sat, fits_path)
            # the hint both get (the true centre and scale, or a poorer one)
            hra, hdec, hscale, hradius, htol = degrade.hint(name, ra, dec, scale, (h, w))
            radius = math.hypot(w, h) * scale / 3600.0 if hradius is None else hradius
            ok, wan, n_an, rms_an, t_an = run_solve_field(fits_path, hra, hdec, hscale,
                                                          radius, cpulimit, vdir)
            an_right = None
            if ok:
                cra, cdec = (float(v) for v in wan.all_pix2world((w - 1) / 2, (h - 1) / 2, 0))
                ox, oy = ref.all_world2pix(cra, cdec, 0)
                qx, qy = degrade.to_variant(name, ox, oy, (h0, w0))
                an_right = bool(math.hypot(float(qx) - (w - 1) / 2,
                                           float(qy) - (h - 1) / 2) <= bound)
            res, t_ours = degrade.run_ours(fits_path, hra, hdec, hscale, radius=hradius,
                                           scale_tolerance=htol, method=method)
            row = {"frame": path, "variant": name, "an_solved": ok, "an_right": an_right,
                   "an_matched": n_an, "an_rms_px": rms_an, "t_an_s": t_an,
                   "t_ours_s": t_ours, "bound_px": bound}
            if isinstance(res, Exception):
                row.update(ours="refused", ours_matched=0, ours_rms_px=None, ours_wrong=0,
                           ours_reason=str(res), log_odds=None, threshold=None)
            else:
                wrong, maxdev = degrade.check_ours(res, name, ref, (h0, w0), hull, bound, extra,
                                           psf_sigma)
                row.update(ours="wrong" if wrong else "identified",
                           ours_matched=int(res.n_matched), ours_rms_px=float(res.rms_px),
                           ours_wrong=wrong, ours_max_dev_px=maxdev,
                           log_odds=res.log_odds, threshold=res.log_odds_threshold)
            an_ok = ok and an_right
            row["verdict"] = ("BUG" if an_ok and row["ours"] != "identified" else
                              "ok" if row["ours"] == "identified" or not an_ok else "?")
            rows.append(row)
            log(_line(row))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return rows


def _f(v, fmt):
    return "—" if v is None else format(v, fmt)


def _line(r):
    an = ("solved" if r["an_solved"] and r["an_right"] else
          "WRONG" if r["an_solved"] else "no")
    return (f"{os.path.basename(os.path.dirname(r['frame']))}/"
            f"{os.path.basename(r['frame']):10} {r['variant']:11} an {an:6} "
            f"n {r['an_matched']:3d} rms {_f(r['an_rms_px'], '.2f'):>5} "
            f"({r['t_an_s']:.0f} s) | ours {r['ours']:10} n {r['ours_matched']:3d} rms "
            f"{_f(r['ours_rms_px'], '.2f'):>5} wrong {r['ours_wrong']} lnL "
            f"{_f(r['log_odds'], '.1f'):>6}/{_f(r['threshold'], '.1f')} "
            f"({r['t_ours_s']:.0f} s) {r['verdict']}")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=os.environ.get("ZENITH_REAL_DATA",
                                                    "/work/shared/data/real"))
    p.add_argument("--frames", nargs="*", help="glob(s) below --data (default: all)")
    p.add_argument("--variants", default=",".join(degrade.VARIANTS))
    p.add_argument("--cpulimit", type=int, default=60)
    p.add_argument("--tetra3", action="store_true",
                   help="also the tetra3 frames (16-bit), against solve-field's solution of "
                        "the original frame")
    p.add_argument("--method", choices=("sep", "photutils"), default="sep",
                   help="our extraction engine")
    p.add_argument("--markdown", action="store_true")
    p.add_argument("--json", metavar="OUT")
    p.add_argument("--an-cache", metavar="DIR",
                   help="keep solve-field's results here by frame content and hints, and "
                        "reuse them (astrometry.net's side does not change with our code)")
    args = p.parse_args()
    global AN_CACHE
    AN_CACHE = args.an_cache
    warnings.simplefilter("ignore")
    if shutil.which("solve-field") is None:
        sys.exit("solve-field (astrometry.net) is not installed")
    frames = realcheck.astrometry_net_frames(args.data)
    want = set()
    if args.frames:
        for g in args.frames:
            want |= set(glob.glob(os.path.join(args.data, g)))
        frames = [f for f in frames if f in want]
    variants = [v for v in args.variants.split(",") if v]
    rows = []
    def log(s):
        print(s, file=sys.stderr, flush=True)

    for path in frames:
        rows += study(path, variants, args.cpulimit, log=log, method=args.method)
    if args.tetra3:
        for path, r in realcheck.tetra3_frames(args.data):
            if args.frames and path not in want:
                continue
            ref_dir = tempfile.mkdtemp(prefix="zenith-degrade-ref-")
            try:
                sol = tetra3_reference(path, r, args.cpulimit, ref_dir)
                if sol is None:
                    log(f"{path}: solve-field does not solve the original; skipped")
                    continue
                rows += study(path, variants, args.cpulimit, log=log, solution=sol,
                              method=args.method)
            finally:
                shutil.rmtree(ref_dir, ignore_errors=True)
    if args.markdown:
        print("| frame | variant | astrometry.net | an matched | an rms px | ours | matched "
              "| rms px | wrong | ln odds / threshold | verdict |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            an = ("solved" if r["an_solved"] and r["an_right"] else
                  "wrong solution" if r["an_solved"] else "not solved")
            print(f"| {os.path.relpath(r['frame'], args.data)} | {r['variant']} | {an} | "
                  f"{r['an_matched'] if r['an_solved'] else '—'} | "
                  f"{_f(r['an_rms_px'], '.2f')} | {r['ours']} | {r['ours_matched']} | "
                  f"{_f(r['ours_rms_px'], '.2f')} | {r['ours_wrong']} | "
                  f"{_f(r['log_odds'], '.1f')} / {_f(r['threshold'], '.1f')} | "
                  f"{r['verdict']} |")
    n_bug = sum(r["verdict"] == "BUG" for r in rows)
    print(f"{len(rows)} variants; astrometry.net solved {sum(bool(r['an_right']) for r in rows)}"
          f", ours identified {sum(r['ours'] == 'identified' for r in rows)}, wrong "
          f"{sum(r['ours'] == 'wrong' for r in rows)}; BUG rows {n_bug}", file=sys.stderr)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1, default=str)


if __name__ == "__main__":
    main()
