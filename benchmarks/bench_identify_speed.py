"""Time per frame of identification (issue 11) at 1392 × 1040 and 4096².

  nice -n 10 python benchmarks/bench_identify_speed.py [--repeat 3] [--data DIR]

Only ``identify.identify_frame`` is timed (detections extracted beforehand; the catalogue
given as a table, so no store I/O): wall and CPU (process) time, the median of
``--repeat`` runs, first-call caches cleared before each run. Cases:
- the real 1392 × 1040 star-tracker frames (openstartracker, sep detections, ``--radec``
  at the reference centre; the default store's catalogue cone);
- synthetic 1392 × 1040 (15.7″/px, 300 detections, a third spurious) and 4096 × 4096
  (3.09″/px, 2000 detections), hint 0.25° off, scale 2 % off;
- the wide start on the synthetic 1392 × 1040: hint 10° off, ``--radius 10.5``, scale
  ±10 %.
"""

import argparse
import glob
import math
import os
import statistics
import sys
import time
import warnings

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

from zenith_astrometry import matching  # noqa: E402
from zenith_astrometry.identify import identify_frame, inverse_gnomonic  # noqa: E402


def _timed(fn, repeat):
    walls, cpus, out = [], [], None
    for _ in range(repeat):
        matching._REF_INDEX_CACHE.clear()
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus), out


def synthetic(shape, scale, n_det, rng, radius_deg):
    from astropy.table import Table
    from test_identify import sky_catalog, true_wcs

    h, w = shape
    ra0, dec0 = 120.0, 35.0
    diag_deg = math.hypot(w, h) * scale / 3600
    n_cat = int(3.0 * n_det * (radius_deg / (0.5 * diag_deg)) ** 2 * (h * w) / (
        math.pi * (0.5 * math.hypot(w, h)) ** 2))
    cat = sky_catalog(ra0, dec0, radius_deg, n_cat, rng)
    wcs = true_wcs(ra0, dec0, scale, 33.0, -1)
    wcs.wcs.crpix = [(w - 1) / 2 + 1, (h - 1) / 2 + 1]
    wcs.wcs.set()
    x, y = wcs.wcs_world2pix(cat["ra"], cat["dec"], 0)
    on = np.flatnonzero((x > 2) & (x < w - 3) & (y > 2) & (y < h - 3))[:int(n_det * 2 / 3)]
    n_sp = n_det - len(on)
    flux = 10 ** (-0.4 * (np.asarray(cat["mag"][on]) - 12))
    det = Table({"x": np.concatenate([x[on] + rng.normal(0, 0.1, len(on)),
                                      rng.uniform(0, w - 1, n_sp)]),
                 "y": np.concatenate([y[on] + rng.normal(0, 0.1, len(on)),
                                      rng.uniform(0, h - 1, n_sp)]),
                 "flux": np.concatenate([flux, rng.choice(flux, n_sp)]),
                 "sigma_x": np.full(n_det, 0.1), "sigma_y": np.full(n_det, 0.1)})
    return det, cat, (ra0, dec0)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--data", default=os.environ.get("ZENITH_REAL_DATA",
                                                    "/work/shared/data/real"))
    args = p.parse_args()
    warnings.simplefilter("ignore")
    rng = np.random.default_rng(7)
    print(f"{'case':52} {'det':>5} {'matched':>7} {'wall s':>7} {'cpu s':>6}")
    # the real frames
    from realcheck import _ref_wcs

    from zenith_astrometry.extraction import extract
    from zenith_astrometry.frames import read_frame

    for path in sorted(glob.glob(os.path.join(args.data, "openstartracker", "img*.png"))):
        fr = read_frame(path)
        h, w = fr.shape
        ref = _ref_wcs(path[:-4] + ".wcs")
        cra, cdec = (float(v) for v in ref.all_pix2world((w - 1) / 2, (h - 1) / 2, 0))
        det = extract(fr)
        wall, cpu, res = _timed(lambda det=det, cra=cra, cdec=cdec, fr=fr: identify_frame(
            det, fr.shape, radec=(cra, cdec), scale_arcsec=15.78), args.repeat)
        print(f"{'real 1392x1040 ' + os.path.basename(path):52} {len(det):5d} "
              f"{res.n_matched:7d} {wall:7.2f} {cpu:6.2f}")
    for shape, scale, n_det in (((1040, 1392), 15.7, 300), ((4096, 4096), 3.09, 2000)):
        h, w = shape
        det, cat, (ra0, dec0) = synthetic(shape, scale, n_det, rng, 0.8 * math.hypot(w, h)
                                          * scale / 3600)
        hra, hdec = (float(v) for v in inverse_gnomonic(math.radians(0.25 * 0.6),
                                                        math.radians(0.25 * 0.8), ra0, dec0))
        wall, cpu, res = _timed(lambda det=det, cat=cat, shape=shape, scale=scale, hra=hra,
                                hdec=hdec: identify_frame(det, shape, radec=(hra, hdec),
                                                          scale_arcsec=scale * 1.02,
                                                          catalog=cat), args.repeat)
        print(f"{f'synthetic {w}x{h}, hint 0.25° off':52} {len(det):5d} {res.n_matched:7d} "
              f"{wall:7.2f} {cpu:6.2f}")
    shape, scale = (1040, 1392), 15.7
    det, cat, (ra0, dec0) = synthetic(shape, scale, 100, rng, 14.0)
    hra, hdec = (float(v) for v in inverse_gnomonic(math.radians(6.0), math.radians(8.0),
                                                    ra0, dec0))
    wall, cpu, res = _timed(lambda: identify_frame(
        det, shape, radec=(hra, hdec), scale_arcsec=scale * 1.08, catalog=cat,
        search_radius_deg=10.5, scale_range=(0.9, 1.1)), 1)
    print(f"{'synthetic 1392x1040, hint 10° off, radius 10.5°, ±10 %':52} {len(det):5d} "
          f"{res.n_matched:7d} {wall:7.2f} {cpu:6.2f}   ({res.decision['n_planes']} tiles)")


if __name__ == "__main__":
    main()
