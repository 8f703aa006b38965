"""The stage contract: one small API that every pipeline adapter calls.

An adapter (the BANZAI stage, the generic ``annotate`` command, the Dask campaign) hands a
frame in, and optionally a source table, and gets identified stars, the camera model and its
WCS, the ``ZA_`` keywords and a report back — for one frame (:func:`solve_frame`) or for a
whole turntable cycle (:func:`solve_cycle`). The stage holds no science of its own: it
calls the core in order,

    frames.read_frame → extraction.extract (or interop / the given sources)
    → identify → apparent places → solver.fit_cycle → wcs.tan_sip_header → annotate

A frame may be given as a path (FITS, PNG, TIFF), a :class:`~zenith_astrometry.frames.
FrameData`, a ``(data, header)`` pair, an astropy ``CCDData``, an ``HDUList`` (its first
image HDU) or an image HDU. A source table may be given as a file (SExtractor FITS_LDAC /
ASCII_HEAD, astrometry.net ``.axy``/``.xyls``/``.corr``: read by :mod:`~zenith_astrometry.
interop`), or as an in-memory table with ``x``, ``y`` (state ``one_based=True`` for FITS
pixels, e.g. BANZAI's ``CAT``).

Pixel coordinates are 0-based everywhere in this API, x the column, the centre of the first
pixel at (0, 0); 1-based inputs are converted on entry. World coordinates are ICRS degrees.
Errors are :class:`~zenith_astrometry.exceptions.ZenithError` subclasses with one clear
sentence (an unreadable frame: ``InputError``; no star identified or no fit: ``SolveError``).

See docs/stage.md for a worked example.
"""

from __future__ import annotations

import logging
import os
import tempfile
import warnings
from dataclasses import dataclass, field

import numpy as np
from astropy.io import fits
from astropy.table import Table
from astropy.time import TimeDelta

from zenith_astrometry.exceptions import InputError, SolveError

log = logging.getLogger(__name__)

__all__ = [
    "CycleResult",
    "FrameResult",
    "PreparedFrame",
    "as_frame",
    "detections_from_table",
    "prepare_frame",
    "solve_cycle",
    "solve_frame",
    "write_cycle",
]


# --------------------------------------------------------------------------------------------
# frames and sources in
# --------------------------------------------------------------------------------------------

def _header_of(obj):
    meta = getattr(obj, "meta", None)
    if meta is None:
        meta = getattr(obj, "header", None)
    if meta is None:
        return fits.Header()
    if isinstance(meta, fits.Header):
        return meta.copy()
    hdr = fits.Header()
    for k, v in dict(meta).items():
        try:
            hdr[k] = v
        except (ValueError, KeyError):
            continue
    return hdr


def as_frame(frame, header=None, *, instrument=None, name=None, **overrides):
    """Any supported frame → :class:`~zenith_astrometry.frames.FrameData`.

    Parameters
    ----------
    frame : path, FrameData, 2-D array (with ``header``), astropy ``CCDData``,
        ``fits.HDUList`` or an image HDU.
    header : the FITS header of an array frame.
    instrument : instrument TOML file or dict (keyword mapping and constants, see
        docs/frames.md).
    name : a name for the frame in reports (default: the path, or ``"frame"``).
    **overrides : FrameData fields that win over the header (``time=``, ``site=``,
        ``focal_mm=``, ``pixel_um=``, ``rotation_deg=``, …).

    Notes
    -----
    In-memory frames are parsed by the same header reader as files
    (:func:`zenith_astrometry.frames.read_frame`), through a temporary FITS file, so that the
    header conventions are one and the same. Pixel data are ``data[y, x]``.
    """
    from zenith_astrometry import frames

    if isinstance(frame, frames.FrameData):
        for k, v in overrides.items():
            if v is not None:
                setattr(frame, k, v)
        return frame
    if isinstance(frame, str | os.PathLike):
        fd = frames.read_frame(frame, instrument, **overrides)
        if name:
            fd.path = str(name)
        return fd
    if isinstance(frame, fits.HDUList):
        hdus = [h for h in frame if h.is_image and h.data is not None and h.data.ndim >= 2]
        if not hdus:
            raise InputError("the HDUList holds no image")
        hdr = hdus[0].header.copy()
        if hdus[0] is not frame[0]:
            for card in frame[0].header.cards:
                if card.keyword and card.keyword not in hdr and card.keyword not in (
                        "SIMPLE", "EXTEND", "NAXIS", "BITPIX", "COMMENT", "HISTORY"):
                    hdr[card.keyword] = (card.value, card.comment)
        data = hdus[0].data
    elif isinstance(frame, fits.PrimaryHDU | fits.ImageHDU | fits.CompImageHDU):
        data, hdr = frame.data, frame.header.copy()
    elif isinstance(frame, np.ndarray):
        data, hdr = frame, (header.copy() if header is not None else fits.Header())
    elif hasattr(frame, "data") and (hasattr(frame, "meta") or hasattr(frame, "header")):
        data = np.asarray(frame.data)
        hdr = header.copy() if header is not None else _header_of(frame)
    else:
        raise InputError(f"cannot read a frame from a {type(frame).__name__}")
    data = np.asarray(data)
    if data.ndim != 2:
        raise InputError(f"a frame must be a 2-D image, not {data.ndim}-D")
    for key in ("SIMPLE", "XTENSION", "BITPIX", "NAXIS", "NAXIS1", "NAXIS2", "EXTEND",
                "BZERO", "BSCALE", "PCOUNT", "GCOUNT"):
        hdr.remove(key, ignore_missing=True, remove_all=True)
    with tempfile.TemporaryDirectory(prefix="zenith-stage-") as tmp:
        path = os.path.join(tmp, "frame.fits")
        arr = data if data.dtype.kind == "f" else data.astype(np.float64)
        fits.PrimaryHDU(arr, header=hdr).writeto(path)
        fd = frames.read_frame(path, instrument, **overrides)
    fd.path = str(name) if name else "frame"
    return fd


