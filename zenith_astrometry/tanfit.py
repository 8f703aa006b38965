"""The TAN / TAN-SIP comparison fits and the TAN-based station fix.

What a general-purpose calibrator would do with the same stars: one WCS per frame, fitted by
:func:`zenith_astrometry.wcsfit.fit_wcs` (linear least squares once the tangent point is
fixed; weights 1/σ² of the centroids; the same stars as the physical model, no further
rejection):

* ``tan``: a TAN whose tangent point is *fitted* (as astrometry.net and SCAMP do), started
  at the projection point ``proj_point`` (the zenith);
* ``tan_sip2``, ``tan_sip3``: TAN-SIP of order 2 and 3 about the tangent point of ``tan``
  (the quadratic terms would absorb a tangent-point shift: it is not re-fitted);
* ``tan_weighted``: a TAN with the tangent point *held* at ``proj_point`` (CD and CRPIX
  fitted): the comparison of a fixed projection point.

The world coordinates are the stars' apparent Earth-fixed (L, B), a spherical coordinate
pair of the same handedness as RA/Dec (``CTYPE`` ``TLON-TAN`` / ``TLAT-TAN``, with ``-SIP``).

The TAN-based station fix: a direction parallel to the turntable axis is imaged at the same
pixel in every frame, so the pixel that two frames 180° apart map to the same direction is
the image of the axis and its direction is the TAN estimate of (Λ, Φ) (no tiltmeter
correction, no shared camera model). Pixels are 0-based, x = column; ``rms_px`` is the
per-axis RMS √(mean((dx² + dy²)/2)).
"""

from __future__ import annotations

import logging
import math
import warnings
from dataclasses import dataclass, field

import numpy as np
from astropy.table import Table

from zenith_astrometry.camera import gnomonic_standard, unit_vector, vector_to_lonlat, wrap_lon
from zenith_astrometry.exceptions import InputError

log = logging.getLogger(__name__)

__all__ = ["FrameTanFits", "TanComparison", "explain_tan_fix", "fit_tan_frame", "tan_comparison",
           "weighted_tan"]

SIP_ORDERS = (2, 3)
#: CTYPE base names of the Earth-fixed (L, B) pair
EARTH_FIXED = ("TLON", "TLAT")


