"""Writing the compensator's results back into FITS, and the cycle summary ``fix.json``.

For every input frame a **new** FITS file (the input is never touched; written atomically
to a temporary file in the output folder, then renamed) holding:

- the input's HDUs, with the ``ZA_*`` keywords of docs/fits-output.md in the primary header
  (station fix and 1σ, deflection of the vertical, this frame's RMS and star counts, every
  model parameter, software and data provenance);
- a TAN-SIP approximation of the fitted camera model as the primary WCS of the image HDU
  (:func:`zenith_astrometry.wcs.tan_sip_header`; ICRS when the frame's site and time are
  known, else the Earth-fixed ``TLON``/``TLAT`` pair), with its approximation error
  ``ZA_SIPER``/``ZA_SIPIE``;
- a BINTABLE ``ZA_STARS``: per star the catalogue id, observed and corrected x/y (0-based
  px), model position, residuals, catalogue and apparent coordinates, weight, rejected flag;
- the standard TAN comparison fit of this frame in an HDU of its own, ``ZA_TAN``
  (header-only image HDU whose WCS is the TAN with a fitted tangent point, as astrometry.net
  and SCAMP fit it (:mod:`zenith_astrometry.wcsfit`); alternate WCS ``W`` the TAN with the
  tangent point held at the zenith; RMS of every comparison fit as keywords).

Annotating an annotated file again replaces our keywords and HDUs, never duplicates them.
Pixel coordinates in tables are 0-based (x = column); FITS WCS keywords follow the FITS
convention (CRPIX 1-based).
"""

from __future__ import annotations

import math
import os
import warnings

import numpy as np
from astropy.io import fits
from astropy.table import Table

from zenith_astrometry import atomic
from zenith_astrometry._version import __version__
from zenith_astrometry.camera import FrameState
from zenith_astrometry.exceptions import InputError

__all__ = ["ZA_EXTNAMES", "annotate_frame", "cycle_summary", "frame_keywords",
           "identification_keywords", "observation_keywords", "primary_keywords",
           "refraction_keywords", "strip_annotation", "write_fix_json", "write_json_atomic"]

ZA_EXTNAMES = ("ZA_STARS", "ZA_TAN")

#: primary-WCS keywords removed before ours are written (FITS WCS paper I-III, SIP, TPV)
_WCS_PREFIXES = ("CTYPE", "CRPIX", "CRVAL", "CDELT", "CUNIT", "CD1_", "CD2_", "PC1_", "PC2_",
                 "CROTA", "PV1_", "PV2_", "PS1_", "PS2_", "A_", "B_", "AP_", "BP_", "CRDER",
                 "CSYER")
_WCS_KEYS = ("WCSAXES", "WCSNAME", "LONPOLE", "LATPOLE", "RADESYS", "EQUINOX",
             "A_ORDER", "B_ORDER", "AP_ORDER", "BP_ORDER", "A_DMAX", "B_DMAX")


def _is_wcs_key(key: str) -> bool:
    if key in _WCS_KEYS:
        return True
    return any(key.startswith(p) for p in _WCS_PREFIXES) and not key.startswith("ZA_")


def strip_annotation(hdul: fits.HDUList) -> fits.HDUList:
    """Remove our HDUs, our ``ZA_*`` keywords and the primary WCS we wrote (in place)."""
    for name in ZA_EXTNAMES:
        while name in [h.name for h in hdul]:
            del hdul[name]
    for hdu in hdul:
        hdr = hdu.header
        ours = hdr.get("ZA_VERS") is not None or hdr.get("ZA_WCS") is not None
        for key in list(dict.fromkeys(hdr.keys())):
            if key.startswith("ZA_") or (ours and _is_wcs_key(key)):
                del hdr[key]
        # our comment cards
        for i in reversed(range(len(hdr))):
            if hdr.cards[i].keyword in ("COMMENT", "HISTORY") and "zenith_astrometry" in str(
                    hdr.cards[i].value):
                del hdr[i]
    return hdul


def _image_hdu_index(hdul) -> int:
    for i, h in enumerate(hdul):
        if h.is_image and h.data is not None and getattr(h.data, "ndim", 0) == 2:
            return i
    return 0


def _set(hdr, key, value, comment):
    if value is None:
        return
    if isinstance(value, float | np.floating):
        value = float(value)
        if not math.isfinite(value):
            return
    if isinstance(value, np.integer):
        value = int(value)
    if isinstance(value, np.bool_):
        value = bool(value)
    hdr[key] = (value, comment)