#: BANZAI's CAT flag bits → ours (extraction.FLAGS): 1 bad pixel, 2 deblended, 4 saturated,
#: 8 near the edge, 16 cosmic ray in the aperture
_BANZAI_FLAGS = {1: "centroid", 2: "blended", 4: "saturated", 8: "edge", 16: "centroid"}


def detections_from_table(table, *, one_based: bool, flags_map=None) -> Table:
    """An in-memory source table → our detections table (0-based pixels).

    Parameters
    ----------
    table : astropy Table (or anything ``Table()`` accepts) with ``x``, ``y`` and
        optionally ``flux``, ``fluxerr`` (or ``snr``), ``sigma_x``/``sigma_y`` (px),
        ``x2``/``y2`` (second moments, px²) or ``a``/``b`` (px), ``fwhm``, ``flag``/``flags``.
    one_based : True when ``x``, ``y`` are FITS pixels (the first pixel's centre at 1, 1),
        as in BANZAI's ``CAT``, SExtractor and astrometry.net; they are converted by − 1.
    flags_map : {bit: our flag name} for the table's flag bits (default: BANZAI's).

    Returns
    -------
    Table with ``x``, ``y``, ``sigma_x``, ``sigma_y``, ``flux``, ``snr``, ``fwhm``, ``flags``
    and ``source_index`` (the row in the input table).

    Notes
    -----
    Without given centroid uncertainties they are approximated by the Gaussian-PSF,
    background-limited Cramér–Rao relation σ_x ≈ √2·σ_PSF,x / SNR (σ_PSF from ``x2``/``y2``
    or ``a``/``b``; SNR = flux / fluxerr); the solver rescales the weights by its variance
    components, so only their ratios matter.
    """
    from zenith_astrometry.extraction import FLAGS

    t = Table(table, copy=False)
    for col in ("x", "y"):
        if col not in t.colnames:
            raise InputError(f"the source table has no column {col!r}")
    n = len(t)
    off = -1.0 if one_based else 0.0

    def col(name, default=np.nan):
        if name in t.colnames:
            return np.asarray(t[name], dtype=float)
        return np.full(n, default, dtype=float)

    x = col("x") + off
    y = col("y") + off
    flux = col("flux")
    if "snr" in t.colnames:
        snr = col("snr")
    else:
        with np.errstate(divide="ignore", invalid="ignore"):
            snr = flux / col("fluxerr")
    if "sigma_x" in t.colnames and "sigma_y" in t.colnames:
        sx, sy = col("sigma_x"), col("sigma_y")
    else:
        if "x2" in t.colnames and "y2" in t.colnames:
            px, py = np.sqrt(np.abs(col("x2"))), np.sqrt(np.abs(col("y2")))
        else:
            a, b = col("a", 1.0), col("b", 1.0)
            px = py = np.sqrt(np.abs(a * b))
        with np.errstate(divide="ignore", invalid="ignore"):
            sx = np.sqrt(2.0) * px / snr
            sy = np.sqrt(2.0) * py / snr
        bad = ~(np.isfinite(sx) & (sx > 0))
        sx[bad] = np.nan
        bad = ~(np.isfinite(sy) & (sy > 0))
        sy[bad] = np.nan
        # a floor: no centroid is better than 0.01 px
        sx = np.where(np.isfinite(sx), np.maximum(sx, 0.01), sx)
        sy = np.where(np.isfinite(sy), np.maximum(sy, 0.01), sy)
    flags = np.zeros(n, dtype=np.int32)
    raw = None
    for name in ("flags", "flag", "FLAGS"):
        if name in t.colnames:
            raw = np.asarray(t[name]).astype(np.int64)
            break
    if raw is not None:
        fmap = _BANZAI_FLAGS if flags_map is None else flags_map
        for bit, ours in fmap.items():
            flags |= np.where(raw & int(bit), FLAGS[ours], 0).astype(np.int32)
    out = Table({"x": x, "y": y, "sigma_x": sx, "sigma_y": sy, "flux": flux, "snr": snr,
                 "fwhm": col("fwhm"), "flags": flags, "source_index": np.arange(n)})
    out.meta["sigma_known"] = "sigma_x" in t.colnames
    out.meta["origin"] = "table (1-based)" if one_based else "table (0-based)"
    return out


