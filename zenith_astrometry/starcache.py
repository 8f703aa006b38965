"""Per-frame star tables stored beside a cycle's outputs, and re-solving from them.

Every cycle the chain writes (``reduce``, ``annotate --cycle``, ``campaign``, ``watch``)
keeps, next to ``fix.json``, one table per fitted frame: ``stars/<stem>.ecsv`` (astropy
ECSV, written atomically inside the output transaction). It holds the frame's identified
stars (flagged ones too, with their flags) and everything that comes after identification
in the chain, so a cycle or a campaign can be solved again — with other solver options, a
different flagged-star policy or the final IERS values of a user's file (``--eop``) —
without reading a pixel (``zenith-astrometry resolve``, :func:`resolve`). The apparent
places are computed again from the catalogue data (:func:`zenith_astrometry.chain.
frame_places`), so a new Earth-orientation file moves the fix; the cycle is solved and
written by :func:`zenith_astrometry.chain.solve_cycle` / :func:`~zenith_astrometry.chain.
write_cycle`, as ``reduce`` does (there is no second chain).

Columns (one row per identified, unambiguous detection; docs/cli.md, ``resolve``):

* ``catalog_id``: catalogue id (string);
* ``x``, ``y`` (pix): centroid, 0-based, x the column; ``sigma_x``, ``sigma_y`` (pix):
  its uncertainty (NaN where the source list had none);
* ``flux``, ``snr``, ``fwhm``: detection values where known; ``flags``: detection flags
  (``extraction.FLAGS``); ``source_index``: row in the frame's detections;
* ``ra``, ``dec`` (deg): ICRS at the catalogue epoch; ``pmra`` (µα·cos δ), ``pmdec``
  (mas/yr); ``parallax`` (mas); ``rv`` (km/s, 0 where unknown); ``epoch`` (Julian year);
  ``mag`` (and ``b_v``, ``bp_rp`` where given).

The ECSV header's ``meta`` holds the frame (file, digest, shape, FITS header, mid-exposure
time as UTC ``jd1``/``jd2`` and ISO, time system, exposure, site as geocentric and geodetic
coordinates, turntable angle, tiltmeter readings, focal length and pixel size, weather and
the refraction used, register station), the extraction and identification provenance, the
catalogue's source/release/epoch, the Earth-orientation values used and the chain options
of the run (instrument tables, solver keywords, policies), which :func:`resolve` takes as
its defaults.
"""

from __future__ import annotations

import glob
import json
import logging
import os

import numpy as np

from zenith_astrometry.exceptions import InputError

log = logging.getLogger(__name__)

__all__ = ["FOLDER", "FORMAT", "VERSION", "frame_stars", "frame_table", "read_frame_table",
           "resolve", "stored_options", "table_paths", "write_frame_table"]

#: the sub-folder of a cycle's output folder holding the star tables
FOLDER = "stars"
FORMAT = "zenith_astrometry frame star table"
VERSION = 1

#: detection columns kept (where present)
DETECTION_COLUMNS = ("x", "y", "sigma_x", "sigma_y", "flux", "snr", "fwhm", "flags",
                     "source_index")
#: catalogue columns kept (where present); ``id`` is written as ``catalog_id``
CATALOG_COLUMNS = ("ra", "dec", "pmra", "pmdec", "parallax", "rv", "mag", "b_v", "bp_rp")
#: ChainOptions fields stored with a table (the defaults of a re-solve)
OPTION_FIELDS = ("instrument", "solver", "method", "refraction", "apparent_frame",
                 "exclude_flags", "floor", "screen", "tan", "sip_order", "tpv_order",
                 "sidecars", "plots", "config_path", "eop", "priors")
UNITS = {"x": "pix", "y": "pix", "sigma_x": "pix", "sigma_y": "pix", "fwhm": "pix",
         "ra": "deg", "dec": "deg", "pmra": "mas / yr", "pmdec": "mas / yr",
         "parallax": "mas", "rv": "km / s", "epoch": "yr"}


