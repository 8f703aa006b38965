"""The two extraction engines on the same stars of a real frame (issue 11, feb16/2): each
engine's identification, then TAN-SIP fits (orders 1–3) of each engine's centroids of the
catalogue stars both identified, so that the estimators are compared and not the star sets.

    python benchmarks/engines_common_stars.py openstartracker-more/feb16/2.png
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

import degrade  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("frame", help="path below --data (an astrometry.net-solved frame)")
    p.add_argument("--data", default=os.environ.get("ZENITH_REAL_DATA",
                                                    "/work/shared/data/real"))
    args = p.parse_args()
    warnings.simplefilter("ignore")
    from zenith_astrometry.extraction import extract
    from zenith_astrometry.identify import fit_sky, identify_frame

    fr, ref, _rms, scale, _hull = degrade.reference(os.path.join(args.data, args.frame))
    h, w = fr.shape
    ra, dec = (float(v) for v in ref.all_pix2world((w - 1) / 2, (h - 1) / 2, 0))
    stars = {}
    for m in ("sep", "photutils"):
        res = identify_frame(extract(fr, method=m), fr.shape, radec=(ra, dec),
                             scale_arcsec=scale)
        st = res.stars[np.asarray(res.stars["catalog_row"]) >= 0]
        stars[m] = {str(r["catalog_id"]): r for r in st}
        print(f"{m}: {res.n_matched} stars, TAN-SIP rms {res.rms_px:.3f} px "
              f"(order {res.sip_order})")
    common = sorted(set(stars["sep"]) & set(stars["photutils"]))
    print(f"{len(common)} stars identified by both")
    pos = {}
    for m in ("sep", "photutils"):
        rows = [stars[m][k] for k in common]
        x = np.array([r["x"] for r in rows], float)
        y = np.array([r["y"] for r in rows], float)
        rr = np.array([r["ra_deg"] for r in rows], float)
        dd = np.array([r["dec_deg"] for r in rows], float)
        sig = np.sqrt(0.5 * (np.array([r["sigma_x"] for r in rows], float) ** 2
                             + np.array([r["sigma_y"] for r in rows], float) ** 2))
        pos[m] = (x, y)
        for order in (1, 2, 3):
            wcs = fit_sky(x, y, rr, dd, fr.shape, sig, order=order)[0]
            px, py = wcs.all_world2pix(rr, dd, 0)
            print(f"  {m} centroids, order {order}: 2-D rms "
                  f"{np.sqrt(np.mean((px - x) ** 2 + (py - y) ** 2)):.3f} px")
    d = np.hypot(pos["sep"][0] - pos["photutils"][0], pos["sep"][1] - pos["photutils"][1])
    print(f"sep − photutils centroid: median {np.median(d):.2f} px, rms "
          f"{np.sqrt(np.mean(d ** 2)):.2f} px")


if __name__ == "__main__":
    main()