def _sources(sources, one_based):
    """Source argument → detections table (or None to extract)."""
    if sources is None:
        return None
    if isinstance(sources, str | os.PathLike):
        from zenith_astrometry import interop

        return interop.read_sources(sources)
    if one_based is None:
        raise InputError("an in-memory source table needs one_based=True (FITS pixels) or "
                         "one_based=False (0-based pixels)")
    return detections_from_table(sources, one_based=one_based)


# --------------------------------------------------------------------------------------------
# results
# --------------------------------------------------------------------------------------------

@dataclass
class PreparedFrame:
    """A frame read and its stars extracted and identified (one worker's share of a cycle).

    Attributes
    ----------
    frame : the :class:`~zenith_astrometry.frames.FrameData` (``data`` dropped to an empty
        array when ``keep_data=False``).
    detections : the detections table (0-based px).
    identified : the identified stars (detections matched to catalogue stars, with
        ``catalog_id`` and catalogue ICRS ``ra``/``dec``, deg), or None when not yet done.
    report : counts and notes (``n_detected``, ``n_matched``, ``source``, …).
    """

    frame: object
    detections: Table
    identified: Table | None = None
    report: dict = field(default_factory=dict)
    instrument: dict = field(default_factory=dict)
    shape: tuple = (0, 0)

    @property
    def name(self) -> str:
        return str(self.frame.path)


@dataclass
class FrameResult:
    """The outcome of one frame (alone, or as part of a cycle).

    Attributes
    ----------
    name : the frame's name (path).
    stars : the identified stars used in the fit: detections columns plus ``catalog_id``,
        ``ra``, ``dec`` (catalogue, ICRS deg), ``lon``, ``lat`` (apparent Earth-fixed deg),
        ``dx``, ``dy`` (residual, px), ``rejected``.
    model : the fitted :class:`~zenith_astrometry.camera.CameraModel`.
    frame_state : the frame's :class:`~zenith_astrometry.camera.FrameState`.
    wcs : the exact model as an APE 14 WCS (:class:`~zenith_astrometry.wcs.CameraWCS`, ICRS).
    sip : the TAN-SIP approximation (:class:`~zenith_astrometry.wcs.SipApproximation`).
    header : WCS (TAN-SIP) + ``ZA_`` keywords to merge into the frame's header.
    report : JSON-ready dict (counts, rms, fix of this frame, notes).
    """

    name: str
    stars: Table
    model: object
    frame_state: object
    wcs: object
    sip: object
    header: fits.Header
    report: dict
    prepared: PreparedFrame | None = None

    def pixel_to_world(self, x, y):
        """ICRS (ra, dec) in degrees of 0-based pixels (x = column), by the exact model."""
        ra, dec = self.wcs.pixel_to_world_values(np.asarray(x, float), np.asarray(y, float))
        return np.asarray(ra), np.asarray(dec)


@dataclass
class CycleResult:
    """The outcome of a cycle: the solution and one :class:`FrameResult` per frame."""

    solution: object
    frames: list
    report: dict
    tan: object = None
    provenance: dict = field(default_factory=dict)

    def summary(self) -> dict:
        """A flat per-cycle summary: fix, σ, ξ, η, star counts, rms (campaign tables)."""
        st = self.solution.station()
        dov = self.solution.dov() or {}
        return {
            "n_frames": len(self.frames),
            "time_utc": self.report.get("time_utc"),
            "lat_deg": st["lat_deg"], "lon_deg": st["lon_deg"],
            "sigma_lat_arcsec": st["sigma_lat_arcsec"],
            "sigma_lon_arcsec": st["sigma_lon_arcsec"],
            "xi_arcsec": dov.get("xi_arcsec"), "eta_arcsec": dov.get("eta_arcsec"),
            "sigma_xi_arcsec": dov.get("sigma_xi_arcsec"),
            "sigma_eta_arcsec": dov.get("sigma_eta_arcsec"),
            "n_stars": int(self.solution.n_stars),
            "n_rejected": len(self.solution.rejected),
            "rms_px": float(self.solution.rms_px),
        }


# --------------------------------------------------------------------------------------------
# the chain
# --------------------------------------------------------------------------------------------