def _plain(v):
    """YAML-safe plain values (numpy → Python, tuples → lists, non-finite → None)."""
    from zenith_astrometry.atomic import jsonable

    return json.loads(json.dumps(jsonable(v), default=str))


def frame_table(fs, options=None, *, position: int = 0, left_out: str | None = None):
    """The stored table of one frame (:class:`zenith_astrometry.chain.FrameStars`);
    ``left_out``: why the run left the frame out of its cycle fit (``meta["left_out"]``),
    None for a fitted frame."""
    from astropy.table import Table

    from zenith_astrometry import __version__, validate

    ident = fs.identified
    cat = fs.catalog_rows
    if cat is None:
        raise InputError(f"{fs.path}: no catalogue rows kept for its star table")
    t = Table()
    t["catalog_id"] = np.asarray(cat["id"]).astype(str)
    for c in DETECTION_COLUMNS:
        if c in ident.colnames:
            t[c] = np.asarray(ident[c])
    for c in CATALOG_COLUMNS:
        if c in cat.colnames:
            t[c] = cat[c].data if hasattr(cat[c], "mask") else np.asarray(cat[c])
    epoch = float(cat.meta.get("epoch", 2016.0))
    t["epoch"] = np.full(len(t), epoch)
    for c, u in UNITS.items():
        if c in t.colnames:
            t[c].unit = u
    fd = fs.frame
    path = str(fs.path)
    digest = None
    if os.path.isfile(path):
        try:
            digest = validate.content_digest(path)
        except OSError:
            digest = None
    g = fd.site.to_geodetic("WGS84")
    utc = fd.time.utc
    opts = options if options is not None else None
    stored = {}
    if opts is not None:
        stored = {k: getattr(opts, k) for k in OPTION_FIELDS}
        stored["exclude_flags"] = list(stored["exclude_flags"])
    t.meta.update(_plain({
        "format": FORMAT, "version": VERSION, "software_version": __version__,
        "frame": {
            "file": os.path.abspath(path) if os.path.exists(path) else path,
            "key": fs.key, "position": int(position), "sha256": digest,
            "shape": [int(v) for v in fs.shape],
            "time": {"utc": utc.isot, "jd1": float(utc.jd1), "jd2": float(utc.jd2),
                     "scale": "utc", "timesys": fd.timesys},
            "exptime_s": fd.exptime,
            "site": {"x_m": float(fd.site.x.to_value("m")),
                     "y_m": float(fd.site.y.to_value("m")),
                     "z_m": float(fd.site.z.to_value("m")),
                     "lon_deg": float(g.lon.deg), "lat_deg": float(g.lat.deg),
                     "height_m": float(g.height.to_value("m"))},
            "rotation_deg": float(fd.rotation_deg),
            "tilt_x_arcsec": fd.tilt_x_arcsec if fd.has_tiltmeter else None,
            "tilt_y_arcsec": fd.tilt_y_arcsec if fd.has_tiltmeter else None,
            "focal_mm": fd.focal_mm,
            "pixel_um": None if fd.pixel_um is None else list(fd.pixel_um),
            "weather": {"pressure_hpa": fd.pressure_hpa, "temperature_c": fd.temperature_c,
                        "humidity": fd.humidity, "source": fd.meteo_source},
            "refraction": fs.refraction, "refraction_source": fs.refraction_source,
            "notes": list(getattr(fs, "frame_notes", None) or []),
            "station": None if fs.station is None else fs.station.to_dict(),
            "header": fd.header.tostring() if fd.header is not None else "",
        },
        "extraction": {"source": fs.source, "n_detected": int(fs.n_detected)},
        "identification": fs.identification,
        "catalog": {k: cat.meta.get(k) for k in ("source", "release", "epoch",
                                                  "epoch_scale")},
        "eop": (fs.apparent_meta or {}).get("iers"),
        "options": stored,
        "left_out": None if left_out is None else {"reason": str(left_out)},
    }))
    return t


