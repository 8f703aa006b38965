"""The must-show checks of identification on the real frames (issue 11), shared by
tests/test_identify_real.py and benchmarks/real_frames.py.

Every frame under the real-data folder is found by globbing: a ``*.png`` with an
astrometry.net ``.wcs`` + ``.corr`` beside it, or a tetra3 TIFF listed in its folder's
``reference_solutions.json`` (cedar-solve). Identification starts from ``--radec`` at the
reference's centre and ``--scale`` (the reference's scale) only.

Figures per frame (astrometry.net frames):
- ``n_ours`` / ``n_ref``: our matched count against the ``.corr`` count (≥ half needed);
- ``max_dev_px``: for every star we identified inside the convex hull of the ``.corr``
  stars, |our detection − the reference WCS at our catalogue star| (≤ max(3 px, 4 × the
  reference's rms));
- ``rms_ours``: the 2-D RMS of our TAN-SIP fit of our stars;
- ``rms_ref``: the 2-D RMS of the ``.corr`` catalogue stars through the reference WCS
  against their field positions (astrometry.net's ``.corr``/``.wcs`` are 1-based FITS
  pixels: converted on reading);
- ``rms_ours_eq`` / ``rms_ref_eq``: the same two on equal terms (:func:`rms_equal_terms`):
  each an in-sample RMS of a fit to its own stars, whose expectation is σ·√(1 − p/2n) for
  p fitted parameters and n stars — astrometry.net's order-2 SIP fits 12 parameters to its
  20–30 stars (a 16 % deflation on 20), ours 8–20 to 10–300 — so each is divided by that
  factor, the unbiased estimate of the per-star scatter. The must-show compares these
  (≤ max(the reference's, 0.7 px)).
tetra3 frames (reference centre, roll, field only): centre within 5″, roll within 0.05°
(cedar-solve's roll = 180° − our position angle of +y for these mirrored frames), no
residual above 1 px, and our rms against theirs (RMSE/scale).
"""

from __future__ import annotations

import glob
import json
import math
import os
import time
import warnings

import numpy as np


def astrometry_net_frames(root):
    out = []
    for p in sorted(glob.glob(os.path.join(root, "**", "*.png"), recursive=True)):
        base = p[:-4]
        if os.path.exists(base + ".wcs") and os.path.exists(base + ".corr"):
            out.append(p)
    return out


def tetra3_frames(root):
    out = []
    for js in sorted(glob.glob(os.path.join(root, "**", "reference_solutions.json"),
                               recursive=True)):
        with open(js) as fh:
            ref = json.load(fh)
        for fn, r in sorted(ref.items()):
            p = os.path.join(os.path.dirname(js), fn)
            if os.path.exists(p):
                out.append((p, r))
    return out


def _ref_wcs(path):
    from astropy.io import fits
    from astropy.wcs import WCS

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return WCS(fits.getheader(path))


def fitted_parameters(order, tangent_fitted):
    """Parameters of a TAN(-SIP) fit of ``order``: 2 × the polynomial terms per axis (the
    constant is CRVAL, the linear terms the CD matrix), + 2 for a fitted tangent point."""
    return 2 * (order + 1) * (order + 2) // 2 + (2 if tangent_fitted else 0)


def rms_equal_terms(rms, n, p):
    """The in-sample 2-D RMS of a fit of ``p`` parameters to ``n`` stars made unbiased:
    E[Σ r²] = σ²·(2n − p) over the 2n coordinates, so rms·√(2n / (2n − p))."""
    dof = 2 * n - p
    return float(rms * math.sqrt(2 * n / dof)) if dof > 0 else float("inf")


def reference_parameters(header):
    """Parameters of astrometry.net's fit behind a ``.wcs`` header: CRVAL and CD (CRPIX is
    fixed) and its SIP terms of order 2…``A_ORDER``, per axis."""
    order = int(header.get("A_ORDER", 1)) if "SIP" in str(header.get("CTYPE1", "")) else 1
    return fitted_parameters(order, False)


