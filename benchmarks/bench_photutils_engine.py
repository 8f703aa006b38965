"""Wall time of the photutils extraction engine on real frames, beside sep's (issue 11:
the photutils engine took ≈ 41 s on feb16/2, 1392 × 1040 with 32-px blobs, before its FWHM
pilot stopped fitting every detection of the guessed filter).

    nice -n 10 python benchmarks/bench_photutils_engine.py [--repeat 3] [FRAME ...]

FRAME: paths below --data (default: feb16/2, openstartracker img3, a tetra3 frame). One
warm-up run per engine (imports, caches), then the median of ``--repeat`` runs of
``extract(frame, method)``; the detections, the filter FWHM and, for photutils, the PSF
fit's FWHM are printed. Times are of the machine as it is (shared: see the load).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))

DEFAULT = ("openstartracker-more/feb16/2.png", "openstartracker/img3.png",
           "tetra3/2019-07-29T204726_Alt40_Azi45_Try1.tiff")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("frames", nargs="*", default=list(DEFAULT))
    p.add_argument("--data", default=os.environ.get("ZENITH_REAL_DATA",
                                                    "/work/shared/data/real"))
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args()
    warnings.simplefilter("ignore")
    from zenith_astrometry.extraction import extract
    from zenith_astrometry.frames import read_frame

    print(f"load average {os.getloadavg()[0]:.2f}")
    print("| frame | shape | engine | detections | filter FWHM px | PSF-fit FWHM px | "
          "wall s (median) |")
    print("|---|---|---|---|---|---|---|")
    for rel in args.frames:
        fr = read_frame(os.path.join(args.data, rel))
        for method in ("sep", "photutils"):
            extract(fr, method)  # warm-up
            ts = []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                det = extract(fr, method)
                ts.append(time.perf_counter() - t0)
            fit = det.meta.get("fwhm_psf_fit")
            print(f"| {rel} | {fr.shape[1]} × {fr.shape[0]} | {method} | {len(det)} | "
                  f"{det.meta['fwhm_filter']:.2f} | {'—' if fit is None else f'{fit:.2f}'} | "
                  f"{float(np.median(ts)):.2f} |", flush=True)


if __name__ == "__main__":
    main()
