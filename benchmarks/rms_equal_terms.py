"""The TAN-SIP rms of our stars and of astrometry.net's on equal terms (issue 11, the
must-show "a TAN-SIP refit of our stars ≤ max(the reference's rms, 0.7 px)").

    python benchmarks/rms_equal_terms.py openstartracker-more/feb16/2.png [--method sep]

For the reference's ``.corr`` stars and for the stars we identify (from ``--radec`` at the
reference centre and ``--scale``, as tests/realcheck.py): unweighted TAN-SIP fits of orders
1–4 (``zenith_astrometry.wcsfit.fit_wcs``, no clipping) and, per order, the in-sample 2-D
rms (what astrometry.net's ``.wcs`` against its ``.corr`` gives, at its order), the same
made unbiased for the fit's p parameters (× √(2n / (2n − p)), tests/realcheck.py's
``rms_equal_terms``) and the held-out rms (leave-one-out: each star predicted by the fit
to the others). Also the reference WCS's own rms on its stars, and our fit's (the noise
model's weights, the order chosen by held-out residuals).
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
import realcheck  # noqa: E402


def table(label, x, y, ra, dec, shape):
    from zenith_astrometry.wcsfit import fit_wcs

    n = len(x)
    for order in (1, 2, 3, 4):
        p = realcheck.fitted_parameters(order, order == 1)
        if 2 * n <= p + 2:
            break
        f = fit_wcs(x, y, ra, dec, order=order, shape=shape, clip=None)
        px, py = f.wcs.all_world2pix(ra, dec, 0)
        rms = float(np.sqrt(np.mean((px - x) ** 2 + (py - y) ** 2)))
        loo = []
        for i in range(n):
            k = np.arange(n) != i
            g = fit_wcs(x[k], y[k], ra[k], dec[k], order=order, shape=shape, clip=None)
            qx, qy = g.wcs.all_world2pix(ra[i:i + 1], dec[i:i + 1], 0)
            loo.append((qx[0] - x[i]) ** 2 + (qy[0] - y[i]) ** 2)
        print(f"| {label} | {n} | {order} | {p} | {rms:.3f} | "
              f"{realcheck.rms_equal_terms(rms, n, p):.3f} | {np.sqrt(np.mean(loo)):.3f} |")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("frame", help="path below --data (an astrometry.net-solved frame)")
    p.add_argument("--data", default=os.environ.get("ZENITH_REAL_DATA",
                                                    "/work/shared/data/real"))
    p.add_argument("--method", choices=("sep", "photutils"), default="sep")
    args = p.parse_args()
    warnings.simplefilter("ignore")
    from astropy.io import fits

    from zenith_astrometry.interop import read_sources

    path = os.path.join(args.data, args.frame)
    fr, _ref, rms_ref, _scale, _hull = degrade.reference(path)
    corr = read_sources(path[:-4] + ".corr")
    p_ref = realcheck.reference_parameters(fits.getheader(path[:-4] + ".wcs"))
    row = realcheck.check_astrometry_net(path, method=args.method)
    print(f"reference WCS on its {len(corr)} stars: rms {rms_ref:.3f} px ({p_ref} "
          f"parameters), unbiased {row['rms_ref_eq']:.3f}; ours ({args.method}): "
          f"{row['n_ours']} stars, rms {row['rms_ours']:.3f} px at order {row['sip_order']} "
          f"({row['p_ours']} parameters), unbiased {row['rms_ours_eq']:.3f}")
    print("| stars | n | order | p | in-sample rms px | unbiased px | held-out px |")
    print("|---|---|---|---|---|---|---|")
    table("astrometry.net .corr", np.asarray(corr["x"], float), np.asarray(corr["y"], float),
          np.asarray(corr["ra"], float), np.asarray(corr["dec"], float), fr.shape)
    # our identified stars, as realcheck identifies them
    from zenith_astrometry.extraction import extract
    from zenith_astrometry.identify import identify_frame

    h, w = fr.shape
    ra0, dec0 = (float(v) for v in _ref.all_pix2world((w - 1) / 2, (h - 1) / 2, 0))
    res = identify_frame(extract(fr, method=args.method), fr.shape, radec=(ra0, dec0),
                         scale_arcsec=_scale,
                         reextract=lambda t: extract(fr, method=args.method, threshold=t))
    m = res.stars[np.asarray(res.stars["catalog_row"]) >= 0]
    table(f"ours ({args.method})", np.asarray(m["x"], float), np.asarray(m["y"], float),
          np.asarray(m["ra_deg"], float), np.asarray(m["dec_deg"], float), fr.shape)


if __name__ == "__main__":
    main()