def _frame_index(solution, frame_key) -> int:
    keys = [f.key for f in solution.frames]
    for i, k in enumerate(keys):
        if k == frame_key or str(k) == str(frame_key):
            return i
    raise InputError(f"frame {frame_key!r} is not part of the solution")


def primary_keywords(hdr, solution, i, provenance, tan_fix):
    """Set the ``ZA_`` keywords of frame ``i`` of ``solution`` in the header ``hdr`` (in place).

    ``provenance``: dict with ``catalog_release``, ``iers_table_version``, ``apparent_frame``;
    ``tan_fix``: the TAN-based fix (dict with ``lat_deg``/``lon_deg``) or None.
    The keywords are listed in docs/fits-output.md.
    """
    fr = solution.frames[i]
    m = solution.model
    st = solution.station()
    _set(hdr, "ZA_VERS", __version__, "zenith_astrometry version")
    _set(hdr, "ZA_LAT", st["lat_deg"], "[deg] astronomical latitude Phi (cycle fix)")
    _set(hdr, "ZA_LON", st["lon_deg"], "[deg] astronomical longitude Lambda, east +")
    _set(hdr, "ZA_ELAT", st["sigma_lat_arcsec"], "[arcsec] 1 sigma of Phi")
    _set(hdr, "ZA_ELON", st["sigma_lon_arcsec"], "[arcsec] 1 sigma of Lambda on sky (x cos Phi)")
    _set(hdr, "ZA_CLL", st["corr_lat_lon"], "correlation of Phi and Lambda")
    _set(hdr, "ZA_SLAT", st["sigma_lat_sys_arcsec"], "[arcsec] systematic sigma of Phi (budget)")
    _set(hdr, "ZA_SLON", st["sigma_lon_sys_arcsec"], "[arcsec] systematic sigma of Lambda on sky")
    _set(hdr, "ZA_TLAT", st["sigma_lat_total_arcsec"], "[arcsec] total sigma of Phi")
    _set(hdr, "ZA_TLON", st["sigma_lon_total_arcsec"], "[arcsec] total sigma of Lambda on sky")
    dov = solution.dov()
    if dov is not None:
        _set(hdr, "ZA_XI", dov["xi_arcsec"], "[arcsec] DOV xi = Phi - phi (north-south)")
        _set(hdr, "ZA_ETA", dov["eta_arcsec"], "[arcsec] DOV eta = (Lambda - lambda) cos phi")
        _set(hdr, "ZA_EXI", dov["sigma_xi_arcsec"], "[arcsec] 1 sigma of xi")
        _set(hdr, "ZA_EETA", dov["sigma_eta_arcsec"], "[arcsec] 1 sigma of eta")
        _set(hdr, "ZA_GLAT", dov["geodetic_lat_deg"], "[deg] geodetic latitude phi used")
        _set(hdr, "ZA_GLON", dov["geodetic_lon_deg"], "[deg] geodetic longitude lambda used")
    _set(hdr, "ZA_RMS", fr.rms_px, "[pix] per-axis RMS of this frame's residuals")
    _set(hdr, "ZA_NSTAR", fr.n_stars, "stars used in this frame")
    _set(hdr, "ZA_NREJ", fr.n_rejected, "stars rejected in this frame")
    _set(hdr, "ZA_CRMS", solution.rms_px, "[pix] per-axis RMS of the cycle's residuals")
    _set(hdr, "ZA_CNST", solution.n_stars, "stars used in the cycle")
    _set(hdr, "ZA_NFRM", len(solution.frames), "frames in the cycle fit")
    _set(hdr, "ZA_FRAME", str(fr.key), "label of this frame in the cycle fit")
    _set(hdr, "ZA_FLAT", fr.lat_deg, "[deg] Phi from this frame alone")
    _set(hdr, "ZA_FLON", fr.lon_deg, "[deg] Lambda from this frame alone")
    _set(hdr, "ZA_FELAT", fr.sigma_lat_arcsec, "[arcsec] 1 sigma of ZA_FLAT")
    _set(hdr, "ZA_FELON", fr.sigma_lon_arcsec, "[arcsec] 1 sigma of ZA_FLON on sky")
    # model parameters
    s = solution.sigma
    _set(hdr, "ZA_F", m.focal_px, "[pix] focal length F = f / pixel")
    _set(hdr, "ZA_EF", s["focal_px"], "[pix] 1 sigma of ZA_F")
    _set(hdr, "ZA_FMM", m.focal_mm, "[mm] focal length f")
    _set(hdr, "ZA_PIXUM", m.pixel_um, "[um] pixel size")
    _set(hdr, "ZA_THET0", m.theta0_deg, "[deg] image rotation theta0")
    _set(hdr, "ZA_ETHE0", s["theta_deg"] * 3600.0, "[arcsec] 1 sigma of theta0")
    _set(hdr, "ZA_SENSE", m.sense, "rotation sense s: theta = theta0 + s beta + dbeta")
    _set(hdr, "ZA_PARIT", m.parity, "image parity p")
    _set(hdr, "ZA_XC", m.xc, "[pix] pivot x, 0-based (image of the rotation axis)")
    _set(hdr, "ZA_YC", m.yc, "[pix] pivot y, 0-based")
    _set(hdr, "ZA_EXC", s["xc"], "[pix] 1 sigma of ZA_XC (0: held)")
    _set(hdr, "ZA_EYC", s["yc"], "[pix] 1 sigma of ZA_YC (0: held)")
    _set(hdr, "ZA_PIVFX", bool(solution.pivot_fixed), "pivot held fixed (degenerate)")
    _set(hdr, "ZA_ROT", fr.rotation_deg, "[deg] nominal turntable angle beta")
    _set(hdr, "ZA_DBETA", fr.dbeta_arcsec, "[arcsec] turntable error dbeta of this frame")
    _set(hdr, "ZA_EDBET", fr.sigma_dbeta_arcsec, "[arcsec] 1 sigma of ZA_DBETA")
    _set(hdr, "ZA_DBCON", solution.dbeta_constraint, "dbeta constraint")
    _set(hdr, "ZA_TILTX", fr.tilt_x_arcsec, "[arcsec] tiltmeter reading along +x applied")
    _set(hdr, "ZA_TILTY", fr.tilt_y_arcsec, "[arcsec] tiltmeter reading along +y applied")
    _set(hdr, "ZA_AXX", m.axis_x_arcsec, "[arcsec] optical-axis offset along +x")
    _set(hdr, "ZA_AXY", m.axis_y_arcsec, "[arcsec] optical-axis offset along +y")
    _set(hdr, "ZA_K1", m.k1, "radial distortion k1 (rho = r / F)")
    _set(hdr, "ZA_K2", m.k2, "radial distortion k2")
    _set(hdr, "ZA_PPX", m.ppx, "[pix] principal point x, 0-based")
    _set(hdr, "ZA_PPY", m.ppy, "[pix] principal point y, 0-based")
    _set(hdr, "ZA_SIGS", solution.sigma_scale, "scale of the centroid sigmas (REML)")
    _set(hdr, "ZA_SIGF", solution.frame_sigma_arcsec, "[arcsec] per-frame common error")
    _set(hdr, "ZA_SIGFE", bool(solution.frame_sigma_estimated), "ZA_SIGF estimated (REML)")
    _set(hdr, "ZA_SFEW", solution.frame_sigma_east_arcsec,
         "[arcsec] per-frame common error east-west")
    _set(hdr, "ZA_SFNS", solution.frame_sigma_north_arcsec,
         "[arcsec] per-frame common error north-south")
    _set(hdr, "ZA_FLOOR", solution.floor_px, "[pix] error floor added to the centroid sigmas")
    _set(hdr, "ZA_CHI2", solution.chi2_reduced, "reduced chi2 of the cycle fit")
    _set(hdr, "ZA_MODE", solution.mode, "solver mode")
    if tan_fix:
        _set(hdr, "ZA_TFLAT", tan_fix.get("lat_deg"), "[deg] Phi from per-frame TAN fits")
        _set(hdr, "ZA_TFLON", tan_fix.get("lon_deg"), "[deg] Lambda from per-frame TAN fits")
    prov = provenance or {}
    _set(hdr, "ZA_CAT", prov.get("catalog_release"), "star catalogue release")
    _set(hdr, "ZA_IERS", prov.get("iers_table_version"), "Earth-orientation table")
    _set(hdr, "ZA_APFRM", prov.get("apparent_frame"), "apparent-place frame")
    _set(hdr, "ZA_TIME", fr.time_utc, "mid-exposure UTC used")