def prepare_frame(frame, *, header=None, sources=None, one_based=None, instrument=None,
                  name=None, radec=None, scale_arcsec=None, extract_options=None,
                  identify_options=None, keep_data=True, **overrides) -> PreparedFrame:
    """Read a frame, extract (or take) its stars and identify them.

    Parameters
    ----------
    frame, header, instrument, name, **overrides : see :func:`as_frame`.
    sources : a source file (SExtractor, astrometry.net) or an in-memory table; None
        extracts with :func:`zenith_astrometry.extraction.extract`.
    one_based : for an in-memory ``sources`` table: True for FITS (1-based) pixels.
    radec : (ra, dec) ICRS deg, an approximate field centre for identification.
    scale_arcsec : approximate plate scale (arcsec/px, ±3 %).
    extract_options, identify_options : keyword arguments of ``extraction.extract`` and
        ``identify.identify``.
    keep_data : keep the pixel array in the result (False for campaigns: less to move
        between workers; annotation re-reads the file).

    Raises
    ------
    InputError : the frame or the sources cannot be read.
    SolveError : no star could be identified.
    """
    from zenith_astrometry import extraction
    from zenith_astrometry.frames import load_instrument

    cfg = load_instrument(instrument)
    fd = as_frame(frame, header, instrument=cfg, name=name, **overrides)
    det = _sources(sources, one_based)
    report = {"file": str(fd.path), "notes": list(getattr(fd, "notes", []))}
    if det is None:
        det = extraction.extract(fd, **{**cfg.get("extraction", {}), **(extract_options or {})})
        report["source"] = "extraction"
    else:
        report["source"] = str(det.meta.get("origin", "source file"))
    if "source_index" not in det.colnames:
        det["source_index"] = np.arange(len(det))  # row in the detections table
    report["n_detected"] = len(det)
    if len(det) == 0:
        raise SolveError(f"{fd.path}: no star detected")
    identified = _identify(fd, det, radec=radec, scale_arcsec=scale_arcsec,
                           camera_constants=cfg.get("camera", {}),
                           **{**cfg.get("identify", {}), **(identify_options or {})})
    report["n_matched"] = len(identified)
    for k in ("n_unmatched", "n_ambiguous", "identify_rms_px", "identify_start"):
        report[k] = identified.meta.get(k)
    shape = tuple(int(v) for v in fd.shape)
    if not keep_data:
        fd.data = np.empty((0, 0))
        fd.saturated = None
    return PreparedFrame(frame=fd, detections=det, identified=identified, report=report,
                         instrument=cfg, shape=shape)


def _nominal_camera(fd, constants=None):
    """The nominal camera of a frame (header focal length, pixel size, sensor; station at
    the geodetic zenith; θ₀, parity, sense … from the instrument file's ``[camera]``), or
    None when the header lacks the optics."""
    from zenith_astrometry.camera import CameraModel

    if fd.site is None or not fd.focal_mm or not fd.pixel_um:
        return None
    h, w = fd.shape
    return CameraModel(lon_deg=float(fd.site.lon.deg), lat_deg=float(fd.site.lat.deg),
                       focal_mm=float(fd.focal_mm),
                       pixel_um=0.5 * (float(fd.pixel_um[0]) + float(fd.pixel_um[1])),
                       width=int(w), height=int(h), **dict(constants or {}))


def _identify(fd, det, *, radec=None, scale_arcsec=None, camera_constants=None,
              **options) -> Table:
    """Identification through :func:`zenith_astrometry.identify.identify_frame` (issue 4).

    Starts from ``radec`` + ``scale_arcsec`` when given (e.g. a BANZAI header's RA/Dec and
    ``PIXSCALE``), else from the frame's site, time and nominal optics. Returns the matched
    detections with ``catalog_id``, ``ra_deg``, ``dec_deg`` and ``mag``; ``meta`` holds the
    identification counts.
    """
    from zenith_astrometry import identify

    kwargs = dict(options)
    if radec is not None:
        kwargs.update(radec=radec, scale_arcsec=scale_arcsec)
    else:
        cam = _nominal_camera(fd, camera_constants)
        if cam is None or fd.time is None:
            raise InputError(f"{fd.path}: identification needs --radec and --scale, or the "
                             "site, time, focal length and pixel size in the header")
        kwargs.update(site=fd.site, time=fd.time, camera=cam,
                      rotation_deg=float(fd.rotation_deg))
    if fd.time is not None:
        kwargs.setdefault("time", fd.time)  # catalogue positions carried to the epoch
    det_id = det
    if "sigma_x" in det.colnames and "sigma_y" in det.colnames:
        sx = np.asarray(det["sigma_x"], float)
        sy = np.asarray(det["sigma_y"], float)
        ok = np.isfinite(sx) & np.isfinite(sy) & (sx > 0) & (sy > 0)
        if not ok.all():
            # source lists without uncertainties (astrometry.net .axy): no weights at all
            # where none are known, the median where some are missing
            det_id = det.copy()
            if ok.any():
                det_id["sigma_x"] = np.where(ok, sx, np.median(sx[ok]))
                det_id["sigma_y"] = np.where(ok, sy, np.median(sy[ok]))
            else:
                det_id.remove_columns(["sigma_x", "sigma_y"])
    ident = identify.identify_frame(det_id, fd.shape, **kwargs)
    matched = np.array([c is not None for c in ident.stars["catalog_id"]], dtype=bool)
    stars = ident.stars[matched]
    if len(stars) == 0:
        raise SolveError(f"{fd.path}: no star could be identified")
    stars.meta.update({"n_detected": ident.n_detected, "n_matched": ident.n_matched,
                       "n_unmatched": ident.n_unmatched, "n_ambiguous": ident.n_ambiguous,
                       "identify_rms_px": ident.rms_px, "identify_start": ident.start,
                       "identify_notes": list(ident.notes)})
    return stars


