"""Per-frame overhead of the BANZAI stage over the core.

Run: ``PYTHONPATH=.:plugins/banzai python benchmarks/bench_banzai_overhead.py [--size 512]
[--repeat 5]``

Needs lco-banzai (docs/plugins.md). Simulates one zenith-camera frame (``paper`` scenario at
``--size`` px), then times, best of ``--repeat``:

- **core**: ``zenith_astrometry.stage.solve_frame(path)`` — read, extract, identify, apparent
  places, fit, TAN-SIP WCS and ZA_ keywords (the work any adapter needs);
- **BANZAI stage**: ``ZenithWCSSolver.run([frame])`` on an in-memory BANZAI
  ``LCOObservationFrame`` built from the same pixels and header (no CAT: the stage extracts),
  which adds the frame hand-over (the in-memory frame goes through the same header reader
  via a temporary FITS file), the header merge, writing the WCS into BANZAI's header and
  per-source RA/Dec into CAT, and BANZAI's own Stage.run bookkeeping and logging;
- **BANZAI stage with CAT**: the same with a CAT table (1-based x, y) already present;

and prints the overhead (stage − core) per frame in ms and in % of the core.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time

import numpy as np
from astropy.io import fits

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "plugins", "banzai"))


def best(fn, repeat):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times), float(np.median(times))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()

    import zenith_astrometry_banzai as zb
    from astropy.table import Table
    from zenith_astrometry_banzai import offline

    from zenith_astrometry import apparent, extraction, frames, simulate, stage

    logging.getLogger("banzai").setLevel(logging.WARNING)
    work = tempfile.mkdtemp(prefix="bench-banzai-")
    sc = simulate.scenario("paper", size=args.size, positions=2, direction="cw")
    cyc = simulate.simulate_cycle(sc, work, seed=7, workers=1, progress=False)
    path = cyc.files[0]
    fd = frames.read_frame(path)
    hdr = fits.getheader(path)
    data = fits.getdata(path).astype(np.float32)
    ra, dec = apparent.zenith_icrs(fd.site, fd.time)
    from astropy.coordinates import Angle

    bh = hdr.copy()
    for k in ("BZERO", "BSCALE"):
        bh.remove(k, ignore_missing=True)
    bh.update({"EXTNAME": "SCI", "OBSTYPE": "EXPOSE", "SITEID": "zen", "INSTRUME": "dzc01",
               "TELESCOP": "dzc01", "DAY-OBS": "20250715", "RDNOISE": 5.0, "MAXLIN": 65535.0,
               "PIXSCALE": round(sc.plate_scale_arcsec, 3),
               "RA": Angle(ra, "deg").to_string(unit="hourangle", sep=":", precision=2),
               "DEC": Angle(dec, "deg").to_string(unit="deg", sep=":", precision=1),
               "PROPID": "calibrate", "OBJECT": "zenith",
               "DATASEC": f"[1:{args.size},1:{args.size}]",
               "DETSEC": f"[1:{args.size},1:{args.size}]", "CCDSUM": "1 1"})
    db = f"sqlite:///{work}/banzai.db"
    offline.register_instrument(db, site="zen", camera="dzc01", nx=args.size, ny=args.size)
    ctx = offline.runtime_context(os.path.join(work, "out"), db)
    solver = zb.ZenithWCSSolver(ctx)
    det = extraction.extract(fd)
    cat = Table({"x": np.asarray(det["x"]) + 1.0, "y": np.asarray(det["y"]) + 1.0,
                 "flux": np.asarray(det["flux"]),
                 "fluxerr": np.asarray(det["flux"]) / np.asarray(det["snr"]),
                 "x2": np.asarray(det["a"]) ** 2, "y2": np.asarray(det["b"]) ** 2,
                 "flag": np.zeros(len(det), int)})

    def core():
        stage.solve_frame(path)

    def banzai_stage():
        frame = offline.frame_from_hdus(data, bh, db_address=db, file_path="f-e00.fits")
        out = solver.run([frame])
        assert out[0].meta["WCSERR"] == 0

    def banzai_stage_cat():
        frame = offline.frame_from_hdus(data, bh, db_address=db, file_path="f-e00.fits",
                                        catalog=cat.copy())
        out = solver.run([frame])
        assert out[0].meta["WCSERR"] == 0

    def handover():
        stage.as_frame(data, bh, name="f")

    core()
    banzai_stage()  # warm caches (catalogue, IERS) for both
    tc, tcm = best(core, args.repeat)
    tb, tbm = best(banzai_stage, args.repeat)
    tk, tkm = best(banzai_stage_cat, args.repeat)
    th, _ = best(handover, args.repeat)
    print(f"{args.size}x{args.size} px frame, {len(det)} detections; best (median) of "
          f"{args.repeat}")
    print(f"core stage.solve_frame(path): {tc * 1e3:8.1f} ms ({tcm * 1e3:.1f})")
    print(f"BANZAI stage (extracts):      {tb * 1e3:8.1f} ms ({tbm * 1e3:.1f})  overhead "
          f"{(tb - tc) * 1e3:+.1f} ms = {100 * (tb - tc) / tc:+.1f} %")
    print(f"BANZAI stage (CAT given):     {tk * 1e3:8.1f} ms ({tkm * 1e3:.1f})  vs core "
          f"{(tk - tc) * 1e3:+.1f} ms (no extraction in the stage)")
    print(f"  of which the in-memory frame hand-over (as_frame): {th * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