#: TIMESYS values → the astropy scale their date strings are read in (GPS: TAI − 19 s)
_TIMESYS_SCALE = {"UTC": "utc", "TAI": "tai", "TT": "tt", "GPS": "tai"}


def _mjd_of(value, timesys):
    """MJD (in the header's own time scale) of a FITS date string, or None."""
    from astropy.time import Time

    try:
        return float(Time(str(value).strip(), scale=_TIMESYS_SCALE.get(timesys, "utc")).mjd)
    except (ValueError, TypeError):
        return None


def observation_keywords(hdr, frame=None, *, site=None, time=None, timesys=None,
                         source_header=None) -> fits.Header:
    """Set the observation keywords a FITS reader checks, consistent with each other (in
    place): ``DATE-OBS`` with ``MJD-OBS``, ``DATE-AVG`` with ``MJD-AVG`` (the mid-exposure
    instant the reduction used, in the header's ``TIMESYS``), ``OBSGEO-X/Y/Z`` (m) with
    ``OBSGEO-L/B/H`` (deg east, deg, m), so that ``astropy.wcs.WCS(header)`` has nothing to
    fix. ``frame`` (a FrameData) gives site, time, time system and the input header."""
    from astropy.time import TimeDelta

    from zenith_astrometry.camera import wrap_lon

    if frame is not None:
        site = frame.site if site is None else site
        time = frame.time if time is None else time
        timesys = timesys or getattr(frame, "timesys", None)
        source_header = frame.header if source_header is None else source_header
    src = source_header if source_header is not None else hdr
    timesys = str(timesys or src.get("TIMESYS", "UTC")).strip().upper()
    if timesys not in _TIMESYS_SCALE:
        timesys = "UTC"
    if time is not None:
        if "TIMESYS" in src or timesys != "UTC":
            hdr["TIMESYS"] = (timesys, "time scale of the DATE-* and MJD-* keywords")
        for date_key, mjd_key in (("DATE-OBS", "MJD-OBS"), ("DATE-AVG", "MJD-AVG")):
            if date_key in src and str(src[date_key]).strip():
                value = str(src[date_key]).strip()
                if date_key == "DATE-OBS" and "T" not in value and src.get("TIME-OBS"):
                    value = f"{value}T{str(src['TIME-OBS']).strip()}"
                hdr[date_key] = (src[date_key], src.comments[date_key] or None)
            elif date_key == "DATE-AVG":
                t = time.utc if timesys == "UTC" else getattr(time, _TIMESYS_SCALE[timesys])
                if timesys == "GPS":
                    t = t - TimeDelta(19.0, format="sec")
                t.precision = 6
                value = t.isot
                hdr[date_key] = (value, f"[{timesys}] mid-exposure used")
            else:
                continue
            mjd = src.get(mjd_key) if mjd_key in src else _mjd_of(value, timesys)
            if mjd is not None:
                hdr[mjd_key] = (float(mjd), f"[d] MJD of {date_key}")
    if site is not None:
        x, y, z = (float(v.to_value("m")) for v in site.geocentric)
        lon, lat, h = geodetic_iau1976(x, y, z)
        hdr["OBSGEO-X"] = (x, "[m] station geocentric X (ITRS)")
        hdr["OBSGEO-Y"] = (y, "[m] station geocentric Y")
        hdr["OBSGEO-Z"] = (z, "[m] station geocentric Z")
        hdr["OBSGEO-L"] = (float(wrap_lon(lon)), "[deg] station lon, east + (IAU 1976)")
        hdr["OBSGEO-B"] = (lat, "[deg] station lat (IAU 1976 ellips.)")
        hdr["OBSGEO-H"] = (h, "[m] station height (IAU 1976 ellips.)")
    return hdr