def _catalog_rows(ident: Table, fd):
    """The catalogue rows (full space motion) of the identified stars, joined by id."""
    from zenith_astrometry import catalog

    ra = np.asarray(ident["ra_deg"], float)
    dec = np.asarray(ident["dec_deg"], float)
    v = np.stack([np.cos(np.radians(dec)) * np.cos(np.radians(ra)),
                  np.cos(np.radians(dec)) * np.sin(np.radians(ra)),
                  np.sin(np.radians(dec))], axis=-1)
    c = v.mean(axis=0)
    c /= np.linalg.norm(c)
    ra0 = float(np.degrees(np.arctan2(c[1], c[0])) % 360.0)
    dec0 = float(np.degrees(np.arcsin(c[2])))
    sep = np.degrees(np.arccos(np.clip(v @ c, -1.0, 1.0)))
    cat = catalog.cone(ra0, dec0, float(sep.max()) + 0.1)
    index = {str(i): k for k, i in enumerate(cat["id"])}
    ids = [str(i) for i in ident["catalog_id"]]
    missing = [i for i in ids if i not in index]
    if missing:
        raise SolveError(f"{fd.path}: {len(missing)} identified star(s) not found again in "
                         "the catalogue (was another store used for identification?)")
    rows = cat[[index[i] for i in ids]]
    return rows


def solve_frame(frame, *, header=None, sources=None, one_based=None, instrument=None,
                name=None, radec=None, scale_arcsec=None, sip_order=3, solver_options=None,
                compare_tan=False, **kwargs) -> FrameResult:
    """Solve one frame on its own (the pivot is held at the sensor centre: one frame cannot
    locate it, and the report says so).

    Parameters are those of :func:`prepare_frame` (a :class:`PreparedFrame` is accepted as
    ``frame``), plus ``sip_order`` (the TAN-SIP order of the written WCS) and
    ``solver_options`` (keyword arguments of :func:`zenith_astrometry.solver.fit_cycle`);
    ``compare_tan`` also runs the TAN comparison fits (off by default for one frame: its
    station fix needs opposite turntable positions).

    Returns
    -------
    FrameResult
    """
    cyc = solve_cycle([frame], header=header, sources=None if sources is None else [sources],
                      one_based=one_based, instrument=instrument, name=name, radec=radec,
                      scale_arcsec=scale_arcsec, sip_order=sip_order,
                      solver_options=solver_options, compare_tan=compare_tan, **kwargs)
    fr = cyc.frames[0]
    fr.report["cycle"] = cyc.report
    return fr


def solve_cycle(frames, *, header=None, sources=None, one_based=None, instrument=None,
                name=None, radec=None, scale_arcsec=None, sip_order=3, solver_options=None,
                compare_tan=True, **kwargs) -> CycleResult:
    """Solve a whole turntable cycle (or one frame) with one shared camera model.

    Parameters
    ----------
    frames : list of frames (anything :func:`as_frame` takes) or :class:`PreparedFrame`.
    sources : None, or one source file / table per frame.
    compare_tan : run the standard TAN / TAN-SIP comparison fits and the TAN-based fix
        (:func:`zenith_astrometry.tanfit.tan_comparison`; written as ``ZA_TAN``).
    header, one_based, instrument, name, radec, scale_arcsec, sip_order, solver_options
        As in :func:`solve_frame` (and the further keyword arguments).

    Returns
    -------
    CycleResult
    """
    frames = list(frames)
    if not frames:
        raise InputError("a cycle needs at least one frame")
    if sources is not None and len(sources) != len(frames):
        raise InputError(f"{len(sources)} source tables for {len(frames)} frames")
    prepared = []
    for i, f in enumerate(frames):
        if isinstance(f, PreparedFrame):
            prepared.append(f)
        else:
            prepared.append(prepare_frame(
                f, header=header if len(frames) == 1 else None,
                sources=None if sources is None else sources[i], one_based=one_based,
                instrument=instrument, name=name if len(frames) == 1 else None,
                radec=radec, scale_arcsec=scale_arcsec, **kwargs))
    from zenith_astrometry import solver
    from zenith_astrometry.tanfit import tan_comparison

    stars, frame_info, model0, geodetic = _star_table(prepared)
    opts = dict(solver_options or {})
    # the instrument file's [budget] (systematic terms, priors: docs/solver.md)
    opts.setdefault("budget", prepared[0].instrument.get("budget"))
    sol = solver.fit_cycle(stars, model0, geodetic=geodetic, frame_info=frame_info, **opts)
    rejected = np.asarray(sol.residuals["rejected"], bool)
    tan = None
    if compare_tan and geodetic is not None:
        try:
            tan = tan_comparison(stars, geodetic, exclude=rejected, width=model0.width,
                                 height=model0.height)
        except SolveError as exc:  # too few stars for the comparison fits: the fix stands
            log.warning("TAN comparison not available: %s", exc)
    return _results(sol, prepared, stars, sip_order, tan)


