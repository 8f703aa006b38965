"""Identification of the real frames against the reference solutions.

  python benchmarks/real_frames.py [--data DIR] [--method sep|photutils] [--store PATH]

openstartracker (astrometry.net 0.67 blind solutions): start from ``--radec`` at the centre
of the reference WCS and ``--scale`` 15.78″/px only; per frame our matched count against
the ``.corr`` count, our TAN-SIP (order 2) residual RMS against theirs (both the 2-D RMS
sqrt(mean(dx² + dy²)) of catalogue positions through the WCS against the measured
centroids), and the largest difference between the two solutions inside the convex hull
of their matched stars (4-px grid), plus the same restricted to the bright stars both
matched.

tetra3 (cedar-solve 0.5.1 reference): start from ``--radec`` at the reference centre and
``--scale`` = FOV / width; our matches, residual RMS (″) and centre/roll against the
reference's, and the expected number of chance matches.
"""

import argparse
import json
import math
import os
import sys
import time
import warnings

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))

from zenith_astrometry.extraction import extract  # noqa: E402
from zenith_astrometry.frames import read_frame  # noqa: E402
from zenith_astrometry.identify import gnomonic, identify_frame, wcs_summary  # noqa: E402
from zenith_astrometry.interop import read_sources  # noqa: E402


def _hull_max_diff(ours, theirs, pts, shape):
    from scipy.spatial import Delaunay

    h, w = shape
    hull = Delaunay(pts)
    gx, gy = np.meshgrid(np.arange(0, w, 4.0), np.arange(0, h, 4.0))
    g = np.column_stack([gx.ravel(), gy.ravel()])
    g = g[hull.find_simplex(g) >= 0]
    ra, dec = ours.all_pix2world(g[:, 0], g[:, 1], 0)
    qx, qy = theirs.all_world2pix(ra, dec, 0)
    return float(np.hypot(qx - g[:, 0], qy - g[:, 1]).max())


def openstartracker(data, method, store):
    from astropy.io import fits
    from astropy.wcs import WCS

    print(f"\nopenstartracker ({method}): --radec at the reference centre, --scale 15.78")
    print(f"{'frame':6} {'det':>4} {'ours':>5} {'corr':>5} {'amb':>4} {'rms ours':>9} "
          f"{'rms theirs':>10} {'max diff hull':>13} {'bound':>6} {'max diff common':>15} "
          f"{'t s':>5}")
    for name in ("img0", "img2", "img3"):
        fr = read_frame(f"{data}/openstartracker/{name}.png")
        h, w = fr.shape
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ref = WCS(fits.getheader(f"{data}/openstartracker/{name}.wcs"))
        cra, cdec = (float(v) for v in ref.all_pix2world((w - 1) / 2, (h - 1) / 2, 0))
        t0 = time.perf_counter()
        det = extract(fr, method=method)
        res = identify_frame(det, fr.shape, radec=(cra, cdec), scale_arcsec=15.78,
                             sip_order=2, store=store)
        dt = time.perf_counter() - t0
        corr = read_sources(f"{data}/openstartracker/{name}.corr")
        px, py = ref.all_world2pix(corr["ra"], corr["dec"], 0)
        their = float(np.sqrt(np.mean((px - corr["x"]) ** 2 + (py - corr["y"]) ** 2)))
        dmax = _hull_max_diff(res.wcs, ref, np.column_stack([corr["x"], corr["y"]]), fr.shape)
        m = res.stars[[c is not None for c in res.stars["catalog_id"]]]
        both = [k for k in range(len(corr))
                if np.min(np.hypot(m["x"] - corr["x"][k], m["y"] - corr["y"][k])) < 1.5]
        dcommon = _hull_max_diff(res.wcs, ref, np.column_stack(
            [corr["x"][both], corr["y"][both]]), fr.shape) if len(both) >= 3 else float("nan")
        print(f"{name:6} {len(det):4d} {res.n_matched:5d} {len(corr):5d} {res.n_ambiguous:4d} "
              f"{res.rms_px:9.3f} {their:10.3f} {dmax:13.3f} {max(0.5, their):6.2f} "
              f"{dcommon:15.3f} {dt:5.1f}")
        print(f"       TAN-SIP order {wcs_summary(res.wcs)['sip_order']}; "
              f"both matched {len(both)} stars; notes: {res.notes}")


def tetra3(data, method, store):
    with open(f"{data}/tetra3/reference_solutions.json") as fh:
        ref = json.load(fh)
    print(f"\ntetra3 ({method}): --radec at the reference centre, --scale = FOV/width, "
          "epoch 2019.58")
    print(f"{'frame':32} {'det':>4} {'ours':>5} {'ref':>4} {'amb':>4} {'rms″':>6} "
          f"{'ref rms″':>8} {'Δcentre″':>9} {'Δroll°':>7} {'E[false]':>8} {'t s':>5}")
    for fn, r in sorted(ref.items()):
        fr = read_frame(f"{data}/tetra3/{fn}")
        _h, w = fr.shape
        t0 = time.perf_counter()
        det = extract(fr, method=method)
        res = identify_frame(det, fr.shape, radec=(r["RA"], r["Dec"]),
                             scale_arcsec=r["FOV"] * 3600 / w, epoch=2019.58, store=store)
        dt = time.perf_counter() - t0
        s = wcs_summary(res.wcs)
        xi, eta = gnomonic(s["center_ra"], s["center_dec"], r["RA"], r["Dec"])
        dc = math.degrees(math.hypot(float(xi), float(eta))) * 3600
        # cedar-solve's roll = 180° − our position angle of +y for these mirrored frames
        droll = (r["Roll"] + s["rotation_deg"] - 180.0 + 180.0) % 360.0 - 180.0
        print(f"{fn:32} {len(det):4d} {res.n_matched:5d} {int(r['Matches']):4d} "
              f"{res.n_ambiguous:4d} {res.rms_px * s['scale_arcsec']:6.2f} {r['RMSE']:8.2f} "
              f"{dc:9.2f} {droll:7.3f} {res.expected_false:8.2f} {dt:5.1f}")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=os.environ.get("ZENITH_REAL_DATA",
                                                    "/work/shared/data/real"))
    p.add_argument("--method", choices=("sep", "photutils"), default="sep")
    p.add_argument("--store", help="catalogue store (default location otherwise)")
    args = p.parse_args()
    openstartracker(args.data, args.method, args.store)
    tetra3(args.data, args.method, args.store)


if __name__ == "__main__":
    main()