#: the ellipsoid wcslib checks OBSGEO-B/L/H against OBSGEO-X/Y/Z with (IAU 1976)
IAU1976_A_M, IAU1976_INV_F = 6378140.0, 298.257


def geodetic_iau1976(x, y, z) -> tuple[float, float, float]:
    """Geocentric (m) → geodetic (lon deg, lat deg, h m) on the IAU 1976 ellipsoid, the one
    wcslib uses to check ``OBSGEO-B/L/H`` against ``OBSGEO-X/Y/Z`` (to 1 m): writing both
    with it lets ``astropy.wcs.WCS`` read the header without a ``FITSFixedWarning``. (On
    WGS84 the height differs by ≈ 3 m; the station's WGS84 coordinates are ``ZA_GLAT``/
    ``ZA_GLON`` and the exact geocentric triple.)"""
    a = IAU1976_A_M
    f = 1.0 / IAU1976_INV_F
    e2 = f * (2.0 - f)
    p = math.hypot(x, y)
    lon = math.degrees(math.atan2(y, x))
    lat = math.atan2(z, p * (1.0 - e2))
    h = 0.0
    for _ in range(10):
        n = a / math.sqrt(1.0 - e2 * math.sin(lat) ** 2)
        h = p / math.cos(lat) - n
        lat = math.atan2(z, p * (1.0 - e2 * n / (n + h)))
    return lon, math.degrees(lat), h