def _frame_key(i, fd):
    return f"{i}:{os.path.basename(str(fd.path))}"


def _refraction(fd):
    """Normal refraction from the frame's meteorology (``PRESSURE`` = 0: off; unknown values:
    the standard atmosphere of :data:`zenith_astrometry.apparent.REFRACTION_DEFAULTS`)."""
    from zenith_astrometry.apparent import REFRACTION_DEFAULTS

    if not fd.refraction_on:
        return None
    r = dict(REFRACTION_DEFAULTS)
    if fd.pressure_hpa is not None:
        r["pressure"] = float(fd.pressure_hpa)
    if fd.temperature_c is not None:
        r["temperature"] = float(fd.temperature_c)
    if fd.humidity is not None:
        r["humidity"] = float(fd.humidity)
    return r


def _star_table(prepared):
    """Stack the identified stars of all frames with their apparent places.

    Returns the solver's star table (``x``, ``y``, ``sigma``, ``lon``, ``lat``, ``frame``,
    ``rotation``, ``tilt_x``, ``tilt_y``, ``id``), the per-frame info, the nominal camera and
    the geodetic (lon, lat) of the station.
    """
    from zenith_astrometry import apparent
    from zenith_astrometry.camera import CameraModel, unit_vector, vector_to_lonlat

    rows = []
    frame_info = {}
    fd0 = prepared[0].frame
    for i, p in enumerate(prepared):
        fd = p.frame
        if fd.site is None or fd.time is None:
            raise InputError(f"{fd.path}: the fit needs the site and the mid-exposure time "
                             "(OBSGEO-B/L/H or SITELAT/SITELONG, DATE-OBS/DATE-AVG)")
        ident = p.identified
        cat = _catalog_rows(ident, fd)
        p.report["catalog_release"] = cat.meta.get("release")
        app = apparent.apparent_places(cat, fd.site, fd.time, refraction=_refraction(fd))
        key = _frame_key(i, fd)
        nan = np.full(len(ident), np.nan)
        sx = np.asarray(ident["sigma_x"], dtype=float) if "sigma_x" in ident.colnames else nan
        sy = np.asarray(ident["sigma_y"], dtype=float) if "sigma_y" in ident.colnames else nan
        sig = np.sqrt(0.5 * (sx**2 + sy**2))
        bad = ~(np.isfinite(sig) & (sig > 0))
        if bad.all():
            # a source list without centroid uncertainties (e.g. astrometry.net .axy): equal
            # weights; the solver's variance components then set their scale
            sig = np.ones(len(sig))
            p.report.setdefault("notes", []).append(
                "no centroid uncertainties in the source list: equal weights")
        elif bad.any():
            sig[bad] = np.nanmedian(sig[~bad])
        t = Table({
            "x": np.asarray(ident["x"], dtype=float), "y": np.asarray(ident["y"], dtype=float),
            "sigma": sig, "lon": np.asarray(app["lon"]), "lat": np.asarray(app["lat"]),
            "id": cat["id"], "frame": [key] * len(ident),
            "rotation": np.full(len(ident), float(fd.rotation_deg)),
            "tilt_x": np.full(len(ident), float(fd.tilt_x_arcsec or 0.0)),
            "tilt_y": np.full(len(ident), float(fd.tilt_y_arcsec or 0.0)),
        })
        rows.append(t)
        frame_info[key] = {"time_utc": fd.time.utc.isot, "file": str(fd.path)}
        p.report["apparent"] = {k: app.meta[k] for k in ("frame", "time_utc", "warnings")}
        p.report["iers"] = app.meta.get("iers")
    from astropy.table import vstack

    stars = vstack(rows, metadata_conflicts="silent")
    h, w = prepared[0].shape
    glon = float(fd0.site.lon.deg)
    glat = float(fd0.site.lat.deg)
    geodetic = (glon, glat)
    # A zenith camera images the plumb line near its pivot; a telescope of a general
    # pipeline (BANZAI) points anywhere. Off the zenith the model's "station" is the
    # pointing direction (the image of the pivot): start it at the stars' mean direction,
    # and there is no deflection of the vertical to report.
    v = unit_vector(np.asarray(stars["lon"], float), np.asarray(stars["lat"], float))
    lon0, lat0 = vector_to_lonlat(v.mean(axis=0))
    zen = unit_vector(glon, glat)
    off_deg = float(np.degrees(np.arccos(np.clip(np.mean(v, axis=0) @ zen
                                                 / np.linalg.norm(np.mean(v, axis=0)),
                                                 -1.0, 1.0))))
    spread = float(np.degrees(np.max(np.arccos(np.clip(v @ (v.mean(axis=0) / np.linalg.norm(
        v.mean(axis=0))), -1.0, 1.0)))))
    if off_deg > max(0.5 * spread, 0.05):  # the zenith is not inside the field
        for p in prepared:
            p.report.setdefault("notes", []).append(
                f"not a zenith frame (the field is {off_deg:.2f} deg from the geodetic "
                "zenith): the fitted station is the pointing direction; no deflection of "
                "the vertical")
        glon, glat = float(lon0), float(lat0)
        geodetic = None
    kwargs = {"lon_deg": glon, "lat_deg": glat, "width": int(w), "height": int(h)}
    if fd0.focal_mm:
        kwargs["focal_mm"] = float(fd0.focal_mm)
    if fd0.pixel_um:
        kwargs["pixel_um"] = 0.5 * (float(fd0.pixel_um[0]) + float(fd0.pixel_um[1]))
    kwargs.update(prepared[0].instrument.get("camera", {}))
    model0 = CameraModel(**kwargs)
    return stars, frame_info, model0, geodetic