def check_astrometry_net(path, method="sep", store=None, **kw):
    """Identify one astrometry.net-solved frame and measure it against the reference."""
    from scipy.spatial import Delaunay

    from zenith_astrometry.extraction import extract
    from zenith_astrometry.frames import read_frame
    from zenith_astrometry.identify import identify_frame
    from zenith_astrometry.interop import read_sources

    base = path[:-4]
    fr = read_frame(path)
    h, w = fr.shape
    ref = _ref_wcs(base + ".wcs")
    cra, cdec = (float(v) for v in ref.all_pix2world((w - 1) / 2, (h - 1) / 2, 0))
    scale = math.sqrt(abs(np.linalg.det(ref.pixel_scale_matrix))) * 3600.0
    corr = read_sources(base + ".corr")
    px, py = ref.all_world2pix(corr["ra"], corr["dec"], 0)
    rms_ref = float(np.sqrt(np.mean((px - corr["x"]) ** 2 + (py - corr["y"]) ** 2)))
    from astropy.io import fits

    p_ref = reference_parameters(fits.getheader(base + ".wcs"))
    t0 = time.perf_counter()
    det = extract(fr, method=method)
    t1 = time.perf_counter()
    res = identify_frame(det, fr.shape, radec=(cra, cdec), scale_arcsec=scale,
                         store=store, reextract=lambda t: extract(fr, method=method,
                                                                  threshold=t), **kw)
    t2 = time.perf_counter()
    m = res.stars[np.asarray(res.stars["catalog_row"]) >= 0]
    mx, my = np.asarray(m["x"], float), np.asarray(m["y"], float)
    qx, qy = ref.all_world2pix(np.asarray(m["ra_deg"], float),
                               np.asarray(m["dec_deg"], float), 0, quiet=True)
    dev = np.hypot(mx - qx, my - qy)
    hull = Delaunay(np.column_stack([corr["x"], corr["y"]]))
    inside = hull.find_simplex(np.column_stack([mx, my])) >= 0
    out = {
        "frame": path, "kind": "astrometry.net", "n_det": len(det),
        "n_ours": int(res.n_matched), "n_ref": len(corr),
        "n_in_hull": int(inside.sum()),
        "max_dev_px": float(dev[inside].max()) if inside.any() else 0.0,
        "dev_bound_px": max(3.0, 4.0 * rms_ref),
        "n_beyond": int((dev[inside] > max(3.0, 4.0 * rms_ref)).sum()),
        "rms_ours": float(res.rms_px), "rms_ref": rms_ref,
        "p_ours": fitted_parameters(int(res.sip_order), int(res.sip_order) == 1),
        "p_ref": p_ref,
        "rms_ours_eq": rms_equal_terms(res.rms_px, int(res.n_matched),
                                       fitted_parameters(int(res.sip_order),
                                                         int(res.sip_order) == 1)),
        "rms_ref_eq": rms_equal_terms(rms_ref, len(corr), p_ref),
        "sip_order": int(res.sip_order),
        "log_odds": res.log_odds, "threshold": res.log_odds_threshold,
        "trials": res.trials, "second_log_odds": res.second_log_odds,
        "accepted": bool(res.decision.get("accepted")),
        "depth_attempt": int(res.decision.get("depth_attempt", 1)),
        "t_extract_s": t1 - t0, "t_identify_s": t2 - t1,
    }
    out["rms_bound"] = max(out["rms_ref_eq"], 0.7)
    return out


def check_tetra3(path, r, method="sep", store=None, **kw):
    """Identify one tetra3 frame and compare with cedar-solve's centre and roll."""
    from zenith_astrometry.extraction import extract
    from zenith_astrometry.frames import read_frame
    from zenith_astrometry.identify import gnomonic, identify_frame, wcs_summary

    fr = read_frame(path)
    _h, w = fr.shape
    scale = r["FOV"] * 3600.0 / w
    t0 = time.perf_counter()
    det = extract(fr, method=method)
    t1 = time.perf_counter()
    res = identify_frame(det, fr.shape, radec=(r["RA"], r["Dec"]), scale_arcsec=scale,
                         epoch=2019.58, store=store,
                         reextract=lambda t: extract(fr, method=method, threshold=t), **kw)
    t2 = time.perf_counter()
    s = wcs_summary(res.wcs)
    xi, eta = gnomonic(s["center_ra"], s["center_dec"], r["RA"], r["Dec"])
    dc = math.degrees(math.hypot(float(xi), float(eta))) * 3600.0
    droll = (r["Roll"] + s["rotation_deg"] - 180.0 + 180.0) % 360.0 - 180.0
    m = res.stars[np.asarray(res.stars["catalog_row"]) >= 0]
    rr = np.hypot(np.asarray(m["resid_x"], float), np.asarray(m["resid_y"], float))
    return {
        "frame": path, "kind": "tetra3", "n_det": len(det),
        "n_ours": int(res.n_matched), "n_ref": int(r["Matches"]),
        "d_centre_arcsec": dc, "d_roll_deg": float(droll),
        "max_resid_px": float(rr.max()) if len(rr) else float("nan"),
        "rms_ours": float(res.rms_px), "rms_ref": float(r["RMSE"]) / s["scale_arcsec"],
        # cedar-solve's RMSE as it reports it (its fit's parameters are not stated: taken
        # as unbiased, which favours it); ours made unbiased
        "rms_ours_eq": rms_equal_terms(res.rms_px, int(res.n_matched),
                                       fitted_parameters(int(res.sip_order),
                                                         int(res.sip_order) == 1)),
        "rms_ref_eq": float(r["RMSE"]) / s["scale_arcsec"],
        "rms_bound": max(float(r["RMSE"]) / s["scale_arcsec"], 0.7),
        "parity": s["parity"], "sip_order": int(res.sip_order),
        "log_odds": res.log_odds, "threshold": res.log_odds_threshold,
        "trials": res.trials, "second_log_odds": res.second_log_odds,
        "accepted": bool(res.decision.get("accepted")),
        "t_extract_s": t1 - t0, "t_identify_s": t2 - t1,
    }


def failures(row):
    """The must-show conditions a row fails (empty when it passes)."""
    bad = []
    if not row["accepted"]:
        bad.append("not accepted")
    if row["n_ours"] < 0.5 * row["n_ref"]:
        bad.append(f"matched {row['n_ours']} < half of {row['n_ref']}")
    if row["rms_ours_eq"] > row["rms_bound"]:
        bad.append(f"rms (equal terms) {row['rms_ours_eq']:.3f} > {row['rms_bound']:.3f} px")
    if row["kind"] == "astrometry.net":
        if row["n_beyond"]:
            bad.append(f"{row['n_beyond']} star(s) off the reference by more than "
                       f"{row['dev_bound_px']:.2f} px (max {row['max_dev_px']:.2f})")
    else:
        if row["d_centre_arcsec"] > 5.0:
            bad.append(f"centre off by {row['d_centre_arcsec']:.2f}″")
        if abs(row["d_roll_deg"]) > 0.05:
            bad.append(f"roll off by {row['d_roll_deg']:.3f}°")
        if row["max_resid_px"] > 1.0:
            bad.append(f"residual {row['max_resid_px']:.2f} px > 1 px")
    return bad