def refraction_keywords(hdr, refraction, source=None) -> fits.Header:
    """The normal refraction undone in the ICRS WCS (``ZA_REFP``/``ZA_REFT``/``ZA_REFH``)
    and where its weather came from (``ZA_REFS``), in place; ``ZA_REFP = 0`` when off."""
    r = refraction or {}
    _set(hdr, "ZA_REFP", float(r.get("pressure", 0.0)),
         "[hPa] pressure of the refraction undone in the WCS (0: none)")
    _set(hdr, "ZA_REFT", r.get("temperature"), "[degC] temperature of that refraction")
    _set(hdr, "ZA_REFH", r.get("humidity"), "relative humidity (0-1) of that refraction")
    if source:
        _set(hdr, "ZA_REFS", str(source)[:68], "source of the refraction weather")
    return hdr


def identification_keywords(hdr, decision) -> fits.Header:
    """The identification's accept/reject decision (docs/frames.md, "The decision") in
    ``hdr`` (in place): ``ZA_IDMET`` (``pattern`` / ``prediction``), ``ZA_IDLO`` (ln odds
    against chance), ``ZA_IDTHR`` (the threshold it passed), ``ZA_IDTRI`` (trials),
    ``ZA_IDDEP`` (extraction depth); nothing for no decision (a stored run without one)."""
    if not decision or decision.get("log_odds") is None:
        return hdr
    _set(hdr, "ZA_IDMET", str(decision.get("method") or ""), "identification method")
    _set(hdr, "ZA_IDLO", float(decision["log_odds"]), "[nats] ln odds of the match vs chance")
    if decision.get("threshold") is not None:
        _set(hdr, "ZA_IDTHR", float(decision["threshold"]), "[nats] ln odds needed")
    if decision.get("trials") is not None:
        _set(hdr, "ZA_IDTRI", int(decision["trials"]), "hypotheses counted as trials")
    if decision.get("depth_attempt") is not None:
        _set(hdr, "ZA_IDDEP", int(decision["depth_attempt"]), "extraction depth that decided")
    return hdr


def frame_keywords(solution, i, sip, *, tan=None, provenance=None, refraction=None,
                   refraction_source=None, decision=None) -> fits.Header:
    """The TAN-SIP WCS and the ``ZA_`` keywords (docs/fits-output.md) of frame ``i``, as
    written into an annotated frame: for pipelines that write their own files (BANZAI)."""
    hdr = sip.header.copy()
    with warnings.catch_warnings():
        # long provenance strings get their comments truncated, as in annotated files
        warnings.simplefilter("ignore", fits.verify.VerifyWarning)
        primary_keywords(hdr, solution, i, provenance, tan.fix if tan is not None else None)
        refraction_keywords(hdr, refraction, refraction_source)
        identification_keywords(hdr, decision)
        hdr = fits.Header.fromstring(hdr.tostring())  # truncate once, not at every write
    hdr["ZA_WCS"] = ("TAN-SIP", "primary WCS: approximation of the camera model")
    hdr["ZA_SIPOR"] = (int(sip.order), "SIP order of the primary WCS")
    return hdr


def _stars_hdu(solution, frame_key) -> fits.BinTableHDU:
    r = solution.residuals
    sel = np.asarray([str(v) == str(frame_key) for v in r["frame"]])
    t = Table()
    t["id"] = np.asarray(r["id"]).astype(str)[sel]
    for name, unit in (("x", "pix"), ("y", "pix"), ("x_corr", "pix"), ("y_corr", "pix"),
                       ("x_model", "pix"), ("y_model", "pix"), ("dx", "pix"), ("dy", "pix"),
                       ("sigma", "pix")):
        t[name] = np.asarray(r[name], float)[sel]
        t[name].unit = unit
    t["weight"] = np.asarray(r["weight"], float)[sel]
    t["weight"].unit = "pix-2"
    t["rejected"] = np.asarray(r["rejected"], bool)[sel]
    t["lon"] = np.asarray(r["lon"], float)[sel]
    t["lat"] = np.asarray(r["lat"], float)[sel]
    t["lon"].unit = t["lat"].unit = "deg"
    for name in ("ra_cat", "dec_cat", "ra", "dec", "pmra", "pmdec", "mag"):
        if name in r.colnames:
            t[name] = np.asarray(r[name], float)[sel]
            t[name].unit = {"pmra": "mas/yr", "pmdec": "mas/yr", "mag": "mag"}.get(name, "deg")
    hdu = fits.BinTableHDU(t, name="ZA_STARS")
    h = hdu.header
    h["ZA_PIX0"] = (0, "pixel coordinates are 0-based, x = column")
    h["COMMENT"] = "zenith_astrometry: per-star results of the cycle fit for this frame"
    h["COMMENT"] = ("zenith_astrometry: x,y observed; x_corr,y_corr = observed minus fitted "
                    "error effects; dx,dy = observed - model")
    h["COMMENT"] = ("zenith_astrometry: lon,lat apparent topocentric Earth-fixed; ra_cat,"
                    "dec_cat catalogue ICRS; ra,dec ICRS at the instant")
    return hdu


