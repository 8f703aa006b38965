"""Would a shape-outlier flag help the fits? (issue 11, Build 3: blends with stars below
the catalogue limit, elongated blends.)

  python benchmarks/shape_outliers.py [--data DIR] [--z 4]

On every real frame (tests/realcheck.py; the identification from ``--radec`` at the
reference centre), the matched stars' extraction shape (log a and log b of the sep
moments) against the frame's own trend with log SNR; the scatter about it modelled as
s₀² + c²/SNR² (the frame's PSF variation plus the measurement noise, by iterated weighted
least squares of the squared deviations); a star flagged when either axis is more than
``--z`` of that σ off. Prints per frame the matched count, the flagged count, the TAN-SIP
rms (identify.fit_sky) of all matched stars and without the flagged ones, and the median
residual of the flagged and of the other stars.
"""

import argparse
import math
import os
import sys
import warnings

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

import realcheck  # noqa: E402


def shape_z(snr, values):
    """Largest |deviation| / σ over the given log-size arrays (see the module docstring)."""
    z = np.zeros(len(snr))
    A = np.column_stack([np.ones(len(snr)), np.log(snr)])
    B = np.column_stack([np.ones(len(snr)), 1.0 / snr**2])
    for lv in values:
        d = lv - A @ np.linalg.lstsq(A, lv, rcond=None)[0]
        wts = np.ones(len(snr))
        for _ in range(3):
            cc = np.linalg.lstsq(B * wts[:, None], d**2 * wts, rcond=None)[0]
            v = np.maximum(B @ cc, 1e-6)
            wts = 1.0 / v
        z = np.maximum(z, np.abs(d) / np.sqrt(v))
    return z


def _rms(pts, keep, shape, fit_sky):
    x, y, ra, dec, sg = (a[keep] for a in pts)
    _w, rr, *_ = fit_sky(x, y, ra, dec, shape, sg)
    ok = np.isfinite(rr[:, 0])
    return math.sqrt(np.mean(np.sum(rr[ok] ** 2, axis=1))), rr


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=os.environ.get("ZENITH_REAL_DATA",
                                                    "/work/shared/data/real"))
    p.add_argument("--z", type=float, default=4.0)
    args = p.parse_args()
    warnings.simplefilter("ignore")
    from zenith_astrometry.extraction import extract
    from zenith_astrometry.frames import read_frame
    from zenith_astrometry.identify import _det_sigma, fit_sky, identify_frame

    frames = [(f, None) for f in realcheck.astrometry_net_frames(args.data)]
    frames += realcheck.tetra3_frames(args.data)
    for path, r in frames:
        fr = read_frame(path)
        h, w = fr.shape
        if r is None:
            ref = realcheck._ref_wcs(path[:-4] + ".wcs")
            cra, cdec = (float(v) for v in ref.all_pix2world((w - 1) / 2, (h - 1) / 2, 0))
            scale = math.sqrt(abs(np.linalg.det(ref.pixel_scale_matrix))) * 3600.0
            kw = {}
        else:
            cra, cdec, scale, kw = r["RA"], r["Dec"], r["FOV"] * 3600.0 / w, {"epoch": 2019.58}
        res = identify_frame(extract(fr), fr.shape, radec=(cra, cdec), scale_arcsec=scale,
                             **kw)
        s = res.stars
        m = np.flatnonzero(np.asarray(s["catalog_row"]) >= 0)
        snr = np.asarray(s["snr"], float)[m]
        z = shape_z(snr, [np.log(np.asarray(s["a"], float)[m]),
                          np.log(np.asarray(s["b"], float)[m])])
        flag = z > args.z
        x, y = np.asarray(s["x"], float)[m], np.asarray(s["y"], float)[m]
        ra, dec = np.asarray(s["ra_deg"], float)[m], np.asarray(s["dec_deg"], float)[m]
        sg = _det_sigma(np.sqrt(0.5 * (np.asarray(s["sigma_x"], float)[m] ** 2
                                       + np.asarray(s["sigma_y"], float)[m] ** 2)), len(m))

        pts = (x, y, ra, dec, sg)
        rms_all, rr = _rms(pts, np.ones(len(m), dtype=bool), fr.shape, fit_sky)
        r_abs = np.hypot(rr[:, 0], rr[:, 1])
        rms_kept = _rms(pts, ~flag, fr.shape, fit_sky)[0] if flag.any() and (
            ~flag).sum() >= 6 else rms_all
        fl = f"{np.nanmedian(r_abs[flag]):.2f}" if flag.any() else "—"
        print(f"{os.path.relpath(path, args.data)[:58]:58} matched {len(m):4d} flagged "
              f"{int(flag.sum()):3d}  rms {rms_all:.3f} -> {rms_kept:.3f} without the "
              f"flagged  median |r| flagged {fl} others {np.nanmedian(r_abs[~flag]):.2f}")


if __name__ == "__main__":
    main()