def _wcs_residuals(wcs, x, y, lon, lat):
    """Pixel residuals observed − WCS(world) (px, 0-based)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        xm, ym = wcs.all_world2pix(np.asarray(lon), np.asarray(lat), 0, quiet=True)
    return np.asarray(x) - xm, np.asarray(y) - ym


def weighted_tan(x, y, lon, lat, proj_point, sigma=None):
    """Weighted TAN with the tangent point held at ``proj_point`` (deg): CD and CRPIX by
    linear least squares (weights 1/σ²). Returns an astropy WCS (0-based pixels map through
    ``origin=0``; CRPIX is 1-based as FITS requires) with CRVAL = ``proj_point``."""
    from zenith_astrometry.wcsfit import fit_wcs

    return fit_wcs(x, y, lon, lat, order=1, sigma=sigma, tangent=proj_point,
                   fit_tangent=False, clip=None, ctype=EARTH_FIXED).wcs


@dataclass
class FrameTanFits:
    """The comparison fits of one frame: name -> WCS and name -> residual RMS (px)."""

    key: object
    rotation_deg: float
    n_stars: int
    tilt_arcsec: tuple = (0.0, 0.0)      #: tiltmeter readings (sensor +x, +y) of the frame
    wcs: dict = field(default_factory=dict)
    rms: dict = field(default_factory=dict)
    errors: dict = field(default_factory=dict)
    #: name -> tangent point (lon, lat) deg of each fit; name -> its σ (east, north arcsec)
    #: where fitted
    tangent: dict = field(default_factory=dict)
    tangent_sigma_arcsec: dict = field(default_factory=dict)


def fit_tan_frame(x, y, lon, lat, proj_point, sigma=None, key=0, rotation_deg=0.0,
                  shape=None):
    """All comparison fits of one frame: ``tan``, ``tan_sip2``, ``tan_sip3``, ``tan_weighted``
    (module docstring); ``shape`` (height, width) sets the reference pixel (the frame centre;
    else the stars' extent) and the SIP inverse grid."""
    from zenith_astrometry.exceptions import ZenithError
    from zenith_astrometry.wcsfit import fit_wcs

    out = FrameTanFits(key=key, rotation_deg=float(rotation_deg), n_stars=len(x))
    common = dict(sigma=sigma, clip=None, ctype=EARTH_FIXED, shape=shape)
    fits = [("tan", 1, True), *((f"tan_sip{o}", o, False) for o in SIP_ORDERS),
            ("tan_weighted", 1, False)]
    for name, order, fit_tangent in fits:
        tangent = proj_point
        if name.startswith("tan_sip") and "tan" in out.tangent:
            tangent = out.tangent["tan"]
        try:
            f = fit_wcs(x, y, lon, lat, order=order, tangent=tangent, fit_tangent=fit_tangent,
                        **common)
        except (ZenithError, np.linalg.LinAlgError) as exc:
            # a failed comparison fit must not stop the reduction
            out.errors[name] = str(exc) or type(exc).__name__
            continue
        out.wcs[name] = f.wcs
        out.rms[name] = f.rms_px
        out.tangent[name] = f.tangent
        if fit_tangent:
            out.tangent_sigma_arcsec[name] = f.tangent_sigma_arcsec()
    return out


def _fixed_point(wa, wb, proj_point, start):
    """Pixel (0-based) that two WCS map to the same direction, and that direction (deg)."""
    from scipy.optimize import least_squares

    def resid(p):
        la, ba = wa.all_pix2world(p[0], p[1], 0)
        lb, bb = wb.all_pix2world(p[0], p[1], 0)
        xa, ya = gnomonic_standard(la, ba, *proj_point)
        xb, yb = gnomonic_standard(lb, bb, *proj_point)
        return np.degrees(np.array([xa - xb, ya - yb]).ravel()) * 3600.0

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sol = least_squares(resid, np.asarray(start, float), x_scale=100.0, xtol=1e-12,
                            ftol=1e-14)
        la, ba = wa.all_pix2world(sol.x[0], sol.x[1], 0)
        lb, bb = wb.all_pix2world(sol.x[0], sol.x[1], 0)
    v = unit_vector(float(la), float(ba)) + unit_vector(float(lb), float(bb))
    lon, lat = vector_to_lonlat(v)
    return sol.x, float(lon), float(lat), float(np.max(np.abs(sol.fun)))


@dataclass
class TanComparison:
    """The TAN comparison over a frame or a cycle.

    ``rms`` maps fit name -> per-axis RMS over all stars of all frames (px), each frame with
    its own WCS. ``fix`` is the TAN-based station fix (``lat_deg``, ``lon_deg``, the pairs
    used, their scatter) or None when no two frames are 180° apart.
    """

    proj_point: tuple
    frames: list
    rms: dict
    fix: dict | None
    method: str = "tan"

    def to_dict(self) -> dict:
        d = {name: {"rms_px": v} for name, v in self.rms.items()}
        d["tan_sip"] = {"rms_px": min((self.rms[f"tan_sip{o}"] for o in SIP_ORDERS
                                       if f"tan_sip{o}" in self.rms), default=float("nan")),
                        "orders": {str(o): self.rms.get(f"tan_sip{o}") for o in SIP_ORDERS}}
        d["proj_point"] = {"lon_deg": self.proj_point[0], "lat_deg": self.proj_point[1]}
        d["fix"] = self.fix
        d["frames"] = [{"frame": f.key if isinstance(f.key, str | int) else str(f.key),
                        "rotation_deg": f.rotation_deg, "n_stars": f.n_stars,
                        "rms_px": dict(f.rms), "errors": dict(f.errors),
                        "tangent": _tangent_doc(f)} for f in self.frames]
        return d


def _tangent_doc(f):
    """The fitted tangent point of a frame's ``tan`` fit (deg) and its σ (arcsec)."""
    if "tan" not in f.tangent:
        return None
    sig = f.tangent_sigma_arcsec.get("tan") or (None, None)
    return {"lon_deg": float(f.tangent["tan"][0]), "lat_deg": float(f.tangent["tan"][1]),
            "sigma_east_arcsec": sig[0], "sigma_north_arcsec": sig[1]}


def tan_comparison(stars: Table, proj_point, *, method="tan", exclude=None,
                   width=None, height=None) -> TanComparison:
    """TAN / TAN-SIP fits per frame of a solver star table, and the TAN-based station fix.

    Parameters
    ----------
    stars : solver star table (``x``, ``y`` 0-based px, ``lon``, ``lat`` deg, optional
        ``frame``, ``rotation``, ``sigma``).
    proj_point : (lon_deg, lat_deg) of the zenith used as projection point (the nominal or
        geodetic station; not the physical model's fix, so that the comparison is independent).
    method : which per-frame fit gives the TAN fix (``tan``, ``tan_sip2``, ``tan_sip3``,
        ``tan_weighted``).
    exclude : boolean mask of stars to leave out (e.g. the solver's rejected stars), so
        that both solutions use the same stars.
    width, height : sensor size (px) for the fixed-point search start (default: the stars'
        extent).
    """
    t = stars if isinstance(stars, Table) else Table(stars)
    for c in ("x", "y", "lon", "lat"):
        if c not in t.colnames:
            raise InputError(f"the star table lacks the column {c!r}")
    keep = np.ones(len(t), bool) if exclude is None else ~np.asarray(exclude, bool)
    x = np.asarray(t["x"], float)[keep]
    y = np.asarray(t["y"], float)[keep]
    lon = wrap_lon(np.asarray(t["lon"], float)[keep])
    lat = np.asarray(t["lat"], float)[keep]
    sig = np.asarray(t["sigma"], float)[keep] if "sigma" in t.colnames else None
    frame = np.asarray(t["frame"])[keep] if "frame" in t.colnames else np.zeros(len(x), int)
    rot = np.asarray(t["rotation"], float)[keep] if "rotation" in t.colnames else np.zeros(len(x))
    tilts = np.stack([np.asarray(t[c], float)[keep] if c in t.colnames else np.zeros(len(x))
                      for c in ("tilt_x", "tilt_y")], axis=1)
    pp = (float(wrap_lon(proj_point[0])), float(proj_point[1]))
    frames = []
    sums: dict = {}
    for key in np.unique(frame):
        sel = frame == key
        f = fit_tan_frame(x[sel], y[sel], lon[sel], lat[sel], pp,
                          None if sig is None else sig[sel],
                          key=key.item() if hasattr(key, "item") else key,
                          rotation_deg=rot[sel][0],
                          shape=(height, width) if width and height else None)
        f.tilt_arcsec = (float(tilts[sel][0, 0]), float(tilts[sel][0, 1]))
        frames.append(f)
        for name, wcs in f.wcs.items():
            dx, dy = _wcs_residuals(wcs, x[sel], y[sel], lon[sel], lat[sel])
            s = sums.setdefault(name, [0.0, 0])
            s[0] += float(np.sum((dx * dx + dy * dy) / 2.0))
            s[1] += int(sel.sum())
    n_all = len(x)
    rms = {name: math.sqrt(s[0] / s[1]) for name, s in sums.items() if s[1] == n_all}
    start = ((width - 1) / 2.0 if width else (x.min() + x.max()) / 2.0,
             (height - 1) / 2.0 if height else (y.min() + y.max()) / 2.0)
    fix = _tan_fix(frames, pp, method, start)
    return TanComparison(proj_point=pp, frames=frames, rms=rms, fix=fix, method=method)


def _tan_fix(frames, pp, method, start, tol_deg=5.0):
    """Average the fixed points of all frame pairs 180° (± ``tol_deg``) apart."""
    pairs = []
    used = set()
    for i, fa in enumerate(frames):
        for j in range(i + 1, len(frames)):
            fb = frames[j]
            d = abs((fb.rotation_deg - fa.rotation_deg) % 360.0 - 180.0)
            if d <= tol_deg and method in fa.wcs and method in fb.wcs and (i, j) not in used:
                pairs.append((i, j))
                used.add((i, j))
    if not pairs:
        return None
    pts, vecs, tvecs, rows = [], [], [], []
    for i, j in pairs:
        p, lon, lat, miss = _fixed_point(frames[i].wcs[method], frames[j].wcs[method], pp, start)
        pts.append(p)
        vecs.append(unit_vector(lon, lat))
        # with the tiltmeter readings: the zenith is imaged at the pivot − F·tilt in each frame
        tv = sum(_zenith_direction(frames[m].wcs[method], p, frames[m].tilt_arcsec)
                 for m in (i, j))
        tl, tb = vector_to_lonlat(tv)
        tvecs.append(tv / np.linalg.norm(tv))
        rows.append({"frames": [str(frames[i].key), str(frames[j].key)],
                     "pixel": [float(p[0]), float(p[1])], "lon_deg": lon, "lat_deg": lat,
                     "mismatch_arcsec": miss, "tilt_corrected": {"lon_deg": float(tl),
                                                                "lat_deg": float(tb)}})
    out = _mean_fix(vecs, [(r["lon_deg"], r["lat_deg"]) for r in rows])
    pix = np.mean(pts, axis=0)
    tilted = any(f.tilt_arcsec != (0.0, 0.0) for f in frames)
    return {**out, "method": method, "n_pairs": len(rows),
            "pixel": [float(pix[0]), float(pix[1])], "tilt_corrected": _mean_fix(
                tvecs, [(r["tilt_corrected"]["lon_deg"], r["tilt_corrected"]["lat_deg"])
                        for r in rows]) if tilted else None, "pairs": rows}


def _zenith_direction(wcs, pivot, tilt_arcsec):
    """Unit vector of the direction a WCS maps to pivot − F·tilt (F from the WCS's scale)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scale_deg = math.sqrt(abs(np.linalg.det(wcs.pixel_scale_matrix)))
        f_px = 1.0 / math.radians(scale_deg)
        q = np.asarray(pivot, float) - f_px * np.radians(np.asarray(tilt_arcsec) / 3600.0)
        lon, lat = wcs.all_pix2world(q[0], q[1], 0)
    return unit_vector(float(lon), float(lat))


def _mean_fix(vecs, pairs):
    """Mean direction of the pairs' fixes and its scatter / √n (on the sky, arcsec)."""
    lon, lat = vector_to_lonlat(np.mean(vecs, axis=0))
    lon, lat = float(lon), float(lat)
    cphi = math.cos(math.radians(lat))
    dl = np.array([float(wrap_lon(a - lon)) * 3600.0 * cphi for a, _ in pairs])
    db = np.array([(b - lat) * 3600.0 for _, b in pairs])
    n = len(pairs)
    return {"lat_deg": lat, "lon_deg": lon,
            "sigma_lat_arcsec": float(np.std(db, ddof=1) / math.sqrt(n)) if n > 1 else None,
            "sigma_lon_arcsec": float(np.std(dl, ddof=1) / math.sqrt(n)) if n > 1 else None}


def explain_tan_fix(tan_fix: dict | None, solution) -> dict | None:
    """What the TAN-based fix's difference from the model fix is made of.

    Returns ``difference_arcsec`` (TAN − model, without the tiltmeter correction: ``lat``,
    ``lon_sky``), ``difference_tilt_corrected_arcsec`` (with it; null without tiltmeter
    readings), ``tilt_part_arcsec`` (the two's difference: the rotation-axis tilt the TAN fix
    leaves uncorrected), ``axis_tilt_arcsec`` (the tilt the readings measure, RMS over the
    frames), ``model_sigma_total_arcsec``, ``tan_sigma_arcsec`` (the pairs' scatter / √n),
    and ``summary``: one paragraph for the report.
    """
    if not tan_fix:
        return None
    st = solution.station()
    cphi = math.cos(math.radians(st["lat_deg"]))

    def diff(f):
        if not f:
            return None
        return {"lat": (f["lat_deg"] - st["lat_deg"]) * 3600.0,
                "lon_sky": float(wrap_lon(f["lon_deg"] - st["lon_deg"])) * 3600.0 * cphi}

    d0, d1 = diff(tan_fix), diff(tan_fix.get("tilt_corrected"))
    tilts = np.array([[f.tilt_x_arcsec, f.tilt_y_arcsec] for f in solution.frames])
    axis_tilt = float(np.sqrt(np.mean(np.sum(tilts**2, axis=1)))) if len(tilts) else 0.0
    tsig = {"lat": tan_fix.get("sigma_lat_arcsec"), "lon_sky": tan_fix.get("sigma_lon_arcsec")}
    msig = {"lat": st["sigma_lat_total_arcsec"], "lon_sky": st["sigma_lon_total_arcsec"]}
    out = {"difference_arcsec": d0, "difference_tilt_corrected_arcsec": d1,
           "tilt_part_arcsec": None if d1 is None else {
               k: d0[k] - d1[k] for k in ("lat", "lon_sky")},
           "axis_tilt_arcsec": axis_tilt, "tan_sigma_arcsec": tsig,
           "model_sigma_total_arcsec": msig}

    def fmt(d):
        return f"{d['lat']:+.3f}″ in Φ, {d['lon_sky']:+.3f}″ in Λ·cos Φ"

    text = [f"The TAN-based fix (per-frame TAN fits, the fixed point of frames 180° apart, "
            f"no shared camera model) differs from the model fix by {fmt(d0)}."]
    if d1 is None:
        text.append("There are no tiltmeter readings, so neither fix corrects the "
                    "rotation-axis tilt: the difference is what the per-frame TAN fits lack "
                    "(one shared pivot, focal length, turntable errors, optical-axis offset, "
                    "distortion) plus the scatter of the TAN pairs.")
    else:
        tp = out["tilt_part_arcsec"]
        text.append(f"Of that, {fmt(tp)} is the rotation-axis tilt the tiltmeters read "
                    f"({axis_tilt:.2f}″) and the plain TAN fix leaves uncorrected. With the "
                    f"readings applied (the zenith imaged at the fixed point − F·tilt) the TAN "
                    f"fix differs by {fmt(d1)}: that remainder is what the per-frame TAN fits "
                    "lack (one shared pivot, focal length, turntable errors, optical-axis "
                    "offset, distortion) plus the scatter of the TAN pairs")
        if tsig["lat"] is not None:
            z = [d1[k] / math.hypot(tsig[k], msig[k]) for k in ("lat", "lon_sky")]
            text[-1] += (f" (σ of the TAN fix ≈ {tsig['lat']:.3f}″ / {tsig['lon_sky']:.3f}″; "
                         f"the remainder is {abs(z[0]):.1f}σ / {abs(z[1]):.1f}σ of the two "
                         "fixes' σ combined).")
        else:
            text[-1] += "."
    out["summary"] = " ".join(text)
    return out