def _tan_hdu(tan, frame_key) -> fits.BinTableHDU | None:
    if tan is None:
        return None
    f = next((f for f in tan.frames if str(f.key) == str(frame_key)), None)
    if f is None:
        return None
    rows = Table(names=("fit", "rms_px", "crpix1", "crpix2", "crval1", "crval2", "cd1_1",
                        "cd1_2", "cd2_1", "cd2_2", "sip_order"),
                 dtype=("U16", float, float, float, float, float, float, float, float, float,
                        int))
    for name, wcs in f.wcs.items():
        cd = wcs.wcs.cd if wcs.wcs.has_cd() else wcs.pixel_scale_matrix
        rows.add_row((name, f.rms[name], wcs.wcs.crpix[0], wcs.wcs.crpix[1], wcs.wcs.crval[0],
                      wcs.wcs.crval[1], cd[0, 0], cd[0, 1], cd[1, 0], cd[1, 1],
                      0 if wcs.sip is None else int(wcs.sip.a_order)))
    rows["rms_px"].unit = "pix"
    hdu = fits.BinTableHDU(rows, name="ZA_TAN")
    h = hdu.header
    if "tan" in f.wcs:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            h.update(f.wcs["tan"].to_header())
    if "tan_weighted" in f.wcs:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            h.update(f.wcs["tan_weighted"].to_header(key="W"))
    h["ZA_TMETH"] = ("TAN, tangent point fitted (wcsfit)", "header WCS of this HDU")
    h["ZA_WMETH"] = ("TAN, tangent point held at zenith", "alternate WCS W")
    for name, key in (("tan", "ZA_TRMS"), ("tan_sip2", "ZA_S2RMS"), ("tan_sip3", "ZA_S3RMS"),
                      ("tan_weighted", "ZA_WRMS")):
        if name in f.rms:
            _set(h, key, f.rms[name], f"[pix] per-axis RMS of the {name} fit")
    _set(h, "ZA_TNST", f.n_stars, "stars in the comparison fits")
    _set(h, "ZA_PPLON", tan.proj_point[0], "[deg] projection point (nominal zenith) lon")
    _set(h, "ZA_PPLAT", tan.proj_point[1], "[deg] projection point lat")
    if tan.fix:
        _set(h, "ZA_TFLAT", tan.fix["lat_deg"], "[deg] TAN-based fix Phi (cycle)")
        _set(h, "ZA_TFLON", tan.fix["lon_deg"], "[deg] TAN-based fix Lambda (cycle)")
    h["COMMENT"] = ("zenith_astrometry: world axes TLON/TLAT = apparent Earth-fixed (L, B), "
                    "lon east-positive; CRPIX 1-based")
    return hdu


