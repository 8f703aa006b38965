"""The whole reduction of a turntable cycle: frames in, station fix and annotated frames out.

Per frame: read (:mod:`zenith_astrometry.frames`), extract the stars
(:mod:`zenith_astrometry.extraction`), identify them against the catalogue
(:mod:`zenith_astrometry.identify`, started from the frame's site, time and nominal camera,
else from a WCS in its header), apparent places at mid-exposure
(:func:`zenith_astrometry.apparent.apparent_places`, topocentric ITRS, normal refraction
from the header's pressure/temperature/humidity when given). A frame that cannot be read,
identified or fitted on its own is skipped with a warning and listed under ``skipped``. Then
one cycle fit (:func:`zenith_astrometry.solver.fit_cycle`), the TAN comparison
(:mod:`zenith_astrometry.tanfit`), one annotated FITS file per frame and ``fix.json``
(:mod:`zenith_astrometry.annotate`). Nothing is written unless a solvable cycle remains.

Pixel coordinates are 0-based, x = column.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import tomllib
from dataclasses import dataclass, field

import numpy as np
from astropy.table import Table, vstack

from zenith_astrometry.exceptions import InputError, SolveError, ZenithError

log = logging.getLogger(__name__)

__all__ = ["FrameStars", "ReduceResult", "frame_stars", "load_config", "plot_cycle",
           "reduce_cycle"]

#: keys of the ``[solver]`` table of the instrument file (passed to fit_cycle)
SOLVER_KEYS = {"mode", "clip", "robust", "frame_sigma_arcsec", "fit_distortion", "fit_axis",
               "dbeta_constraint", "parity", "sense", "fix_pivot", "floor", "frame_components"}
#: keys of the ``[reduce]`` table
REDUCE_KEYS = {"method", "mag_limit", "store", "refraction", "apparent_frame", "tan",
               "sip_order", "exclude_flags", "plots"}
#: detection flags (extraction.FLAGS) whose stars are left out of the fit by default: their
#: centroids are biased (clipped profile, cut window, failed windowed centroid)
EXCLUDE_FLAGS = ("saturated", "edge", "centroid")
MIN_STARS = 6


def load_config(path) -> tuple[dict, dict, dict]:
    """Instrument TOML (docs/frames.md) plus our ``[solver]`` and ``[reduce]`` tables.

    Returns (instrument config for :func:`frames.load_instrument`, solver options,
    reduce options).
    """
    from zenith_astrometry.frames import load_instrument

    if path is None:
        return {}, {}, {}
    if isinstance(path, dict):
        raw = dict(path)
    else:
        try:
            with open(path, "rb") as fh:
                raw = tomllib.load(fh)
        except FileNotFoundError:
            raise InputError(f"config file {path} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"config file {path} is not valid TOML: {exc}") from None
    solver = dict(raw.pop("solver", {}))
    red = dict(raw.pop("reduce", {}))
    for name, got, allowed in (("solver", solver, SOLVER_KEYS), ("reduce", red, REDUCE_KEYS)):
        bad = set(got) - allowed
        if bad:
            raise InputError(f"config file {path}: unknown key(s) {sorted(bad)} in [{name}]")
    return load_instrument(raw), solver, red


@dataclass
class FrameStars:
    """The identified stars of one frame with apparent places (a solver star table)."""

    path: str
    key: str
    stars: Table
    frame: object              # FrameData (the image is kept for non-FITS inputs only)
    n_detected: int
    n_matched: int
    shape: tuple = (0, 0)
    catalog_meta: dict = field(default_factory=dict)
    apparent_meta: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)


def _nominal_camera(frame, cfg, shape=None):
    from zenith_astrometry.camera import CameraModel

    if frame.focal_mm is None or frame.pixel_um is None:
        return None
    h, w = shape if shape is not None else frame.shape
    cam = dict(cfg.get("camera", {}))
    lon = float(frame.site.lon.deg) if frame.site is not None else 0.0
    lat = float(frame.site.lat.deg) if frame.site is not None else 0.0
    return CameraModel(lon_deg=lon, lat_deg=lat, focal_mm=frame.focal_mm,
                       pixel_um=0.5 * (frame.pixel_um[0] + frame.pixel_um[1]),
                       width=w, height=h, **cam)


def _header_wcs(header):
    import warnings

    from astropy.wcs import WCS

    if "CTYPE1" not in header:
        return None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            w = WCS(header)
    except Exception:
        return None
    if not w.has_celestial or not str(w.wcs.ctype[0]).startswith("RA"):
        return None
    return w.celestial


def frame_stars(path, cfg=None, *, key=None, catalog=None, method="sep", mag_limit=None,
                store=None, refraction="header", apparent_frame="itrs",
                exclude_flags=EXCLUDE_FLAGS) -> FrameStars:
    """Read, extract, identify one frame and compute the apparent places of its stars.

    Raises InputError (unreadable), SolveError (no stars / not identifiable) or
    CatalogError (no catalogue).
    """
    from zenith_astrometry import apparent
    from zenith_astrometry.extraction import extract
    from zenith_astrometry.frames import read_frame
    from zenith_astrometry.identify import identify_frame

    cfg = cfg or {}
    try:
        frame = read_frame(path, cfg)
    except OSError as exc:
        raise InputError(f"cannot read {path}: {exc}") from exc
    notes = list(frame.notes)
    if frame.time is None:
        raise InputError(f"{path}: no time tag (DATE-AVG / DATE-OBS)")
    if frame.site is None:
        raise InputError(f"{path}: no station coordinates (OBSGEO-B/L/H or SITELAT/SITELONG)")
    opts = dict(cfg.get("extraction", {}))
    det = extract(frame, method=method, **opts)
    if len(det) < MIN_STARS:
        raise SolveError(f"only {len(det)} star(s) detected")
    cam = _nominal_camera(frame, cfg)
    id_kw = dict(cfg.get("identify", {}))
    id_kw.setdefault("mag_limit", mag_limit)
    id_kw.setdefault("store", store)
    if catalog is None:
        from zenith_astrometry import catalog as catmod

        zra, zdec = apparent.zenith_icrs(frame.site, frame.time)
        h, w = frame.shape
        scale = cam.scale_arcsec if cam is not None else (frame.scale_arcsec or 3.0)
        radius = 0.5 * math.hypot(w, h) * scale / 3600.0 * 1.3 + 0.1
        cat = catmod.cone(zra, zdec, radius, mag_limit=id_kw.get("mag_limit"),
                          store=id_kw.get("store"))
    else:
        cat = catalog
    id_kw.pop("store", None)
    if cam is not None:
        res = identify_frame(det, frame.shape, site=frame.site, time=frame.time, camera=cam,
                             rotation_deg=frame.rotation_deg, catalog=cat, **id_kw)
    else:
        hw = _header_wcs(frame.header)
        if hw is None:
            raise InputError(f"{path}: no start for identification (needs FOCALLEN and "
                             "XPIXSZ, or a celestial WCS in the header)")
        res = identify_frame(det, frame.shape, wcs_hint=hw, time=frame.time, catalog=cat,
                             **id_kw)
    notes += list(res.notes)
    st = res.stars
    cid = np.asarray([c is not None and str(c) not in ("", "None", "--") for c in
                      st["catalog_id"]])
    if "ambiguous" in st.colnames:
        cid &= ~np.asarray(st["ambiguous"], bool)
    n_flagged = 0
    if exclude_flags and "flags" in st.colnames:
        from zenith_astrometry.extraction import FLAGS

        unknown = set(exclude_flags) - set(FLAGS)
        if unknown:
            raise InputError(f"unknown detection flag(s) {sorted(unknown)}; known: "
                             f"{', '.join(FLAGS)}")
        mask = sum(FLAGS[f] for f in exclude_flags)
        flagged = (np.asarray(st["flags"], int) & mask) > 0
        n_flagged = int((flagged & cid).sum())
        cid &= ~flagged
    st = st[cid]
    if n_flagged:
        notes.append(f"{n_flagged} identified star(s) left out for flags "
                     f"{'/'.join(exclude_flags)}")
    if len(st) < MIN_STARS:
        raise SolveError(f"only {len(st)} star(s) identified")
    ids = np.asarray(st["catalog_id"]).astype(str)
    cat_ids = np.asarray(cat["id"]).astype(str)
    index = {c: i for i, c in enumerate(cat_ids)}
    rows = np.array([index.get(c, -1) for c in ids])
    ok = rows >= 0
    st, ids, rows = st[ok], ids[ok], rows[ok]
    sub = cat[rows]
    refr = None
    if refraction == "header" and frame.pressure_hpa is not None and frame.refraction_on:
        refr = {"pressure": frame.pressure_hpa}
        if frame.temperature_c is not None:
            refr["temperature"] = frame.temperature_c
        if frame.humidity is not None:
            refr["humidity"] = frame.humidity
    elif isinstance(refraction, dict):
        refr = refraction
    app = apparent.apparent_places(sub, frame.site, frame.time, frame=apparent_frame,
                                   refraction=refr)
    key = key or os.path.basename(path)
    sx = np.asarray(st["sigma_x"], float) if "sigma_x" in st.colnames else np.full(len(st), 0.1)
    sy = np.asarray(st["sigma_y"], float) if "sigma_y" in st.colnames else sx
    sig = np.sqrt((sx * sx + sy * sy) / 2.0)
    good = np.isfinite(sig) & (sig > 0)
    if not good.all():
        sig[~good] = np.median(sig[good]) if good.any() else 0.1
    t = Table()
    t["id"] = ids
    t["frame"] = np.full(len(st), key)
    t["rotation"] = np.full(len(st), float(frame.rotation_deg))
    t["x"] = np.asarray(st["x"], float)
    t["y"] = np.asarray(st["y"], float)
    t["sigma"] = sig
    t["lon"] = np.asarray(app["lon"], float)
    t["lat"] = np.asarray(app["lat"], float)
    t["ra"] = np.asarray(app["ra"], float)
    t["dec"] = np.asarray(app["dec"], float)
    t["ra_cat"] = np.asarray(sub["ra"], float)
    t["dec_cat"] = np.asarray(sub["dec"], float)
    if "mag" in sub.colnames:
        t["mag"] = np.asarray(sub["mag"], float)
    for colour in ("b_v", "bp_rp"):        # for the quality plot against colour
        if colour in sub.colnames:
            t[colour] = np.asarray(sub[colour], float)
    tx = frame.tilt_x_arcsec if frame.has_tiltmeter else 0.0
    ty = frame.tilt_y_arcsec if frame.has_tiltmeter else 0.0
    t["tilt_x"] = np.full(len(st), float(tx))
    t["tilt_y"] = np.full(len(st), float(ty))
    keep_image = not str(path).lower().endswith((".fits", ".fit", ".fts", ".fz", ".fits.gz",
                                                  ".fit.gz"))
    shape = tuple(frame.shape)
    if not keep_image:
        frame.data = None
        frame.saturated = None
    return FrameStars(path=str(path), key=key, stars=t, frame=frame,
                      n_detected=len(det), n_matched=len(t), shape=shape,
                      catalog_meta={k: cat.meta.get(k) for k in ("source", "release", "epoch")},
                      apparent_meta=dict(app.meta), notes=notes)


@dataclass
class ReduceResult:
    """What :func:`reduce_cycle` did: the fix.json document, the solution, the files."""

    doc: dict
    solution: object
    tan: object
    written: list
    skipped: list


def _out_name(path):
    base = os.path.basename(path)
    low = base.lower()
    if low.endswith((".fits", ".fit", ".fts", ".fits.gz", ".fit.gz")):
        return base
    if low.endswith(".fz"):
        return base[:-3]
    return os.path.splitext(base)[0] + ".fits"


def reduce_cycle(paths, out_dir, config=None, *, catalog=None, progress=True,
                 write=True) -> ReduceResult:
    """Reduce a cycle of frames: see the module docstring.

    Parameters
    ----------
    paths : frame files (FITS, PNG, TIFF) of one cycle.
    out_dir : folder for the annotated frames and ``fix.json`` (created at the end).
    config : instrument TOML path or dict (docs/frames.md) with optional ``[solver]`` and
        ``[reduce]`` tables (docs/cli.md, section reduce).
    catalog : catalogue-star Table to use instead of the store (e.g. a simulator's field).

    Raises
    ------
    SolveError
        No solvable cycle remains (nothing is written).
    """
    from tqdm import tqdm

    from zenith_astrometry.apparent import iers_version
    from zenith_astrometry.solver import fit_cycle, fit_frame
    from zenith_astrometry.tanfit import tan_comparison
    from zenith_astrometry.tiltcal import budget_table

    cfg, solver_opts, red = load_config(config)
    paths = [str(p) for p in paths]
    if not paths:
        raise InputError("no frames given")
    names = [_out_name(p) for p in paths]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise InputError(f"frames with the same file name cannot share one output folder: "
                         f"{sorted(dup)[0]}")
    out_dir = os.path.abspath(out_dir)
    for p in paths:
        if os.path.abspath(os.path.dirname(p)) == out_dir:
            raise InputError(f"the output folder {out_dir} holds the input {p}; choose another")
    skipped, good = [], []
    method = red.get("method", "sep")
    for p in tqdm(paths, desc="frames", file=sys.stderr, disable=not progress, unit="frame"):
        try:
            fs = frame_stars(p, cfg, catalog=catalog, method=method,
                             mag_limit=red.get("mag_limit"), store=red.get("store"),
                             refraction=red.get("refraction", "header"),
                             apparent_frame=red.get("apparent_frame", "itrs"),
                             exclude_flags=tuple(red.get("exclude_flags", EXCLUDE_FLAGS)))
        except (ZenithError, OSError, ValueError) as exc:
            reason = str(exc) or type(exc).__name__
            log.warning("%s skipped: %s", p, reason)
            skipped.append({"file": p, "reason": reason})
            continue
        good.append(fs)
    if not good:
        raise SolveError("no frame of the cycle could be read and identified: "
                         + "; ".join(f"{os.path.basename(s['file'])}: {s['reason']}"
                                     for s in skipped[:3]))
    first = good[0].frame
    model0 = _nominal_camera(first, cfg, good[0].shape)
    if model0 is None:
        # identification through a header WCS: nominal camera from the geodetic zenith
        from zenith_astrometry.camera import CameraModel

        h, w = good[0].shape
        model0 = CameraModel(lon_deg=float(first.site.lon.deg),
                             lat_deg=float(first.site.lat.deg), width=w, height=h)
    # frames that cannot be fitted on their own are skipped (misidentification, too few)
    fitted = []
    for fs in good:
        try:
            fit_frame(fs.stars, model0, per_frame=False)
        except ZenithError as exc:
            log.warning("%s skipped: cannot be fitted: %s", fs.path, exc)
            skipped.append({"file": fs.path, "reason": f"cannot be fitted: {exc}"})
            continue
        fitted.append(fs)
    if not fitted:
        raise SolveError("no frame of the cycle could be fitted")
    table = vstack([fs.stars for fs in fitted], metadata_conflicts="silent")
    site = first.site
    geodetic = (float(site.lon.deg), float(site.lat.deg))
    frame_info = {fs.key: {"time_utc": fs.frame.time.utc.isot, "file": fs.path}
                  for fs in fitted}
    opts = {k: v for k, v in solver_opts.items()}
    # real centroid σ are optimistic for the brightest stars: estimate an error floor
    opts.setdefault("floor", "estimate")
    sol = fit_cycle(table, model0, geodetic=geodetic, frame_info=frame_info,
                    budget=budget_table(cfg), **opts)
    rej = np.asarray(sol.residuals["rejected"])
    tan = None
    if red.get("tan", True):
        try:
            tan = tan_comparison(table, geodetic, exclude=rej, width=model0.width,
                                 height=model0.height)
        except ZenithError as exc:
            log.warning("TAN comparison failed: %s", exc)
    cmeta = fitted[0].catalog_meta
    ameta = fitted[0].apparent_meta
    iers = iers_version()
    provenance = {
        "catalog_source": cmeta.get("source"),
        "catalog_release": cmeta.get("release"),
        "catalog_epoch": cmeta.get("epoch"),
        "iers_table_version": f"{iers.get('package')}; {iers.get('table')}",
        "iers": iers,
        "apparent_frame": ameta.get("frame"),
        "config": None if config is None or isinstance(config, dict) else str(config),
    }
    written = []
    outputs = {}
    try:
        doc = _write_outputs(write, out_dir, fitted, sol, tan, red, provenance, iers, skipped,
                             written, outputs, progress)
    except BaseException:
        for p in written:          # no half-written cycle
            if os.path.exists(p):
                os.unlink(p)
        raise
    return ReduceResult(doc=doc, solution=sol, tan=tan, written=written, skipped=skipped)


def _write_outputs(write, out_dir, fitted, sol, tan, red, provenance, iers, skipped, written,
                   outputs, progress):
    from tqdm import tqdm

    from zenith_astrometry.annotate import annotate_frame, cycle_summary, write_json_atomic

    if write:
        os.makedirs(out_dir, exist_ok=True)
        for fs in tqdm(fitted, desc="annotate", file=sys.stderr, disable=not progress,
                       unit="frame"):
            out = os.path.join(out_dir, _out_name(fs.path))
            fr = fs.frame
            data = fr.data if fr.data is not None else None
            annotate_frame(None if data is not None else fs.path, out, sol, fs.key, tan=tan,
                           site=fr.site, time=fr.time, sip_order=int(red.get("sip_order", 3)),
                           provenance={"catalog_release": provenance["catalog_release"],
                                       "iers_table_version": iers.get("package"),
                                       "apparent_frame": "topocentric ITRS"
                                       if red.get("apparent_frame", "itrs") == "itrs"
                                       else "GAST"},
                           data=data, header=fr.header if data is not None else None,
                           refraction=fs.apparent_meta.get("refraction"))
            written.append(out)
            outputs[fs.key] = out
    doc = cycle_summary(sol, tan=tan, skipped=skipped, provenance=provenance, outputs=outputs)
    for f, fs in zip(doc["frames"], sorted(fitted, key=lambda s: s.key)):
        if str(f["frame"]) == fs.key:
            f["n_detected"] = fs.n_detected
            f["n_identified"] = fs.n_matched
            f["notes"] = fs.notes
    if write and red.get("plots", True) and len(fitted) > 0:
        written.extend(plot_cycle(sol, out_dir, tan))
    if write:
        path = os.path.join(out_dir, "fix.json")
        write_json_atomic(path, doc)
        written.append(path)
    return doc


def plot_cycle(solution, out_dir, tan=None) -> list:
    """The PNGs of a cycle fit: :func:`zenith_astrometry.plots.plot_cycle` (kept here as
    an alias for one release; ``residuals.png``, ``fix_per_frame.png``, ``quality_*.png``)."""
    from zenith_astrometry import plots

    return plots.plot_cycle(solution, out_dir, tan)