def _provenance(prepared) -> dict:
    p = prepared[0].report
    iers = p.get("iers") or {}
    return {"catalog_release": p.get("catalog_release"),
            "iers_table_version": iers.get("package") or iers.get("table"),
            "apparent_frame": (p.get("apparent") or {}).get("frame")}


def frame_keywords(solution, i, sip, *, tan=None, provenance=None) -> fits.Header:
    """The TAN-SIP WCS and the ``ZA_`` keywords (docs/fits-output.md) of frame ``i``.

    The keyword set is the core annotation's (:mod:`zenith_astrometry.annotate`), so that a
    pipeline that writes its own files (BANZAI) carries the same keywords as
    ``zenith-astrometry annotate``.
    """
    from zenith_astrometry import annotate

    hdr = sip.header.copy()
    with warnings.catch_warnings():
        # long provenance strings get their comments truncated, as in annotate's files
        warnings.simplefilter("ignore", fits.verify.VerifyWarning)
        annotate.primary_keywords(hdr, solution, i, provenance,
                                   tan.fix if tan is not None else None)
        hdr = fits.Header.fromstring(hdr.tostring())  # truncate once, not at every write
    hdr["ZA_WCS"] = ("TAN-SIP", "primary WCS: approximation of the camera model")
    hdr["ZA_SIPOR"] = (int(sip.order), "SIP order of the primary WCS")
    return hdr


def _results(sol, prepared, stars, sip_order, tan=None):
    """Per-frame results (model WCS, TAN-SIP, ZA_ keywords) of a cycle solution."""
    from zenith_astrometry.camera import FrameState
    from zenith_astrometry.wcs import CameraWCS, tan_sip_header

    results = []
    res = sol.residuals
    for i, (p, fs_sol) in enumerate(zip(prepared, sol.frames)):
        fd = p.frame
        fs = FrameState(rotation_deg=float(fd.rotation_deg),
                        dbeta_arcsec=float(fs_sol.dbeta_arcsec),
                        tilt_x_arcsec=float(fd.tilt_x_arcsec or 0.0),
                        tilt_y_arcsec=float(fd.tilt_y_arcsec or 0.0))
        sip = tan_sip_header(sol.model, fs, order=sip_order, site=fd.site, time=fd.time)
        cw = CameraWCS(sol.model, fs, site=fd.site, time=fd.time)
        key = _frame_key(i, fd)
        m = np.array([str(f) == key for f in res["frame"]])
        fstars = res[m]
        ident = p.identified
        for c in ("catalog_id", "ra_deg", "dec_deg", "flux", "sigma_x", "sigma_y",
                  "source_index"):
            if c in ident.colnames and c not in fstars.colnames:
                fstars[c] = ident[c]
        header = frame_keywords(sol, i, sip, tan=tan, provenance=_provenance(prepared))
        report = dict(p.report)
        report.update({"file": str(fd.path), "n_stars": int(fs_sol.n_stars),
                       "n_rejected": int(fs_sol.n_rejected), "rms_px": float(fs_sol.rms_px),
                       "sip_max_error_px": float(sip.max_error_px),
                       "lat_deg": fs_sol.lat_deg, "lon_deg": fs_sol.lon_deg,
                       "sigma_lat_arcsec": fs_sol.sigma_lat_arcsec,
                       "sigma_lon_arcsec": fs_sol.sigma_lon_arcsec,
                       "time_utc": fd.time.utc.isot})
        results.append(FrameResult(name=str(fd.path), stars=fstars, model=sol.model,
                                   frame_state=fs, wcs=cw, sip=sip, header=header,
                                   report=report, prepared=p))
    times = [p.frame.time for p in prepared]
    mean_t = times[0] + TimeDelta(float(np.mean([(t - times[0]).sec for t in times])),
                                  format="sec")
    report = {"n_frames": len(prepared), "time_utc": mean_t.utc.isot,
              "notes": list(sol.notes), "station": sol.station(), "dov": sol.dov()}
    return CycleResult(solution=sol, frames=results, report=report, tan=tan,
                       provenance=_provenance(prepared))