def annotate_frame(src, out_path, solution, frame_key, *, tan=None, site=None, time=None,
                   sip_order=3, provenance=None, data=None, header=None,
                   refraction=None, approx=None, frame=None, refraction_source=None,
                   decision=None) -> dict:
    """Write one annotated copy of a frame.

    Parameters
    ----------
    src : path of the input frame (FITS; any other format needs ``data``), or None with
        ``data``.
    out_path : the new FITS file (must not be the input).
    solution : :class:`~zenith_astrometry.solver.CycleSolution` of the cycle.
    frame_key : the frame's label in the solution.
    tan : :class:`~zenith_astrometry.tanfit.TanComparison` of the cycle, optional.
    site, time : the frame's station (EarthLocation) and mid-exposure Time: with both the
        primary WCS is ICRS, else Earth-fixed.
    sip_order : order of the TAN-SIP approximation.
    provenance : dict with ``catalog_release``, ``iers_table_version``, ``apparent_frame``.
    data, header : the image (and header) when ``src`` is not a FITS file.
    refraction : the normal refraction (dict of :func:`~zenith_astrometry.apparent.apparent_places`)
        the star directions of the fit were computed with: the camera model works against
        refracted directions, and the ICRS WCS has the refraction undone exactly
        (:class:`~zenith_astrometry.wcs.CameraWCS`). Ignored for the Earth-fixed WCS.
    approx : the frame's TAN-SIP approximation when already computed (the chain's
        ``FrameResult.sip``), else it is fitted here.
    frame : the frame's FrameData: its site, time and header give the observation
        keywords (:func:`observation_keywords`).
    refraction_source : where the refraction's weather came from (``ZA_REFS``).
    decision : the frame's identification decision (``ZA_ID*``,
        :func:`identification_keywords`), or None.

    Returns
    -------
    dict with ``path``, ``sip_max_error_px``, ``sip_max_error_inverse_px``.
    """
    out_path = os.path.abspath(out_path)
    if src is not None and os.path.exists(out_path) and os.path.exists(src) and \
            os.path.samefile(out_path, src):
        raise InputError(f"the annotated frame would overwrite its input {src}")
    i = _frame_index(solution, frame_key)
    if data is not None:
        hdul = fits.HDUList([fits.PrimaryHDU(np.asarray(data), header=header)])
    else:
        if src is None:
            raise InputError("annotate_frame needs a FITS input or the image data")
        try:
            # the stored pixels are copied as they are (memory-mapped, unscaled: BZERO and
            # BSCALE stay), read and written once; the input is opened read-only
            hdul = fits.open(src, memmap=True, do_not_scale_image_data=True)
        except OSError as exc:
            raise InputError(f"cannot read {src} as FITS: {exc}") from exc
    with hdul:
        approx = _annotate_hdul(hdul, out_path, solution, i, tan=tan, site=site, time=time,
                                sip_order=sip_order, provenance=provenance,
                                refraction=refraction, approx=approx, frame=frame,
                                refraction_source=refraction_source, decision=decision)
    return {"path": out_path, "sip_max_error_px": approx.max_error_px,
            "sip_max_error_inverse_px": approx.max_error_inverse_px}


def _annotate_hdul(hdul, out_path, solution, i, *, tan, site, time, sip_order, provenance,
                   refraction, approx, frame, refraction_source, decision=None):
    """Annotate the HDUs of one frame (in place) and write them to ``out_path``; returns
    the TAN-SIP approximation used."""
    from zenith_astrometry.wcs import tan_sip_header

    fr = solution.frames[i]
    strip_annotation(hdul)
    k_img = _image_hdu_index(hdul)
    state = FrameState(rotation_deg=fr.rotation_deg, dbeta_arcsec=fr.dbeta_arcsec,
                       tilt_x_arcsec=fr.tilt_x_arcsec, tilt_y_arcsec=fr.tilt_y_arcsec)
    icrs = site is not None and time is not None
    refr = dict(refraction) if refraction else None
    if approx is None:
        approx = tan_sip_header(solution.model, state, order=sip_order, site=site, time=time,
                                refraction=refr)
    img_hdr = hdul[k_img].header
    for key in list(dict.fromkeys(img_hdr.keys())):
        if _is_wcs_key(key):
            del img_hdr[key]
    for card in approx.header.cards:
        if card.keyword not in ("COMMENT", "HISTORY", ""):
            img_hdr[card.keyword] = (card.value, card.comment)
    img_hdr.add_comment("zenith_astrometry: primary WCS = TAN-SIP approximation of the model"
                        if k_img == 0 else "zenith_astrometry: WCS = TAN-SIP of the model")
    if not str(approx.header.get("CTYPE1", "")).startswith("RA"):
        img_hdr.add_comment("zenith_astrometry: TLON/TLAT = apparent Earth-fixed L, B")
    img_hdr["ZA_WCS"] = ("TAN-SIP", "primary WCS: approximation of the camera model")
    if icrs:
        refraction_keywords(img_hdr, refr, refraction_source)
    observation_keywords(img_hdr, frame, site=site, time=time)
    img_hdr["ZA_SIPOR"] = (int(approx.order), "SIP order of the primary WCS")
    prim = hdul[0].header
    primary_keywords(prim, solution, i, provenance, tan.fix if tan is not None else None)
    identification_keywords(prim, decision)
    if k_img != 0:
        prim["ZA_SIPER"] = (approx.max_error_px, "[px] max TAN-SIP error vs the camera model")
        prim["ZA_SIPIE"] = (approx.max_error_inverse_px, "[px] max error of the inverse")
    hdul.append(_stars_hdu(solution, fr.key))
    th = _tan_hdu(tan, fr.key)
    if th is not None:
        hdul.append(th)
    _atomic_write_hdul(out_path, hdul)
    return approx