def write_frame_table(fs, out_dir, options=None, *, position: int = 0,
                      left_out: str | None = None) -> str:
    """Write ``<out_dir>/stars/<stem>.ecsv`` atomically; returns its path (``left_out``:
    :func:`frame_table`)."""
    from zenith_astrometry import atomic
    from zenith_astrometry.chain import output_stem

    folder = os.path.join(out_dir, FOLDER)
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, output_stem(fs.path) + ".ecsv")
    atomic.write_table(frame_table(fs, options, position=position, left_out=left_out), path,
                       "ascii.ecsv")
    return path


def read_frame_table(path):
    """A stored star table (astropy Table with its ``meta``); InputError when it is not
    one."""
    import warnings

    from astropy.table import Table

    path = os.fspath(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            t = Table.read(path, format="ascii.ecsv")
    except FileNotFoundError:
        raise InputError(f"no such star table: {path}") from None
    except Exception as exc:
        raise InputError(f"{path} is not a readable star table: "
                         f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
                         ) from None
    if t.meta.get("format") != FORMAT:
        raise InputError(f"{path} is not a zenith_astrometry star table")
    if int(t.meta.get("version", 0)) > VERSION:
        raise InputError(f"{path}: star-table version {t.meta.get('version')} is newer than "
                         f"this software reads ({VERSION})")
    need = {"catalog_id", "x", "y", "ra", "dec", "epoch"}
    missing = need - set(t.colnames)
    if missing:
        raise InputError(f"{path}: star table without the column(s) {sorted(missing)}")
    return t


def _frame_data(meta: dict):
    from astropy import units as u
    from astropy.coordinates import EarthLocation
    from astropy.io import fits
    from astropy.time import Time

    from zenith_astrometry.frames import FrameData

    fr = meta["frame"]
    tm, site, w = fr["time"], fr["site"], fr.get("weather") or {}
    try:
        hdr = fits.Header.fromstring(fr.get("header") or "")
    except Exception:
        hdr = fits.Header()
    pix = fr.get("pixel_um")
    return FrameData(
        data=np.empty((0, 0), dtype=np.float32), header=hdr, path=fr["file"],
        time=Time(float(tm["jd1"]), float(tm["jd2"]), format="jd", scale="utc"),
        exptime=fr.get("exptime_s"),
        site=EarthLocation.from_geocentric(site["x_m"] * u.m, site["y_m"] * u.m,
                                           site["z_m"] * u.m),
        focal_mm=fr.get("focal_mm"), pixel_um=None if pix is None else tuple(pix),
        rotation_deg=float(fr.get("rotation_deg") or 0.0),
        tilt_x_arcsec=fr.get("tilt_x_arcsec"), tilt_y_arcsec=fr.get("tilt_y_arcsec"),
        pressure_hpa=w.get("pressure_hpa"), temperature_c=w.get("temperature_c"),
        humidity=w.get("humidity"), timesys=tm.get("timesys") or "UTC",
        notes=list(fr.get("notes") or []), meteo_source=w.get("source"))


def _station(d):
    if not d:
        return None
    from zenith_astrometry.stations import Station

    ref = d.get("reference_dov") or {}
    return Station(name=d["name"], lat_deg=d["lat_deg"], lon_deg=d["lon_deg"],
                   height_m=d["height_m"], xi_arcsec=ref.get("xi_arcsec"),
                   eta_arcsec=ref.get("eta_arcsec"),
                   sigma_xi_arcsec=ref.get("sigma_xi_arcsec"),
                   sigma_eta_arcsec=ref.get("sigma_eta_arcsec"))


def frame_stars(table, options):
    """A stored table (or its path) → :class:`zenith_astrometry.chain.FrameStars`, through
    the chain's :func:`~zenith_astrometry.chain.frame_places` with ``options`` (the
    flagged-star and refraction policies, the apparent places under the options' IERS
    file). No pixels are read."""
    from astropy.table import Table

    from zenith_astrometry import chain

    if not isinstance(table, Table):
        table = read_frame_table(table)
    meta = table.meta
    fd = _frame_data(meta)
    n = len(table)
    stars = Table()
    for c in DETECTION_COLUMNS:
        if c in table.colnames:
            stars[c] = np.asarray(table[c])
    if "flags" not in stars.colnames:
        stars["flags"] = np.zeros(n, int)
    stars["catalog_row"] = np.arange(n)
    stars["catalog_id"] = np.asarray(table["catalog_id"]).astype(str)
    cat = Table()
    cat["id"] = np.asarray(table["catalog_id"]).astype(str)
    for c in CATALOG_COLUMNS:
        if c in table.colnames:
            col = table[c]
            cat[c] = col.data if hasattr(col, "mask") else np.asarray(col)
    epochs = np.unique(np.asarray(table["epoch"], float))
    if len(epochs) > 1:
        raise InputError(f"{fd.path}: a star table with several catalogue epochs")
    cmeta = dict(meta.get("catalog") or {})
    cat.meta.update({k: v for k, v in cmeta.items() if v is not None})
    cat.meta["epoch"] = float(epochs[0]) if len(epochs) else 2016.0
    fr = meta["frame"]
    ext = meta.get("extraction") or {}
    return chain.frame_places(fd, stars, cat, options, key=fr["key"],
                              shape=tuple(fr["shape"]), notes=fd.notes,
                              source=ext.get("source", "extraction"),
                              identification=meta.get("identification") or {},
                              station=_station(fr.get("station")),
                              n_detected=ext.get("n_detected"))


def table_paths(folder) -> list[str]:
    """The star tables of a cycle's output folder, in the cycle's order."""
    return [p for p, _ in _tables(folder)]


def _tables(folder) -> list:
    """(path, table) of every star table of a cycle's output folder, in the cycle's
    order (each read once)."""
    paths = glob.glob(os.path.join(os.fspath(folder), FOLDER, "*.ecsv"))
    tables = [(p, read_frame_table(p)) for p in paths]
    tables.sort(key=lambda pt: (int(pt[1].meta["frame"].get("position", 0)), pt[0]))
    return tables


def stored_options(table) -> dict:
    """The chain options a stored table was made with (:data:`OPTION_FIELDS`)."""
    if not hasattr(table, "meta"):
        table = read_frame_table(table)
    return dict(table.meta.get("options") or {})


# --------------------------------------------------------------------------------------------
# re-solving
# --------------------------------------------------------------------------------------------

def resolve_options(stored: dict, *, config=None, solver=None, eop=None, **fields):
    """The chain options of a re-solve: the stored run's options (or, with ``config``, an
    instrument TOML file's tables instead), the ``solver`` keywords over them, ``eop`` (a
    user's IERS file; default: the run's own file, or astropy's bundled table) and other
    :class:`~zenith_astrometry.chain.ChainOptions` ``fields``."""
    from zenith_astrometry import chain

    stored = dict(stored or {})
    if eop is None and stored.get("eop") is not None:
        eop = stored["eop"]
        if not os.path.isfile(eop):
            raise InputError(f"the Earth-orientation file of the stored run {eop} is gone: "
                             "give --eop FILE")
    bad = set(solver or {}) - chain.SOLVER_KEYS
    if bad:
        raise InputError(f"unknown solver option(s) {sorted(bad)}; known: "
                         f"{', '.join(sorted(chain.SOLVER_KEYS))}")
    if config is not None:
        return chain.ChainOptions.from_config(config, solver=dict(solver or {}), eop=eop,
                                              **fields)
    kw = {k: stored[k] for k in OPTION_FIELDS if k in stored and k != "eop"}
    if "exclude_flags" in kw:
        kw["exclude_flags"] = tuple(kw["exclude_flags"] or ())
    kw["solver"] = {**dict(kw.get("solver") or {}), **dict(solver or {})}
    kw.update({k: v for k, v in fields.items() if v is not None})
    return chain.ChainOptions(eop=eop, **kw)


def _originals(tables) -> tuple[bool, str | None]:
    """Whether every frame file is still there unchanged (so annotated copies can be
    written): (True, None) or (False, why)."""
    from zenith_astrometry import chain, validate

    for t in tables:
        fr = t.meta["frame"]
        f = fr["file"]
        if not (os.path.isfile(f) and chain._is_fits_path(f)):
            return False, f"{os.path.basename(f)} is not there (or not FITS)"
        if fr.get("sha256") and validate.content_digest(f) != fr["sha256"]:
            return False, f"{os.path.basename(f)} changed since its stars were stored"
    return True, None


def _original_skips(folder, tables=()) -> list[dict]:
    """The frames the stored run skipped (its ``fix.json``) that have no star table (those
    never identified); a frame left out of the fit has one (``tables``) and is solved
    again."""
    try:
        with open(os.path.join(folder, "fix.json"), encoding="utf-8") as fh:
            doc = json.load(fh)
    except (OSError, ValueError):
        return []
    have = {os.path.abspath(str(t.meta["frame"]["file"])) for t in tables}
    return [{"file": s.get("file"), "reason": f"(stored run) {s.get('reason')}"}
            for s in doc.get("skipped") or [] if isinstance(s, dict)
            and os.path.abspath(str(s.get("file"))) not in have]


def _left_out_note(tables) -> list[str]:
    """A note naming the frames the stored run left out of its fit (reconsidered now)."""
    out = [(os.path.basename(str(t.meta["frame"]["file"])), t.meta["left_out"]["reason"])
           for t in tables if t.meta.get("left_out")]
    if not out:
        return []
    return [f"{len(out)} frame(s) left out of the stored run's cycle fit reconsidered under "
            "this run's options: " + "; ".join(f"{n} ({why})" for n, why in out)]


def _cached_extract(path, options, tables=None):
    """The campaign's per-frame task on a stored table (``tables``: frame file → table or
    its path): (path, FrameStars | None, reason)."""
    from zenith_astrometry import chain

    try:
        return path, frame_stars(tables[path], options), None
    except Exception as exc:  # whatever a stored frame raises, it is skipped and named
        return path, None, chain.log_skip(chain.skip_record(path, exc), log)["reason"]


def resolve(source, out_dir, *, config=None, solver=None, eop=None, annotate="auto",
            overwrite=False, progress=False, workers=0, **fields) -> dict:
    """Solve a stored cycle or campaign again from its star tables (no pixels read).

    Parameters
    ----------
    source : a cycle's output folder (``stars/`` beside ``fix.json``: ``reduce``,
        ``annotate --cycle``, ``watch``) or a campaign's (``campaign.json`` and one folder
        per cycle).
    out_dir : the new output folder (written as ``reduce``/``campaign`` write theirs, as one
        transaction; never the source).
    config, solver, eop, **fields : :func:`resolve_options`.
    annotate : ``"auto"`` (annotated copies of the frames when every frame file is still
        there unchanged, its SHA-256 as stored), True (required) or False.
    workers : campaign only: Dask workers (0: serial, the default; no pixels to read).

    Returns
    -------
    dict : ``kind`` (``"cycle"`` or ``"campaign"``), ``source``, ``out``, ``annotated``,
    ``notes`` and ``document`` (the new ``fix.json``, or the campaign summary).
    """
    source = os.path.abspath(os.fspath(source))
    out = os.path.abspath(os.fspath(out_dir))
    if not os.path.isdir(source):
        raise InputError(f"{source} is not a folder")
    if out == source or out.startswith(source + os.sep):
        raise InputError("the output folder must not be (inside) the stored run's folder")
    if annotate not in ("auto", True, False):
        raise InputError(f"annotate must be 'auto', True or False, not {annotate!r}")
    if os.path.isdir(os.path.join(source, FOLDER)):
        return _resolve_cycle(source, out, config, solver, eop, annotate, overwrite,
                              progress, fields)
    if os.path.isfile(os.path.join(source, "campaign.json")):
        return _resolve_campaign(source, out, config, solver, eop, annotate, overwrite,
                                 progress, workers, fields)
    raise InputError(f"{source} holds no stored star tables ({FOLDER}/) and no campaign "
                     "(campaign.json)")


def _decide_annotation(tables, annotate, notes) -> bool:
    if annotate is False:
        return False
    ok, why = _originals(tables)
    if not ok:
        if annotate is True:
            raise InputError(f"cannot write annotated frames: {why}")
        notes.append(f"annotated frames not written: {why} (fix.json, sidecars, plots and "
                     "star tables are)")
    return ok


def _resolve_cycle(source, out, config, solver, eop, annotate, overwrite, progress, fields):
    from zenith_astrometry import chain

    pairs = _tables(source)
    if not pairs:
        raise InputError(f"{os.path.join(source, FOLDER)} holds no star table")
    paths = [p for p, _ in pairs]
    tables = [t for _, t in pairs]
    notes = []
    opts = resolve_options(stored_options(tables[0]), config=config, solver=solver, eop=eop,
                           progress=progress, overwrite=overwrite, **fields)
    opts = opts.but(annotated=_decide_annotation(tables, annotate, notes))
    skipped0 = _original_skips(source, tables)
    notes.extend(_left_out_note(tables))

    def work(folder):
        frames, skipped = [], list(skipped0)
        for t in tables:
            try:
                frames.append(frame_stars(t, opts))
            except Exception as exc:  # whatever a stored frame raises: skipped and named
                skipped.append(chain.log_skip(chain.skip_record(t.meta["frame"]["file"], exc),
                                              log))
        result = chain.solve_cycle(frames, opts, skipped=skipped)
        result.notes.extend([f"solved again from the star tables of {source} (no pixels "
                             "read)", *notes])
        result.provenance["resolved_from"] = source
        if folder is not None:
            chain.write_cycle(result, folder, opts)
        return result

    result, tx = chain._in_transaction(out, opts, "resolve", paths, work)
    chain._relocate(result, tx)
    return {"kind": "cycle", "source": source, "out": str(tx.final),
            "annotated": bool(opts.annotated), "notes": notes,
            "document": chain.outputs_document(result)}


def _resolve_campaign(source, out, config, solver, eop, annotate, overwrite, progress,
                      workers, fields):
    import functools

    from zenith_astrometry import campaign

    try:
        with open(os.path.join(source, "campaign.json"), encoding="utf-8") as fh:
            summary = json.load(fh)
        entries = list(summary["cycles"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{source}/campaign.json is not a campaign summary: {exc}") from None
    cycles, tables, all_tables, notes = [], {}, [], []
    for c in entries:
        name = str(c.get("cycle"))
        if c.get("status") != "ok" or not c.get("out_dir"):
            notes.append(f"cycle {name} failed in the stored run: not solved again")
            continue
        folder = os.path.join(source, os.path.basename(os.path.normpath(c["out_dir"])))
        pairs = _tables(folder) if os.path.isdir(folder) else []
        if not pairs:
            notes.append(f"cycle {name}: no star tables in {folder}: not solved again")
            continue
        files = []
        for _, t in pairs:
            f = t.meta["frame"]["file"]
            files.append(f)
            tables[f] = t
            all_tables.append(t)
        notes.extend(f"cycle {name}: {n}" for n in _left_out_note([t for _, t in pairs]))
        cycles.append(campaign.Cycle(name=name, station=str(c.get("station") or ""),
                                     files=files, notes=list(c.get("notes") or []),
                                     skipped=_original_skips(folder, [t for _, t in pairs])))
    if not cycles:
        raise InputError(f"{source}: no solved cycle with star tables")
    opts = resolve_options(stored_options(all_tables[0]), config=config, solver=solver,
                           eop=eop, **fields)
    opts = opts.but(annotated=_decide_annotation(all_tables, annotate, notes))
    doc = campaign.run_campaign(cycles, out, workers=int(workers or 0), progress=progress,
                                options=opts, overwrite=overwrite,
                                extract=functools.partial(_cached_extract, tables=tables),
                                extra={"resolved_from": source, "notes": notes})
    return {"kind": "campaign", "source": source, "out": doc["out_dir"],
            "annotated": bool(opts.annotated), "notes": notes, "document": doc}