def write_cycle(result: CycleResult, out_dir: str, *, skipped=None, tpv_order=3,
                fix_json=True, sidecars=True) -> list[dict]:
    """Write the annotated frames, their sidecars and ``fix.json`` of a cycle.

    For every frame ``<stem>.fits`` (:func:`zenith_astrometry.annotate.annotate_frame`: a
    copy of the input with the TAN-SIP WCS, the ``ZA_`` keywords, ``ZA_STARS`` and ``ZA_TAN``;
    the input is never modified), ``<stem>.head`` (SCAMP-style TPV) and ``<stem>.wcs``
    (astrometry.net-style TAN-SIP), plus the cycle's ``fix.json``
    (:func:`zenith_astrometry.annotate.write_fix_json`). All files are written atomically.

    Returns
    -------
    list of dict, one per frame: ``file``, ``out``, ``head``, ``wcs``, their approximation
    errors and the frame report.
    """
    from zenith_astrometry import annotate
    from zenith_astrometry import sidecars as sc

    os.makedirs(out_dir, exist_ok=True)
    out, outputs = [], {}
    sol = result.solution
    for i, fr in enumerate(result.frames):
        src = fr.name
        stem = os.path.basename(src)
        for ext in (".fits.fz", ".fits.gz", ".fits", ".fit", ".fts", ".png", ".tiff", ".tif"):
            if stem.lower().endswith(ext):
                stem = stem[: -len(ext)]
                break
        target = os.path.join(out_dir, stem + ".fits")
        if os.path.exists(src) and os.path.abspath(target) == os.path.abspath(src):
            raise InputError(f"the output {target} would overwrite the input frame")
        fd = fr.prepared.frame
        data = header = None
        is_fits = os.path.exists(src) and src.lower().endswith(
            (".fits", ".fit", ".fts", ".fits.gz", ".fits.fz", ".fz"))
        if not is_fits:
            if fd.data.size == 0:
                raise InputError(f"{src}: the pixel data were dropped; cannot annotate")
            data, header = fd.data, fd.header
        key = sol.frames[i].key
        ann = annotate.annotate_frame(None if not is_fits else src, target, sol, key,
                                      tan=result.tan, site=fd.site, time=fd.time,
                                      sip_order=int(fr.sip.order),
                                      provenance=result.provenance, data=data, header=header)
        outputs[key] = target
        rec = {"file": src, "out": target, "sip_max_error_px": ann["sip_max_error_px"]}
        if sidecars:
            h, w = fr.model.height, fr.model.width
            tpv = sc.tpv_header(fr.model, fr.frame_state, order=tpv_order, site=fd.site,
                                time=fd.time)
            head = os.path.join(out_dir, stem + ".head")
            sc.write_scamp_head(head, tpv, image_shape=(h, w))
            wcsf = os.path.join(out_dir, stem + ".wcs")
            sc.write_anet_wcs(wcsf, fr.sip.header, fr.sip.max_error_px, image_shape=(h, w))
            rec.update(head=head, wcs=wcsf, tpv_max_error_px=tpv.max_error_px,
                       tpv_rms_error_px=tpv.rms_error_px)
        rec.update({k: v for k, v in fr.report.items()
                    if k in ("source", "n_detected", "n_matched", "n_stars", "n_rejected",
                             "rms_px", "lat_deg", "lon_deg", "sigma_lat_arcsec",
                             "sigma_lon_arcsec", "time_utc")})
        out.append(rec)
    if fix_json:
        annotate.write_fix_json(os.path.join(out_dir, "fix.json"), sol, tan=result.tan,
                                skipped=list(skipped or []), provenance=result.provenance,
                                outputs=outputs)
    return out