def _atomic_write_hdul(path, hdul):
    with atomic.atomic_path(path, suffix=".fits") as tmp, warnings.catch_warnings():
        # long string values (CONTINUE cards) and HIERARCH are legal; keep stderr quiet
        warnings.simplefilter("ignore", fits.verify.VerifyWarning)
        hdul.writeto(tmp, overwrite=True, output_verify="fix")


def write_json_atomic(path, doc) -> None:
    """Write a strict JSON document atomically (NaN/inf become null)."""
    atomic.write_json(path, doc)


def mean_time(times):
    """The mean of UTC ISO instants (TAI arithmetic), as an ISO UTC string; None if none."""
    from astropy.time import Time

    ok = [t for t in times if t]
    if not ok:
        return None
    t = Time(ok, scale="utc")
    return Time(np.mean(t.tai.mjd), format="mjd", scale="tai").utc.isot


def cycle_summary(solution, *, tan=None, skipped=(), provenance=None, outputs=None) -> dict:
    """The ``fix.json`` document of a cycle (docs/cli.md, section reduce).

    ``outputs`` maps frame label -> annotated file written (added as ``annotated``).
    """
    d = solution.to_dict()
    st = d["station"]
    dov = d["dov"]
    frames = []
    for f in d["frames"]:
        g = dict(f)
        if outputs and str(f["frame"]) in {str(k) for k in outputs}:
            g["annotated"] = {str(k): v for k, v in outputs.items()}[str(f["frame"])]
        frames.append(g)
    c = solution.station_covariance
    cphi = math.cos(math.radians(solution.model.lat_deg))
    # (Φ, Λ·cos Φ) on the sky, arcsec²
    j = np.array([[0.0, 1.0], [cphi, 0.0]])
    csky = j @ c @ j.T
    times = [f.get("time_utc") for f in d["frames"]]
    doc = {
        "station": dict(st),
        "dov": None if dov is None else dict(dov),
        "parameters": d["parameters"],
        "sigma": d["sigma"],
        "error_parameters": d["error_parameters"],
        "frames": frames,
        "tan_fix": None,
        "tan_fix_explained": None,
        "tan": None,
        "time_utc": {"mean": mean_time(times), "frames": times},
        "covariance": {
            "station": {"names": ["lat", "lon_sky"], "unit": "arcsec2",
                        "matrix": csky.tolist()},
            "parameters": d["covariance"],
        },
        "n_stars": d["n_stars"],
        "n_frames": d["n_frames"],
        "rms_px": d["rms_px"],
        "rejected": d["rejected"],
        "skipped": list(skipped),
        "n_skipped": len(skipped),
        "n_skipped_unexpected": sum(1 for s in skipped if isinstance(s, dict)
                                    and s.get("unexpected")),
        "rotation_sense": d["rotation_sense"],
        "pivot_fixed": d["pivot_fixed"],
        "dbeta_constraint": d["dbeta_constraint"],
        "sigma_scale": d["sigma_scale"],
        "frame_sigma_arcsec": d["frame_sigma_arcsec"],
        "frame_sigma_estimated": d["frame_sigma_estimated"],
        "floor_px": d["floor_px"],
        "chi2_reduced": d["chi2_reduced"],
        "mode": d["mode"],
        "converged": d["converged"],
        "notes": d["notes"],
        "error_budget": d["error_budget"],
        "systematic_budget": d["systematic_budget"],
        "frame_sigma_east_arcsec": d["frame_sigma_east_arcsec"],
        "frame_sigma_north_arcsec": d["frame_sigma_north_arcsec"],
        "frame_components": d["frame_components"],
        "priors": d["priors"],
        "excluded": d["excluded"],
        "provenance": {"software_version": __version__, **(provenance or {})},
    }
    if tan is not None:
        td = tan.to_dict()
        doc["tan_fix"] = td["fix"]
        from zenith_astrometry.tanfit import explain_tan_fix

        doc["tan_fix_explained"] = explain_tan_fix(td["fix"], solution)
        doc["tan"] = {k: td[k] for k in ("tan", "tan_sip", "tan_weighted") if k in td}
        doc["tan"]["proj_point"] = td["proj_point"]
    return doc


def write_fix_json(path, solution, **kwargs) -> dict:
    """Write ``fix.json`` (atomically) and return the document."""
    doc = cycle_summary(solution, **kwargs)
    write_json_atomic(path, doc)
    return doc
