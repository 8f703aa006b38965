"""The one reduction chain: a frame, a cycle, their outputs.

Every door — ``zenith-astrometry reduce``, ``annotate``, ``campaign`` tasks, ``watch``, the
stage API (:mod:`zenith_astrometry.stage`), the BANZAI stage and the demo — builds a
:class:`ChainOptions` and calls the functions here; none re-implements a step. The path of
one frame, each module entered once and in the order of the science::

    frames (read / frame_from_image) → extraction (or interop: given sources)
    → identify (against catalog) → apparent (places at mid-exposure, refraction policy)
    → solver (cycle fit) → tanfit (TAN comparison) → wcs / sidecars / annotate (outputs)

:func:`reduce_frame` does the per-frame work (a :class:`FrameStars`), :func:`reduce_frames`
runs it over many frames (in parallel processes by default), :func:`solve_cycle` fits the
cycle (a :class:`CycleResult`, with one :class:`FrameResult` per frame whose WCSs undo the
refraction and aberration exactly), :func:`write_cycle` writes the annotated frames, the
``.head``/``.wcs`` sidecars, ``fix.json`` and the plots, and :func:`reduce_cycle` does all
of it.

One policy each, here and nowhere else:

* **refraction** (:func:`refraction_for`): the header's ``PRESSURE``/``AMBTEMP``/``RELHUM``,
  else the instrument file's ``[defaults]``, else a standard atmosphere for the station's
  height; ``PRESSURE = 0`` (or ``refraction="off"``) switches it off. The source is
  reported per frame (``refraction_source``) and written (``ZA_REFP``, ``ZA_REFS``).
* **flagged stars** (:data:`EXCLUDE_FLAGS`): identified stars with these detection flags are
  left out of the fit and counted (``n_excluded``).
* **frame keys and output names**: a frame's key is its file name (:func:`frame_key`); its
  outputs are ``<stem>.fits``, ``<stem>.head``, ``<stem>.wcs`` (:func:`output_stem`).
* **errors**: a frame that cannot be read, identified or fitted is skipped and named (with
  its reason) and the cycle goes on; :class:`~zenith_astrometry.exceptions.SolveError` when
  no frame remains.

Pixel coordinates are 0-based, x the column; angles in degrees unless a name says
``_arcsec``.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import sys
import tomllib
from dataclasses import dataclass, field, fields, replace
from functools import cached_property

import numpy as np

from zenith_astrometry.exceptions import InputError, SolveError, ZenithError

log = logging.getLogger(__name__)

__all__ = [
    "EXCLUDE_FLAGS",
    "ChainOptions",
    "CycleResult",
    "FrameResult",
    "FrameStars",
    "annotate_frames",
    "frame_key",
    "load_frame",
    "output_stem",
    "reduce_cycle",
    "reduce_frame",
    "reduce_frames",
    "refraction_for",
    "skip_record",
    "solve_cycle",
    "write_cycle",
]

#: detection flags (extraction.FLAGS) whose identified stars are left out of the fit: their
#: centroids are biased (clipped profile, cut window, failed windowed centroid) or belong
#: to two stars (blended / unresolved doubles)
EXCLUDE_FLAGS = ("saturated", "edge", "centroid", "blended")
#: the fewest identified stars a frame needs to enter a cycle
MIN_STARS = 6
#: keys of the ``[solver]`` table of the instrument file (passed to ``solver.fit_cycle``)
SOLVER_KEYS = {"mode", "clip", "robust", "frame_sigma_arcsec", "fit_distortion", "fit_axis",
               "dbeta_constraint", "parity", "sense", "fix_pivot", "floor", "frame_components"}
#: keys of the ``[reduce]`` table of the instrument file (fields of :class:`ChainOptions`)
REDUCE_KEYS = {"method", "mag_limit", "store", "refraction", "apparent_frame", "tan",
               "sip_order", "tpv_order", "exclude_flags", "plots", "sidecars", "workers",
               "floor", "screen", "star_tables", "priors", "prior_scale"}
FITS_SUFFIXES = (".fits.fz", ".fits.gz", ".fit.gz", ".fits", ".fit", ".fts", ".fz", ".new")
RASTER_SUFFIXES = (".png", ".tiff", ".tif", ".jpg", ".jpeg")


# ============================================================================================
# options
# ============================================================================================

@dataclass
class ChainOptions:
    """How the chain reduces frames; every door builds one (docs/architecture.md).

    Attributes
    ----------
    instrument : the instrument file's content
        (:func:`zenith_astrometry.frames.load_instrument`: ``[keywords]``, ``[defaults]``,
        ``[tiltmeter]``, ``[image]``, ``[camera]``, ``[extraction]``, ``[identify]``).
    solver : keyword arguments of :func:`zenith_astrometry.solver.fit_cycle`.
    method : extraction engine (``"sep"`` or ``"photutils"``).
    extract, identify : keyword arguments of ``extraction.extract`` and
        ``identify.identify_frame`` (over the instrument file's tables).
    radec, scale_arcsec : identification start from a field centre (ICRS deg) and a plate
        scale (arcsec/px); default: the frame's site, time and nominal optics, else a
        celestial WCS in its header.
    mag_limit, store, catalog : the catalogue (a cone of the store, or a given Table).
    refraction : ``"auto"`` (the policy of :func:`refraction_for`), ``"off"``, or a dict
        of :func:`zenith_astrometry.apparent.apparent_places` refraction keys.
    apparent_frame : ``"itrs"`` (topocentric ITRS, default) or ``"gast"``.
    exclude_flags : detection flags whose stars are left out of the fit.
    floor : the solver's centroid error floor (``"estimate"``: REML; a number in px).
    screen : fit every frame on its own first and skip those that cannot be fitted.
    tan : run the TAN / TAN-SIP comparison fits and the TAN-based fix.
    sip_order, tpv_order : orders of the written TAN-SIP WCS and the TPV ``.head`` sidecar.
    sidecars, plots, fix_json : which outputs :func:`write_cycle` writes.
    workers : processes for the per-frame work (None: one per core; 1: serial).
    progress : progress bars on stderr.
    overwrite : replace an earlier run's results in the output folder (as a whole, at the
        end); without it such a folder is refused before any computation.
    inputs : :class:`zenith_astrometry.ancillary.FrameInputs` — the station register, a GNSS
        event log, a tiltmeter series (docs/deliverables.md) — applied to every frame right
        after it is read (the register's coordinates win over the header's).
    eop : a user's IERS Earth-orientation file (finals2000A or EOP C04; ``--eop FILE``,
        offline): UT1−UTC and polar motion of every apparent place, WCS and provenance
        (:class:`zenith_astrometry.apparent.use_eop_file`); None: astropy's bundled table.
    star_tables : write each frame's star table (``stars/<stem>.ecsv``,
        :mod:`zenith_astrometry.starcache`) with a cycle's outputs, for ``resolve``.
    annotated : write the annotated copies of the frames (``<stem>.fits``).
    priors, prior_scale : the instrument's calibration from earlier cycles as priors of the
        cycle fit (docs/solver.md, Priors): a prior file (an earlier fix.json or a TOML
        prior file; in the instrument file's ``[reduce]`` table relative to that file), a
        fix dict, or :func:`zenith_astrometry.priors.load_priors`' result; read once here
        (:func:`zenith_astrometry.priors.chain_priors`), ``prior_scale`` multiplying every
        σ. fix.json's ``priors`` block says how far each parameter moved.
    """

    instrument: dict = field(default_factory=dict)
    solver: dict = field(default_factory=dict)
    method: str = "sep"
    extract: dict = field(default_factory=dict)
    identify: dict = field(default_factory=dict)
    radec: tuple | None = None
    scale_arcsec: float | None = None
    mag_limit: float | None = None
    store: str | None = None
    catalog: object = None
    refraction: object = "auto"
    apparent_frame: str = "itrs"
    exclude_flags: tuple = EXCLUDE_FLAGS
    floor: object = "estimate"
    screen: bool = True
    tan: bool = True
    sip_order: int = 3
    tpv_order: int = 3
    sidecars: bool = True
    plots: bool = True
    fix_json: bool = True
    workers: int | None = None
    progress: bool = False
    overwrite: bool = False
    config_path: str | None = None
    inputs: object = None
    eop: str | None = None
    star_tables: bool = True
    annotated: bool = True
    priors: object = None
    prior_scale: float | None = None

    def __post_init__(self):
        from zenith_astrometry.frames import load_instrument
        from zenith_astrometry.priors import chain_priors

        self.instrument = load_instrument(self.instrument or None)
        self.priors = chain_priors(self.priors, scale=self.prior_scale)
        if self.eop is not None:
            from zenith_astrometry.apparent import load_eop_file

            self.eop = os.path.abspath(os.fspath(self.eop))
            load_eop_file(self.eop)       # checked (and read) before any frame
        self.exclude_flags = tuple(self.exclude_flags or ())
        if self.exclude_flags:
            from zenith_astrometry.extraction import FLAGS

            unknown = set(self.exclude_flags) - set(FLAGS)
            if unknown:
                raise InputError(f"unknown detection flag(s) {sorted(unknown)}; known: "
                                 f"{', '.join(FLAGS)}")
        if isinstance(self.refraction, str) and self.refraction not in ("auto", "off",
                                                                         "header"):
            raise InputError(f"refraction = {self.refraction!r}: use \"auto\", \"off\" or a "
                             "table of pressure/temperature/humidity")
        if self.radec is not None:
            if len(self.radec) != 2:
                raise InputError("radec needs (RA, Dec) in degrees")
            self.radec = (float(self.radec[0]), float(self.radec[1]))
        for name in ("sip_order", "tpv_order"):
            v = getattr(self, name)
            if not (isinstance(v, int | np.integer) and 1 <= int(v) <= 7):
                raise InputError(f"{name} must be an integer from 1 to 7, not {v!r}")
        if self.workers is not None and int(self.workers) < 1:
            raise InputError(f"workers must be 1 or more, not {self.workers!r}")

    @classmethod
    def from_config(cls, config=None, **overrides) -> ChainOptions:
        """Options from an instrument TOML file (path or dict) with its optional
        ``[solver]`` and ``[reduce]`` tables (docs/cli.md), then ``overrides``."""
        raw = _read_toml(config)
        solver = dict(raw.pop("solver", {}))
        red = dict(raw.pop("reduce", {}))
        for name, got, allowed in (("solver", solver, SOLVER_KEYS),
                                   ("reduce", red, REDUCE_KEYS)):
            bad = set(got) - allowed
            if bad:
                raise InputError(f"config file {config}: unknown key(s) {sorted(bad)} in "
                                 f"[{name}]")
        kw = {"instrument": raw, "solver": solver, **red}
        if config is not None and not isinstance(config, dict):
            kw["config_path"] = os.fspath(config)
            from zenith_astrometry.frames import resolve_calibration_paths

            # the [image] dark and bad-pixel mask are relative to the instrument file
            resolve_calibration_paths(raw, config)
            if isinstance(red.get("priors"), str) and not os.path.isabs(red["priors"]):
                # the instrument file's prior file is relative to the instrument file
                kw["priors"] = os.path.join(os.path.dirname(os.path.abspath(config)),
                                            red["priors"])
        given_solver = overrides.pop("solver", None)
        kw.update({k: v for k, v in overrides.items() if v is not None})
        if given_solver:
            kw["solver"] = {**solver, **given_solver}
        names = {f.name for f in fields(cls)}
        bad = set(kw) - names
        if bad:
            raise InputError(f"unknown chain option(s) {sorted(bad)}")
        return cls(**kw)

    def but(self, **changes) -> ChainOptions:
        """A copy with some fields changed."""
        return replace(self, **changes)


def _read_toml(config) -> dict:
    if config is None:
        return {}
    if isinstance(config, dict):
        return {k: (dict(v) if isinstance(v, dict) else v) for k, v in config.items()}
    try:
        with open(config, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise InputError(f"config file {config} does not exist") from None
    except IsADirectoryError:
        raise InputError(f"config file {config} is a folder") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"config file {config} is not valid TOML: {exc}") from None


def eop_context(options):
    """The context of a chain step: the options' IERS file (``eop``) in use inside it
    (:class:`zenith_astrometry.apparent.use_eop_file`; nothing changes without one)."""
    from zenith_astrometry.apparent import use_eop_file

    return use_eop_file(getattr(options, "eop", None))


def as_options(options) -> ChainOptions:
    """``None``, a :class:`ChainOptions`, a config path or dict → :class:`ChainOptions`."""
    if options is None:
        return ChainOptions()
    if isinstance(options, ChainOptions):
        return options
    return ChainOptions.from_config(options)


# ============================================================================================
# one frame
# ============================================================================================

def frame_key(path) -> str:
    """A frame's key in a cycle (and in fix.json, ``ZA_FRAME``): its file name."""
    return os.path.basename(str(path)) or str(path)


def output_stem(path) -> str:
    """The stem of a frame's outputs: the file name without its image suffix."""
    base = os.path.basename(str(path))
    low = base.lower()
    for ext in FITS_SUFFIXES + RASTER_SUFFIXES:
        if low.endswith(ext):
            return base[: -len(ext)]
    return base


def _is_fits_path(path) -> bool:
    return str(path).lower().endswith(FITS_SUFFIXES)


@dataclass
class FrameStars:
    """One frame through the per-frame part of the chain (extraction, identification,
    apparent places): the solver's star table and everything a report needs.

    Attributes
    ----------
    path : the frame's file (or the name of an in-memory frame).
    key : its key in the cycle (:func:`frame_key`).
    stars : the solver star table (``id``, ``frame``, ``rotation``, ``x``, ``y``, ``sigma``,
        ``lon``, ``lat`` apparent Earth-fixed, ``ra``/``dec`` ICRS at the instant,
        ``ra_cat``/``dec_cat`` catalogue, ``mag``, ``tilt_x``/``tilt_y``, ``source_index``).
    frame : the :class:`~zenith_astrometry.frames.FrameData` (pixels dropped for FITS files:
        annotation re-reads them).
    detections : all detections (0-based px) with ``source_index``.
    identified : the identified detections (``catalog_id``, ``ra_deg``, ``dec_deg``, ``mag``).
    refraction, refraction_source : the normal refraction of the apparent places and where
        its weather came from.
    """

    path: str
    key: str
    stars: object
    frame: object
    detections: object
    identified: object
    shape: tuple
    refraction: dict | None
    refraction_source: str
    n_detected: int = 0
    n_matched: int = 0
    n_excluded: int = 0
    catalog_meta: dict = field(default_factory=dict)
    apparent_meta: dict = field(default_factory=dict)
    identification: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)
    source: str = "extraction"
    instrument: dict = field(default_factory=dict)
    station: object = None     # the register's Station (zenith_astrometry.stations) or None
    excluded: dict = field(default_factory=dict)   # stars left out of the fit, by flag
    #: the catalogue rows of ``identified`` (same order): what a stored star table keeps
    catalog_rows: object = None
    #: the notes of reading and identification (before the star and refraction policies)
    frame_notes: list = field(default_factory=list)
    #: the screening fit of this frame alone, done with its per-frame work (in the worker
    #: process): ``{"model": nominal CameraModel, "skip": skip record or None}``; the cycle
    #: takes it where its own nominal model is the same (:func:`_screen`)
    screen: dict | None = None
    #: wall and CPU seconds of the frame's steps in the process that did them
    #: (:data:`FRAME_STEPS`: ``{step: {"wall_s", "cpu_s"}}``); not written into any output
    timings: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def name(self) -> str:
        return str(self.path)

    @property
    def n_used(self) -> int:
        return len(self.stars)

    @property
    def report(self) -> dict:
        """JSON-ready counts and notes of this frame."""
        fd = self.frame
        return {"file": self.path, "frame": self.key, "source": self.source,
                "n_detected": self.n_detected, "n_matched": self.n_matched,
                "n_excluded": self.n_excluded, "n_used": self.n_used,
                "time_utc": fd.time.utc.isot if fd.time is not None else None,
                "refraction": self.refraction, "refraction_source": self.refraction_source,
                "identification": dict(self.identification), "notes": list(self.notes),
                "station": None if self.station is None else self.station.name}


#: the steps of a frame's work timed in :attr:`FrameStars.timings`: reading the frame, the
#: extraction (or the source list), the catalogue cone, the apparent places of the field,
#: the identification (with its extraction-depth retry, if any), the star table with the
#: identified stars' places, the screening fit
FRAME_STEPS = ("read", "extraction", "catalogue", "places", "identification", "star_table",
               "screening")


class _Timer:
    """Wall and CPU seconds of named steps (:attr:`FrameStars.timings`)."""

    def __init__(self):
        self.timings = {}

    @contextlib.contextmanager
    def __call__(self, step):
        import time

        w, c = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            got = self.timings.setdefault(step, {"wall_s": 0.0, "cpu_s": 0.0})
            got["wall_s"] += time.perf_counter() - w
            got["cpu_s"] += time.process_time() - c


def load_frame(frame, options=None, *, header=None, name=None, **overrides):
    """Any supported frame → :class:`~zenith_astrometry.frames.FrameData`.

    ``frame``: a path (FITS, PNG, TIFF), a FrameData, a 2-D array (with ``header``), an
    astropy ``CCDData`` / ``NDData``, a ``fits.HDUList`` (its first image HDU, with the
    primary's keywords it lacks) or an image HDU. In-memory frames go through the same
    header reader as files (:func:`zenith_astrometry.frames.frame_from_image`).
    """
    from astropy.io import fits

    from zenith_astrometry import frames

    opts = as_options(options)
    cfg = opts.instrument
    if isinstance(frame, frames.FrameData):
        for k, v in overrides.items():
            if v is not None:
                setattr(frame, k, v)
        return frame
    if isinstance(frame, str | os.PathLike):
        if os.path.isdir(frame):
            raise InputError(f"{frame} is a folder, not a frame")
        fd = frames.read_frame(frame, cfg, **overrides)
        if name:
            fd.path = str(name)
        return fd
    if isinstance(frame, fits.HDUList):
        imgs = [h for h in frame if h.is_image and h.data is not None and h.data.ndim >= 2]
        if not imgs:
            raise InputError("the HDUList holds no image")
        hdr = imgs[0].header.copy()
        if imgs[0] is not frame[0]:
            frames.inherit_primary(hdr, frame[0].header)
        data = imgs[0].data
    elif isinstance(frame, fits.PrimaryHDU | fits.ImageHDU | fits.CompImageHDU):
        data, hdr = frame.data, frame.header.copy()
    elif isinstance(frame, np.ndarray):
        data, hdr = frame, (header.copy() if header is not None else fits.Header())
    elif hasattr(frame, "data") and (hasattr(frame, "meta") or hasattr(frame, "header")):
        data = np.asarray(frame.data)
        hdr = header.copy() if header is not None else _header_of(frame)
    else:
        raise InputError(f"cannot read a frame from a {type(frame).__name__}")
    if data is None:
        raise InputError("the frame holds no pixel data")
    return frames.frame_from_image(np.asarray(data), hdr, cfg, path=str(name or "frame"),
                                   **overrides)


def _header_of(obj):
    from astropy.io import fits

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
        except (ValueError, KeyError, TypeError):
            continue
    return hdr


def _detections(fd, opts: ChainOptions, sources, one_based, keep_data=True):
    """Extract (or take) the detections of a frame; returns (table, source description).
    Without ``keep_data`` the pixels are given up to the extraction (background-subtracted
    in place, no copy) and dropped after it."""
    from zenith_astrometry import extraction, interop

    if sources is None:
        kw = {**opts.instrument.get("extraction", {}), **opts.extract}
        det = extraction.extract(fd, method=opts.method, overwrite=not keep_data, **kw)
        src = "extraction"
    elif isinstance(sources, str | os.PathLike):
        det = interop.read_sources(sources)
        src = str(det.meta.get("origin", f"source file {os.path.basename(str(sources))}"))
    else:
        if one_based is None:
            raise InputError("an in-memory source table needs one_based=True (FITS pixels) "
                             "or one_based=False (0-based pixels)")
        det = interop.detections_from_table(sources, one_based=one_based)
        src = str(det.meta.get("origin"))
    if "source_index" not in det.colnames:
        det["source_index"] = np.arange(len(det))
    return det, src


def nominal_camera(fd, opts: ChainOptions, shape=None):
    """The nominal camera of a frame: the header's focal length and pixel size, the station
    at the geodetic zenith, θ₀, parity, sense … from the instrument file's ``[camera]``;
    None when the header lacks the optics or the site."""
    from zenith_astrometry.camera import CameraModel

    if fd.site is None or not fd.focal_mm or not fd.pixel_um:
        return None
    h, w = shape if shape is not None else fd.shape
    return CameraModel(lon_deg=float(fd.site.lon.deg), lat_deg=float(fd.site.lat.deg),
                       focal_mm=float(fd.focal_mm),
                       pixel_um=0.5 * (float(fd.pixel_um[0]) + float(fd.pixel_um[1])),
                       width=int(w), height=int(h), **dict(opts.instrument.get("camera", {})))


def _header_wcs(header):
    import warnings

    from astropy.wcs import WCS

    if header is None or "CTYPE1" not in header:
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


def _catalog_for(fd, opts: ChainOptions, start: dict):
    """The catalogue stars searched for a frame (a cone of the store, or the given table)."""
    if opts.catalog is not None:
        return opts.catalog
    from zenith_astrometry import apparent
    from zenith_astrometry import catalog as catmod

    h, w = fd.shape
    diag = 0.5 * math.hypot(w, h)
    if "camera" in start:
        ra0, dec0 = apparent.zenith_icrs(fd.site, fd.time)
        radius = diag * start["camera"].scale_arcsec / 3600.0 * 1.3 + 0.1
    elif "radec" in start:
        ra0, dec0 = start["radec"]
        sc = start["scale_arcsec"]
        radius = diag * sc / 3600.0 * 1.1 + 0.25 * max(w, h) * sc / 3600.0 + 0.05
    else:
        wh = start["wcs_hint"]
        ra0, dec0 = (float(v) for v in wh.all_pix2world((w - 1) / 2, (h - 1) / 2, 0))
        sc = math.sqrt(abs(np.linalg.det(wh.pixel_scale_matrix)))
        radius = diag * sc * 1.35
    return catmod.cone(ra0, dec0, radius, mag_limit=opts.mag_limit, store=opts.store)


def _identification_start(fd, opts: ChainOptions, radec=None, scale_arcsec=None) -> dict:
    radec = radec if radec is not None else opts.radec
    scale = scale_arcsec if scale_arcsec is not None else opts.scale_arcsec
    if radec is not None:
        if scale is None:
            scale = fd.scale_arcsec
        if scale is None or not scale > 0:
            raise InputError("an identification from --radec needs an approximate plate "
                             "scale (--scale ARCSEC_PER_PX, or FOCALLEN and XPIXSZ)")
        return {"radec": (float(radec[0]), float(radec[1])), "scale_arcsec": float(scale)}
    cam = nominal_camera(fd, opts)
    if cam is not None and fd.time is not None:
        return {"site": fd.site, "time": fd.time, "camera": cam,
                "rotation_deg": float(fd.rotation_deg)}
    hw = _header_wcs(fd.header)
    if hw is not None:
        return {"wcs_hint": hw}
    raise InputError(f"{fd.path}: no start for identification: give --radec and --scale, "
                     "or the site (OBSGEO-*), time (DATE-OBS) and optics (FOCALLEN, XPIXSZ) "
                     "in the header, or a celestial WCS")


def _identify(fd, det, opts: ChainOptions, start: dict, reextract=None, step=None):
    from zenith_astrometry import identify

    step = step or _Timer()
    kwargs = {**opts.instrument.get("identify", {}), **opts.identify, **start}
    kwargs.setdefault("reextract", reextract)
    kwargs.pop("mag_limit", None)
    if fd.time is not None:
        kwargs.setdefault("time", fd.time)  # catalogue positions carried to the epoch
    det_id = det
    if "sigma_x" in det.colnames and "sigma_y" in det.colnames:
        sx = np.asarray(det["sigma_x"], float)
        sy = np.asarray(det["sigma_y"], float)
        ok = np.isfinite(sx) & np.isfinite(sy) & (sx > 0) & (sy > 0)
        if not ok.all():
            # source lists without uncertainties (astrometry.net .axy): the median where
            # some are missing, no weights at all where none are known
            det_id = det.copy()
            if ok.any():
                det_id["sigma_x"] = np.where(ok, sx, np.median(sx[ok]))
                det_id["sigma_y"] = np.where(ok, sy, np.median(sy[ok]))
            else:
                det_id.remove_columns(["sigma_x", "sigma_y"])
    with step("catalogue"):
        cat = _catalog_for(fd, opts, start)
    field = None
    if "camera" in start:
        # the frame's apparent places, once: unrefracted for the prediction here, the
        # identified stars' with the frame's refraction in frame_places
        from zenith_astrometry.apparent import FieldPlaces

        with step("places"), eop_context(opts):
            field = FieldPlaces(cat, fd.site, fd.time)
            kwargs["apparent"] = field.table()
    with step("identification"):
        ident = identify.identify_frame(det_id, fd.shape, catalog=cat,
                                        mag_limit=opts.mag_limit, **kwargs)
    return ident, field


def standard_atmosphere(height_m: float) -> dict:
    """Pressure (hPa) and temperature (°C) of the ICAO standard atmosphere at a height (m);
    humidity and wavelength from :data:`zenith_astrometry.apparent.REFRACTION_DEFAULTS`."""
    from zenith_astrometry.apparent import REFRACTION_DEFAULTS

    h = float(np.clip(height_m, -500.0, 11000.0))
    return {**REFRACTION_DEFAULTS,
            "pressure": 1013.25 * (1.0 - 2.25577e-5 * h) ** 5.25588,
            "temperature": 15.0 - 0.0065 * h}


def refraction_for(fd, policy="auto") -> tuple[dict | None, str]:
    """The normal refraction of a frame's apparent places, and where its weather came from.

    ``policy``: ``"auto"`` — the header's ``PRESSURE`` (``AMBTEMP``, ``RELHUM``), else the
    instrument file's ``[defaults]`` (already merged into the frame by the reader), else a
    standard atmosphere for the station's height; ``PRESSURE = 0`` switches it off.
    ``"off"`` — none. A dict — those values (keys of ``apparent.apparent_places``).
    Returns (refraction dict or None, source).
    """
    from zenith_astrometry.apparent import REFRACTION_DEFAULTS

    if isinstance(policy, dict):
        return dict(policy), "given"
    if policy in ("off", False, None):
        return None, "off (option)"
    if not fd.refraction_on:
        return None, "off (PRESSURE = 0)"
    if fd.pressure_hpa is not None:
        r = {"pressure": float(fd.pressure_hpa),
             "temperature": float(fd.temperature_c if fd.temperature_c is not None
                                  else REFRACTION_DEFAULTS["temperature"]),
             "humidity": float(fd.humidity if fd.humidity is not None
                               else REFRACTION_DEFAULTS["humidity"])}
        return r, fd.meteo_source or "header"
    h = float(fd.site.height.to_value("m")) if fd.site is not None else 0.0
    r = standard_atmosphere(h)
    r.pop("wavelength", None)
    if fd.temperature_c is not None:
        r["temperature"] = float(fd.temperature_c)
    if fd.humidity is not None:
        r["humidity"] = float(fd.humidity)
    return r, f"standard atmosphere at {h:.0f} m"


def _star_sigma(st):
    n = len(st)
    nan = np.full(n, np.nan)
    sx = np.asarray(st["sigma_x"], float) if "sigma_x" in st.colnames else nan
    sy = np.asarray(st["sigma_y"], float) if "sigma_y" in st.colnames else sx
    sig = np.sqrt(0.5 * (sx * sx + sy * sy))
    good = np.isfinite(sig) & (sig > 0)
    note = None
    if not good.any():
        # a source list without centroid uncertainties: equal weights; the solver's
        # variance components set their scale
        sig = np.ones(n)
        note = "no centroid uncertainties in the source list: equal weights"
    elif not good.all():
        sig[~good] = np.median(sig[good])
    return sig, note


def _usable_stars(st, exclude_flags):
    """The identified, unambiguous detections, and those of them the fit uses (the
    flagged-star policy): (identified, used, n_excluded, notes)."""
    use = np.asarray(st["catalog_row"], int) >= 0
    if "ambiguous" in st.colnames:
        use &= ~np.asarray(st["ambiguous"], bool)
    identified = st[use]
    n_excluded, notes, by_reason = 0, [], {}
    if exclude_flags and "flags" in st.colnames:
        from zenith_astrometry.extraction import FLAGS

        flags = np.asarray(st["flags"], int)
        mask = sum(FLAGS[f] for f in exclude_flags)
        flagged = (flags & mask) > 0
        n_excluded = int((flagged & use).sum())
        left = flagged & use
        for name in exclude_flags:          # each star counted under its first reason
            hit = left & ((flags & FLAGS[name]) > 0)
            if hit.any():
                by_reason[name] = int(hit.sum())
            left &= ~hit
        use &= ~flagged
    if n_excluded:
        notes.append(f"{n_excluded} identified star(s) left out of the fit for the flags "
                     f"{'/'.join(exclude_flags)}")
    return identified, st[use], n_excluded, notes, by_reason


def _star_table(st, sub, app, fd, key, sig):
    """The solver's star table of one frame: detections ``st``, their catalogue rows
    ``sub`` and apparent places ``app`` (docs/architecture.md, star tables)."""
    from astropy.table import Table

    n = len(st)
    t = Table()
    t["id"] = np.asarray(sub["id"]).astype(str)
    t["frame"] = np.full(n, key)
    t["rotation"] = np.full(n, float(fd.rotation_deg))
    t["x"] = np.asarray(st["x"], float)
    t["y"] = np.asarray(st["y"], float)
    t["sigma"] = sig
    for c in ("sigma_x", "sigma_y", "flux", "snr"):
        if c in st.colnames:
            t[c] = np.asarray(st[c], float)
    for c in ("lon", "lat", "ra", "dec"):
        t[c] = np.asarray(app[c], float)
    t["ra_cat"] = np.asarray(sub["ra"], float)
    t["dec_cat"] = np.asarray(sub["dec"], float)
    for c in ("pmra", "pmdec", "mag", "b_v", "bp_rp"):   # colours: the quality plots
        if c in sub.colnames:
            t[c] = np.asarray(sub[c], float)
    t["tilt_x"] = np.full(n, float(fd.tilt_x_arcsec) if fd.has_tiltmeter else 0.0)
    t["tilt_y"] = np.full(n, float(fd.tilt_y_arcsec) if fd.has_tiltmeter else 0.0)
    t["source_index"] = np.asarray(st["source_index"], int) if "source_index" in st.colnames \
        else np.arange(n)
    return t


def reduce_frame(frame, options=None, *, key=None, sources=None, one_based=None, header=None,
                 name=None, radec=None, scale_arcsec=None, keep_data=None,
                 **overrides) -> FrameStars:
    """One frame through extraction, identification and apparent places.

    Parameters
    ----------
    frame : anything :func:`load_frame` takes.
    options : :class:`ChainOptions` (or a config path / dict).
    key : the frame's key in its cycle (default :func:`frame_key` of its name).
    sources : a source file (SExtractor, astrometry.net) or an in-memory table (with
        ``one_based``) instead of our extraction.
    header, name, **overrides : see :func:`load_frame`.
    radec, scale_arcsec : a per-frame identification start (over the options').
    keep_data : keep the pixels (default: only for frames that are not FITS files, which
        annotation cannot re-read).

    Raises
    ------
    InputError : unreadable frame or sources, no time or site, no identification start.
    SolveError : too few stars detected or identified.
    CatalogError : no catalogue.
    """
    opts = as_options(options)
    with eop_context(opts):
        return _reduce_frame(frame, opts, key=key, sources=sources, one_based=one_based,
                             header=header, name=name, radec=radec,
                             scale_arcsec=scale_arcsec, keep_data=keep_data, **overrides)


def _reduce_frame(frame, opts, *, key, sources, one_based, header, name, radec, scale_arcsec,
                  keep_data, **overrides) -> FrameStars:
    step = _Timer()
    with step("read"):
        fd = load_frame(frame, opts, header=header, name=name, **overrides)
    station = None
    if opts.inputs is not None:
        from zenith_astrometry.frames import Tiltmeter

        station = opts.inputs.apply(fd, Tiltmeter.from_table(opts.instrument.get("tiltmeter",
                                                                                  {})))
    path = str(fd.path)
    notes = list(fd.notes)
    if fd.time is None:
        raise InputError(f"{path}: no time tag (DATE-AVG / DATE-OBS / MJD-OBS)")
    if fd.site is None:
        raise InputError(f"{path}: no station coordinates (OBSGEO-B/L/H, OBSGEO-X/Y/Z or "
                         "SITELAT/SITELONG)")
    if keep_data is None:
        keep_data = not (isinstance(frame, str | os.PathLike) and _is_fits_path(frame))
    with step("extraction"):
        det, src = _detections(fd, opts, sources, one_based, keep_data)
    if not keep_data:      # the pixels are not needed past the extraction: freed here
        fd.drop_pixels()
    # a sparse extraction goes on to the identification, whose depth retry may find the
    # fainter stars (the count is checked again on the identified stars)
    if len(det) == 0 or (len(det) < MIN_STARS and sources is not None):
        raise SolveError(f"{path}: no star detected" if len(det) == 0 else
                         f"{path}: only {len(det)} star(s) detected, {MIN_STARS} needed")
    start = _identification_start(fd, opts, radec, scale_arcsec)
    reextract = None
    if sources is None:
        def reextract(threshold):
            # identify.identify_frame's extraction-depth retry of a refused frame: the same
            # extraction options at a deeper threshold, on the pixels re-read if dropped
            f = fd if fd.data.size else load_frame(frame, opts, header=header, name=name,
                                                   **overrides)
            deeper = opts.but(extract={**opts.extract, "threshold": float(threshold)})
            return _detections(f, deeper, None, None, keep_data=f is fd)[0]
    from zenith_astrometry.identify import decision_summary

    ident, field = _identify(fd, det, opts, start, reextract, step)
    if "depth" in ident.stars.colnames:  # identified at the deeper depth: its detections
        det = ident.stars[[c for c in det.colnames if c in ident.stars.colnames]]
    notes += list(ident.notes)
    ident_doc = {"start": ident.start, "n_reference": int(ident.n_reference),
                 "rms_px": float(ident.rms_px), "n_unmatched": int(ident.n_unmatched),
                 "n_ambiguous": int(ident.n_ambiguous),
                 "decision": decision_summary(getattr(ident, "decision", None))}
    with step("star_table"):
        fs = frame_places(fd, ident.stars, ident.catalog, opts, key=key or frame_key(path),
                          shape=tuple(int(v) for v in fd.shape), notes=notes,
                          detections=det, source=src, identification=ident_doc,
                          station=station, field=field)
    if opts.screen:
        with step("screening"):
            fs.screen = _screen_frame(fs, opts)
    fs.timings = step.timings
    if keep_data is None:
        keep_data = not (isinstance(frame, str | os.PathLike) and _is_fits_path(frame))
    if not keep_data:
        fd.data = np.empty((0, 0), dtype=np.float32)
        fd.saturated = None
    return fs


def frame_places(fd, stars, catalog, options, *, key, shape, notes=(), detections=None,
                 source="extraction", identification=None, station=None,
                 n_detected=None, field=None) -> FrameStars:
    """The per-frame part after identification: the flagged-star policy, the refraction
    policy, the apparent places at mid-exposure and the solver's star table.

    ``stars``: identified detections (``catalog_row`` into ``catalog``, ``flags``,
    ``x``, ``y``, ``sigma_x``, ``sigma_y``, …; rows with ``catalog_row`` < 0 are not
    identified). :func:`reduce_frame` calls it after identification; a stored star table
    (:mod:`zenith_astrometry.starcache`) comes back through it without pixels.
    ``field``: the :class:`~zenith_astrometry.apparent.FieldPlaces` of ``catalog`` at the
    frame's site and time that identification used; the identified stars' places are
    taken from it (the same numbers as computing them anew, without computing twice).
    """
    from zenith_astrometry import apparent

    opts = as_options(options)
    path = str(fd.path)
    notes = list(notes)
    frame_notes = list(notes)
    identified, st, n_excluded, more, by_reason = _usable_stars(stars, opts.exclude_flags)
    notes += more
    n_matched = len(identified)
    if len(st) < MIN_STARS:
        raise SolveError(f"{path}: only {len(st)} usable star(s) identified "
                         f"({n_matched} matched, {n_excluded} flagged)")
    cat = catalog
    sub = cat[np.asarray(st["catalog_row"], int)]
    refr, refr_source = refraction_for(fd, opts.refraction)
    rows = np.asarray(st["catalog_row"], int)
    with eop_context(opts):
        if field is not None and field.stars is cat and field.frame == opts.apparent_frame:
            app = field.table(rows, refraction=refr)
        else:
            app = apparent.apparent_places(sub, fd.site, fd.time, frame=opts.apparent_frame,
                                           refraction=refr)
    sig, note = _star_sigma(st)
    if note:
        notes.append(note)
    t = _star_table(st, sub, app, fd, key, sig)
    det = detections if detections is not None else identified
    return FrameStars(path=path, key=key, stars=t, frame=fd, detections=det,
                      identified=identified, shape=tuple(shape), refraction=refr,
                      refraction_source=refr_source,
                      n_detected=len(det) if n_detected is None else int(n_detected),
                      n_matched=n_matched, n_excluded=n_excluded,
                      catalog_meta={k: cat.meta.get(k) for k in ("source", "release", "epoch")},
                      apparent_meta=dict(app.meta), identification=dict(identification or {}),
                      notes=notes, source=source, instrument=opts.instrument, station=station,
                      excluded=by_reason,
                      catalog_rows=cat[np.asarray(identified["catalog_row"], int)],
                      frame_notes=frame_notes)


def skip_record(frame, exc: BaseException) -> dict:
    """The ``skipped`` record of a frame whose reduction raised ``exc``: ``{"file",
    "reason"}``. An exception that is not an input error (``ZenithError``, ``OSError``,
    ``ValueError``) is a bug or an input no check foresaw: the record also says
    ``"unexpected": true`` and carries the ``traceback`` (text), which the batch logs under
    ``-v`` and leaves out of the JSON documents; the batch goes on either way."""
    import traceback

    from zenith_astrometry.validate import first_line

    name = frame if isinstance(frame, str | os.PathLike) else getattr(frame, "path", None)
    rec = {"file": str(name if name is not None else frame)}
    if isinstance(exc, ZenithError | OSError | ValueError):
        rec["reason"] = str(exc) or type(exc).__name__
        return rec
    rec["reason"] = (f"unexpected {type(exc).__name__}: {first_line(exc)} (a bug or an input "
                     "no check foresaw; -v logs its traceback)")
    rec["unexpected"] = True
    rec["traceback"] = "".join(traceback.format_exception(exc))
    return rec


def log_skip(rec: dict, logger=None) -> dict:
    """Log a skip record (a WARNING; an unexpected error's traceback at DEBUG, i.e. under
    ``-v``) and return it without the traceback, ready for ``skipped``."""
    logger = logger or log
    rec = dict(rec)
    tb = rec.pop("traceback", None)
    logger.warning("%s skipped: %s", rec["file"], rec["reason"])
    if tb:
        logger.debug("traceback of the skip above:\n%s", tb.rstrip())
    return rec


def _reduce_job(job):
    """One frame in a worker process: (index, FrameStars | None, skipped record | None).
    Whatever a frame raises, the frame is skipped and named (:func:`skip_record`); only
    an interrupt (``KeyboardInterrupt``) or ``SystemExit`` stops the batch."""
    i, frame, opts, sources, one_based = job
    try:
        return i, reduce_frame(frame, opts, sources=sources, one_based=one_based), None
    except Exception as exc:  # a bad frame never stops the cycle
        return i, None, skip_record(frame, exc)


def worker_init() -> None:
    """Initializer of every worker process the chain starts (frames, writing, the watch's
    re-fit): one BLAS / OpenMP thread in it (``threadpoolctl``). The processes are the
    parallelism — one per core —, BLAS threads on top oversubscribe the cores (a small
    ``lstsq`` 40× slower on a busy machine). Commands pin their own process before numpy
    loads (environment variables, ``cli``); a library caller (the stage API, the BANZAI
    stage, a notebook) keeps its own thread pools: only the workers are pinned.

    numpy's transparent-huge-page advice is turned off in the worker too (unless
    ``NUMPY_MADVISE_HUGEPAGE`` is set): each frame allocates fresh 64 MiB arrays, and with
    the kernel compacting memory on a fault in an advised region their first touch costs
    up to seconds of system time (``cli._no_huge_page_advice``, docs/benchmarks.md)."""
    if "NUMPY_MADVISE_HUGEPAGE" not in os.environ:
        set_advice = _huge_page_advice_setter()
        if set_advice is not None:
            set_advice(False)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - a dependency; without it nothing is pinned
        return
    threadpool_limits(limits=1)


def _huge_page_advice_setter():
    """numpy's switch of its huge-page advice for new arrays (``_set_madvise_hugepage``:
    returns the previous state), or None where this numpy has none."""
    try:
        from numpy._core.multiarray import _set_madvise_hugepage
    except ImportError:  # pragma: no cover - numpy < 2
        try:
            from numpy.core.multiarray import _set_madvise_hugepage
        except ImportError:
            return None
    return _set_madvise_hugepage


#: the modules a frame's work imports that the parent's cycle solve and writing import too
#: (or that every worker would import on its first frame): :func:`preload` imports them once
#: before the frame workers are forked, which then share them (copy-on-write) instead of
#: importing them once each (≈ 0.6 s a worker on the benchmark machine, docs/benchmarks.md)
PRELOAD_MODULES = ("astropy.wcs", "astropy_healpix", "scipy.optimize", "scipy.spatial", "sep",
                   "threadpoolctl",
                   "zenith_astrometry.extraction", "zenith_astrometry.catalog",
                   "zenith_astrometry.identify", "zenith_astrometry.predict",
                   "zenith_astrometry.solver", "zenith_astrometry.wcsfit")


def preload(options=None) -> None:
    """Load once, before forking workers, what every frame's work needs: the modules of
    :data:`PRELOAD_MODULES`, the Earth-orientation table and (when the options search the
    catalogue store) the store's index. Nothing here is required: what fails to load is
    loaded again (and its error reported) by the frame that needs it."""
    import importlib

    from zenith_astrometry import apparent

    for name in PRELOAD_MODULES:
        try:
            importlib.import_module(name)
        except ImportError:   # pragma: no cover - an optional alternative; the frame says
            pass
    apparent.iers_version()   # the Earth-orientation table, read once
    if options is not None and options.catalog is None:
        from zenith_astrometry import catalog

        try:
            catalog.open_store(options.store)
        except Exception:
            pass


#: the modules the writing of a cycle imports (:func:`warm_writing`)
WRITING_MODULES = ("zenith_astrometry.annotate", "zenith_astrometry.sidecars",
                   "zenith_astrometry.starcache", "zenith_astrometry.tanfit",
                   "zenith_astrometry.export", "zenith_astrometry.report",
                   "zenith_astrometry.plots")


def warm_writing(options=None) -> None:
    """Load what :func:`write_cycle` needs — its modules and, for the plots or the report
    (``plots``, ``fix_json``), pyplot with its fonts (:func:`zenith_astrometry.plots.
    warm_up`, ≈ 0.4 s) — so that the writing workers forked afterwards share them instead
    of loading them each. ``reduce_cycle`` and ``annotate_frames`` call it while the last
    frames are reduced (:func:`reduce_frames` ``when_idle``). Nothing is required: what
    fails to load is loaded again (and its error reported) by the job that needs it."""
    import importlib

    opts = as_options(options)
    try:
        for name in WRITING_MODULES:
            importlib.import_module(name)
        if opts.plots or opts.fix_json:
            from zenith_astrometry.plots import warm_up

            warm_up()
    except Exception:   # pragma: no cover - reported by the write job itself
        pass


def _in_dask_worker() -> bool:
    if "distributed" not in sys.modules:
        return False
    try:
        from distributed import get_worker

        get_worker()
        return True
    except (ImportError, ValueError):
        return False


def _sample_digest(path) -> str:
    """SHA-256 of a file's size and of its first, middle and last 64 KiB: files whose
    samples differ differ; equal samples are compared by their full digest."""
    import hashlib

    size = os.path.getsize(path)
    h = hashlib.sha256(str(size).encode())
    with open(path, "rb") as fh:
        for at in (0, max(0, size // 2 - 32768), max(0, size - 65536)):
            fh.seek(at)
            h.update(fh.read(65536))
    return h.hexdigest()


def _duplicate_paths(paths) -> dict[int, dict]:
    """Index -> skip record of every file whose bytes equal an earlier file's (full
    digests only for files whose sampled digests agree)."""
    from zenith_astrometry import validate

    samples = {}
    for i, p in enumerate(paths):
        try:
            samples[i] = _sample_digest(p) if os.path.isfile(p) else None
        except OSError:
            samples[i] = None
    shared = {d for d in samples.values() if d is not None
              and sum(v == d for v in samples.values()) > 1}
    seen, dups = {}, {}
    for i, p in enumerate(paths):
        if samples[i] not in shared:
            continue
        try:
            d = validate.content_digest(p)
        except OSError:
            d = None
        if d is None:
            continue
        if d in seen:
            dups[i] = {"file": os.fspath(p), "reason": f"the same frame as "
                       f"{os.path.basename(os.fspath(seen[d]))} (identical content): used "
                       "once, counted twice it would shrink the σ"}
        else:
            seen[d] = p
    return dups


def reduce_frames(frames, options=None, *, sources=None, one_based=None, when_idle=None):
    """:func:`reduce_frame` over many frames, in parallel processes where it pays.

    A frame that fails (unreadable, not identified) is skipped and named. Processes: the
    options' ``workers`` (default one per core, at most one per frame); serial for one
    frame, for in-memory frames and inside a Dask worker (no oversubscribed cores).
    ``when_idle`` (a callable, or None) is called once in this process when fewer frames
    are left than workers (a core is free while the last frames finish; e.g.
    :func:`warm_writing`, whose imports the writing workers forked later then share).

    Returns
    -------
    (list of FrameStars in input order, list of skipped ``{"file", "reason"}``)
    """
    opts = as_options(options)
    frames = list(frames)
    if sources is not None and len(sources) != len(frames):
        raise InputError(f"{len(sources)} source lists for {len(frames)} frames "
                         "(one per frame, in the same order)")
    paths_only = all(isinstance(f, str | os.PathLike) for f in frames)
    # the same frame under two names (identical bytes) is used once: counted twice it
    # would shrink the σ (validate.content_digest; docs/reliability.md)
    dups = _duplicate_paths(frames) if paths_only else {}
    jobs = [(i, f, opts, None if sources is None else sources[i], one_based)
            for i, f in enumerate(frames) if i not in dups]
    workers = opts.workers or (os.cpu_count() or 1)
    workers = max(1, min(int(workers), len(jobs)))
    from tqdm.auto import tqdm

    bar = dict(desc="frames", unit="frame", file=sys.stderr, disable=not opts.progress,
               total=len(jobs), leave=False)
    if workers > 1 and paths_only and not _in_dask_worker():
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        preload(opts)   # modules, Earth-orientation table, catalogue index: once, shared
        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        from concurrent.futures import as_completed

        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                                 initializer=worker_init) as ex:
            futures = [ex.submit(_reduce_job, job) for job in jobs]
            results = []
            for fut in tqdm(as_completed(futures), **bar):
                results.append(fut.result())
                if when_idle is not None and len(jobs) - len(results) < workers:
                    when_idle()
                    when_idle = None
    else:
        results = [_reduce_job(j) for j in tqdm(jobs, **bar)]
    results = list(results) + [(i, None, skip) for i, skip in dups.items()]
    good, skipped = [], []
    for _, fs, skip in sorted(results, key=lambda r: r[0]):
        if fs is None:
            skipped.append(log_skip(skip))
        else:
            good.append(fs)
    return good, skipped


# ============================================================================================
# the cycle
# ============================================================================================

@dataclass
class FrameResult:
    """One frame of a solved cycle.

    Attributes
    ----------
    name, key : the frame's file (or name) and its key in the cycle.
    stars : this frame's rows of the solver's residual table (``id``, ``x``, ``y``, ``dx``,
        ``dy``, ``x_corr``, ``y_corr``, ``rejected``, ``lon``, ``lat``, ``ra``, ``dec``, …)
        plus ``source_index`` (row in the detections / the input source table).
    model : the fitted :class:`~zenith_astrometry.camera.CameraModel`.
    frame_state : the frame's :class:`~zenith_astrometry.camera.FrameState`.
    refraction : the normal refraction the fit's directions carry (undone in every WCS).
    report : JSON-ready counts, rms, this frame's own fix, notes.
    prepared : the :class:`FrameStars` it came from.

    ``wcs`` (the exact model, APE 14 :class:`~zenith_astrometry.wcs.CameraWCS`, ICRS),
    ``sip`` (its TAN-SIP approximation with the observation keywords), ``fits_wcs`` (that
    as an astropy ``WCS``: ``Cutout2D``, ``CCDData``, ``SkyCoord.to_pixel``,
    ``proj_plane_pixel_scales`` take it) and ``header`` (WCS + ``ZA_`` keywords) are
    computed on first use.
    """

    name: str
    key: str
    stars: object
    model: object
    frame_state: object
    refraction: dict | None
    report: dict
    prepared: FrameStars
    index: int = 0
    cycle: object = field(default=None, repr=False)

    @property
    def site(self):
        return self.prepared.frame.site

    @property
    def time(self):
        return self.prepared.frame.time

    @cached_property
    def wcs(self):
        from zenith_astrometry.wcs import CameraWCS

        # the WCS converts with the Earth orientation in use when it is evaluated: the
        # options' IERS file while the chain uses it; an API user evaluating it later
        # enters ``apparent.use_eop_file`` for the same values
        return CameraWCS(self.model, self.frame_state, site=self.site, time=self.time,
                         refraction=self.refraction)

    @cached_property
    def sip(self):
        from zenith_astrometry.annotate import observation_keywords
        from zenith_astrometry.wcs import tan_sip_header

        order = self.cycle.options.sip_order if self.cycle is not None else 3
        with eop_context(self.cycle.options if self.cycle is not None else None):
            approx = tan_sip_header(self.model, self.frame_state, order=order,
                                    site=self.site, time=self.time,
                                    refraction=self.refraction)
        observation_keywords(approx.header, self.prepared.frame)
        return approx

    @property
    def fits_wcs(self):
        """The TAN-SIP approximation as an astropy ``WCS`` (ICRS, refraction undone)."""
        return self.sip.wcs

    @cached_property
    def header(self):
        from zenith_astrometry.annotate import frame_keywords

        c = self.cycle
        return frame_keywords(c.solution, self.index, self.sip, tan=c.tan,
                              provenance=c.provenance, refraction=self.refraction,
                              refraction_source=self.prepared.refraction_source,
                              decision=(self.prepared.identification or {}).get("decision"))

    def pixel_to_world(self, x, y):
        """ICRS (ra, dec) in degrees of 0-based pixels (x = column), by the exact model."""
        ra, dec = self.wcs.pixel_to_world_values(np.asarray(x, float), np.asarray(y, float))
        return np.asarray(ra), np.asarray(dec)


@dataclass
class CycleResult:
    """A solved cycle: the solution, one :class:`FrameResult` per frame, the TAN comparison,
    the frames skipped and the provenance; ``document()`` is ``fix.json``."""

    solution: object
    frames: list
    tan: object
    stars: object
    skipped: list
    provenance: dict
    options: ChainOptions
    notes: list = field(default_factory=list)
    written: list = field(default_factory=list)
    outputs: dict = field(default_factory=dict)
    #: (FrameStars, reason) of the frames identified but left out of the cycle fit (by the
    #: screening fit, or emptied by the outlier rejection): their star tables are written
    #: too, marked, so that ``resolve`` can reconsider them
    left_out: list = field(default_factory=list)
    #: frame key -> (path, position) of the star tables already written while the cycle was
    #: solved (:class:`_EarlyTables`); :func:`write_cycle` keeps those still right
    prewritten: dict = field(default_factory=dict, repr=False)

    @property
    def report(self) -> dict:
        sol = self.solution
        from zenith_astrometry.annotate import mean_time

        return {"n_frames": len(self.frames), "time_utc": mean_time(
            [f.time.utc.isot for f in self.frames]), "notes": list(sol.notes) + self.notes,
                "station": sol.station(), "dov": sol.dov()}

    @property
    def register_station(self):
        """The station register's entry of the cycle's frames, or None."""
        return next((f.prepared.station for f in self.frames
                     if f.prepared.station is not None), None)

    def summary(self) -> dict:
        """A flat per-cycle summary: fix, σ, ξ, η, star counts, rms (campaign tables), and
        what the exchange table needs: the geodetic coordinates the DOV refers to, the
        height, the total σ, the register station and its reference DOV."""
        st = self.solution.station()
        dov = self.solution.dov() or {}
        reg = self.register_station
        site = self.frames[0].prepared.frame.site if self.frames else None
        geo = {"corr_lat_lon": st.get("corr_lat_lon"),
               "sigma_xi_total_arcsec": dov.get("sigma_xi_total_arcsec"),
               "sigma_eta_total_arcsec": dov.get("sigma_eta_total_arcsec"),
               "geodetic_lat_deg": dov.get("geodetic_lat_deg"),
               "geodetic_lon_deg": dov.get("geodetic_lon_deg"),
               "height_m": None if site is None else float(site.height.to_value("m")),
               "register_station": None if reg is None else reg.name,
               "reference_dov": None if reg is None else reg.reference()}
        return {**geo, **{
            "n_frames": len(self.frames), "time_utc": self.report["time_utc"],
            "lat_deg": st["lat_deg"], "lon_deg": st["lon_deg"],
            "sigma_lat_arcsec": st["sigma_lat_arcsec"],
            "sigma_lon_arcsec": st["sigma_lon_arcsec"],
            "xi_arcsec": dov.get("xi_arcsec"), "eta_arcsec": dov.get("eta_arcsec"),
            "sigma_xi_arcsec": dov.get("sigma_xi_arcsec"),
            "sigma_eta_arcsec": dov.get("sigma_eta_arcsec"),
            "n_stars": int(self.solution.n_stars),
            "n_rejected": len(self.solution.rejected),
            "rms_px": float(self.solution.rms_px),
        }}

    def document(self) -> dict:
        """The ``fix.json`` document (docs/cli.md, section reduce)."""
        from zenith_astrometry.annotate import cycle_summary

        doc = cycle_summary(self.solution, tan=self.tan, skipped=self.skipped,
                            provenance=self.provenance, outputs=self.outputs)
        by_key = {f.key: f for f in self.frames}
        for f in doc["frames"]:
            fr = by_key.get(str(f["frame"]))
            if fr is None:
                continue
            p = fr.prepared
            f.update({"file": p.path, "source": p.source, "n_detected": p.n_detected,
                      "n_identified": p.n_matched, "n_excluded": p.n_excluded,
                      "n_used": p.n_used, "refraction": p.refraction,
                      "refraction_source": p.refraction_source,
                      "identification": p.identification, "notes": p.notes})
            if fr.key in self.outputs.get("sidecars", {}):
                f["sidecars"] = self.outputs["sidecars"][fr.key]
        doc["notes"] = list(doc.get("notes", [])) + self.notes
        doc["n_excluded_flagged"] = int(sum(f.prepared.n_excluded for f in self.frames))
        reg = self.register_station
        doc["register_station"] = None if reg is None else reg.to_dict()
        doc["excluded_flags"] = list(self.options.exclude_flags)
        return doc


def _nominal_model(frames: list[FrameStars], opts: ChainOptions):
    """The start of the cycle fit: the nominal camera, the geodetic station, and notes.

    A zenith camera images the plumb line near its pivot; a telescope of a general
    pipeline (BANZAI) points anywhere. Off the zenith the model's "station" is the pointing
    direction: it starts at the stars' mean direction, and there is no deflection of the
    vertical (``geodetic`` None).
    """
    from zenith_astrometry.camera import CameraModel, unit_vector, vector_to_lonlat

    f0 = frames[0]
    fd0 = f0.frame
    h, w = f0.shape
    glon, glat = float(fd0.site.lon.deg), float(fd0.site.lat.deg)
    geodetic = (glon, glat)
    notes = []
    lon = np.concatenate([np.asarray(f.stars["lon"], float) for f in frames])
    lat = np.concatenate([np.asarray(f.stars["lat"], float) for f in frames])
    v = unit_vector(lon, lat)
    m = v.mean(axis=0)
    m /= np.linalg.norm(m)
    off = float(np.degrees(np.arccos(np.clip(m @ unit_vector(glon, glat), -1.0, 1.0))))
    spread = float(np.degrees(np.max(np.arccos(np.clip(v @ m, -1.0, 1.0)))))
    if off > max(0.5 * spread, 0.05):
        lon0, lat0 = (float(a) for a in vector_to_lonlat(m))
        notes.append(f"not a zenith frame (the field is {off:.2f} deg from the geodetic "
                     "zenith): the fitted station is the pointing direction; no deflection "
                     "of the vertical")
        glon, glat, geodetic = lon0, lat0, None
    kw = {"lon_deg": glon, "lat_deg": glat, "width": int(w), "height": int(h)}
    if fd0.focal_mm and fd0.pixel_um:
        kw["focal_mm"] = float(fd0.focal_mm)
        kw["pixel_um"] = 0.5 * (float(fd0.pixel_um[0]) + float(fd0.pixel_um[1]))
    else:
        # no optics in the header: the identification's plate scale
        sc = f0.identification.get("scale_arcsec") or _wcs_scale_arcsec(f0)
        if sc:
            pix = 0.5 * (float(fd0.pixel_um[0]) + float(fd0.pixel_um[1])) if fd0.pixel_um \
                else 9.0
            kw["pixel_um"] = pix
            kw["focal_mm"] = pix * 1e-3 / math.radians(sc / 3600.0)
    kw.update(opts.instrument.get("camera", {}))
    return CameraModel(**kw), geodetic, notes


def _wcs_scale_arcsec(fs: FrameStars):
    """Plate scale (arcsec/px) of the identified stars (a similarity fit)."""
    st = fs.stars
    if len(st) < 3:
        return None
    from zenith_astrometry.camera import unit_vector

    x, y = np.asarray(st["x"], float), np.asarray(st["y"], float)
    v = unit_vector(np.asarray(st["ra_cat"], float), np.asarray(st["dec_cat"], float))
    i, j = np.triu_indices(len(x), 1)
    dpix = np.hypot(x[i] - x[j], y[i] - y[j])
    dang = np.degrees(np.arccos(np.clip(np.sum(v[i] * v[j], axis=1), -1, 1))) * 3600
    ok = dpix > 10
    return float(np.median(dang[ok] / dpix[ok])) if ok.any() else None


def solve_cycle(frames, options=None, *, skipped=()) -> CycleResult:
    """Fit one camera model to the stars of a cycle (or of one frame); the station fix.

    Parameters
    ----------
    frames : :class:`FrameStars` from :func:`reduce_frame` (one per frame).
    options : :class:`ChainOptions`.
    skipped : frames already skipped (``{"file", "reason"}``), carried into the report.

    Frames that cannot be fitted on their own (``options.screen``) are skipped with the
    reason. Raises SolveError when no frame remains.
    """
    opts = as_options(options)
    with eop_context(opts):
        return _solve_cycle(frames, opts, skipped)


def _solve_cycle(frames, opts, skipped) -> CycleResult:
    from astropy.table import vstack

    from zenith_astrometry.solver import fit_cycle
    from zenith_astrometry.tiltcal import budget_table

    skipped = list(skipped)
    frames = _unique_keys(list(frames))
    if not frames:
        raise SolveError("no frame of the cycle could be read and identified" + (
            ": " + "; ".join(f"{os.path.basename(s['file'])}: {s['reason']}"
                             for s in skipped[:3]) if skipped else ""))
    names = sorted({f.station.name for f in frames if f.station is not None})
    if len(names) > 1:
        raise InputError(f"the frames of one cycle belong to different stations of the "
                         f"register: {names}")
    solver_kw = {"floor": opts.floor, **opts.solver}
    left_out = []
    if opts.screen and len(frames) > 1:
        frames = _screen(frames, opts, solver_kw, skipped, left_out)
    model0, geodetic, notes = _nominal_model(frames, opts)
    if opts.priors:
        from zenith_astrometry.priors import solver_priors

        for k, v in solver_priors(opts.priors, model0.pixel_um).items():
            solver_kw.setdefault(k, v)       # an explicit [solver] parity/sense wins
    while True:
        table = vstack([fs.stars for fs in frames], metadata_conflicts="silent")
        frame_info = {fs.key: {"time_utc": fs.frame.time.utc.isot, "file": fs.path,
                               "excluded": dict(fs.excluded)} for fs in frames}
        try:
            sol = fit_cycle(table, model0, geodetic=geodetic, frame_info=frame_info,
                            budget=budget_table(opts.instrument), **solver_kw)
            break
        except SolveError as exc:
            # rejection emptied some frames (wrong pairs on a sparse frame): those frames are
            # skipped and named, the others solved again — one frame does not sink a cycle
            bad = set(getattr(exc, "frames", ()) or ())
            keep = [fs for fs in frames if fs.key not in bad]
            if not bad or not keep or len(keep) == len(frames):
                raise
            for fs in frames:
                if fs.key in bad:
                    rec = skip_record(fs.path, exc)
                    rec["reason"] = (f"left out of the cycle fit: its stars were rejected "
                                     f"as outliers ({exc})")
                    skipped.append(log_skip(rec))
                    left_out.append((fs, rec["reason"]))
            frames = keep
    if opts.priors:
        sol.prior_source = opts.priors
    tan = None
    if opts.tan and geodetic is not None:
        from zenith_astrometry.tanfit import tan_comparison

        try:
            tan = tan_comparison(table, geodetic, exclude=np.asarray(
                sol.residuals["rejected"], bool), width=model0.width, height=model0.height)
        except ZenithError as exc:
            log.warning("TAN comparison not available: %s", exc)
            notes.append(f"TAN comparison not available: {exc}")
    result = CycleResult(solution=sol, frames=[], tan=tan, stars=table, skipped=skipped,
                         provenance=_provenance(frames, opts), options=opts, notes=notes,
                         left_out=left_out)
    result.frames = _frame_results(result, frames)
    return result


def _unique_keys(frames):
    """Frames of one cycle with the same key (file name) get their index as a prefix."""
    keys = [f.key for f in frames]
    if len(set(keys)) != len(keys):
        for i, f in enumerate(frames):
            if keys.count(f.key) > 1:
                f.key = f"{i}:{f.key}"
                f.stars["frame"] = f.key
    return frames


def _screen_frame(fs, opts, model0=None) -> dict:
    """The screening fit of one frame on its own (see :func:`_screen`): the nominal model
    it used and, where the frame cannot be fitted, its skip record."""
    from zenith_astrometry.solver import fit_frame

    if model0 is None:
        model0, _, _ = _nominal_model([fs], opts)
    try:
        fit_frame(fs.stars, model0, per_frame=False,
                  **{k: v for k, v in opts.solver.items() if k != "floor"})
    except Exception as exc:  # whatever one frame's fit raises, the others go on
        rec = skip_record(fs.path, exc)
        rec["reason"] = f"cannot be fitted: {rec['reason']}"
        return {"model": model0, "skip": rec}
    return {"model": model0, "skip": None}


def _screen(frames, opts, solver_kw, skipped, left_out=None):
    """Fit every frame on its own; those that cannot be fitted (a misidentification, too
    few stars) are skipped with the reason (appended to ``skipped``; the frame and the
    reason to ``left_out``). A frame's screening
    fit done with its per-frame work (``FrameStars.screen``, in the worker processes) is
    taken where it started from the cycle's nominal model — the same inputs, the same
    outcome —; otherwise it is done here."""
    model0, _, _ = _nominal_model(frames, opts)
    kept = []
    for fs in frames:
        got = fs.screen
        if got is None or got.get("model") != model0:
            got = _screen_frame(fs, opts, model0)
        if got["skip"] is not None:
            skipped.append(log_skip(got["skip"]))
            if left_out is not None:
                left_out.append((fs, got["skip"]["reason"]))
            continue
        kept.append(fs)
    if not kept:
        raise SolveError("no frame of the cycle could be fitted")
    return kept


def _provenance(frames, opts) -> dict:
    from zenith_astrometry.apparent import iers_version

    c0, a0 = frames[0].catalog_meta, frames[0].apparent_meta
    iers = iers_version()
    eop = []
    for fs in frames:       # the Earth-orientation values each frame's places used
        e = fs.apparent_meta.get("iers") or {}
        eop.append({"frame": fs.key, "ut1_utc_s": e.get("ut1_utc"), "xp_arcsec": e.get("xp"),
                    "yp_arcsec": e.get("yp"), "status": e.get("status"),
                    "table": e.get("package")})
    return {
        "catalog_source": c0.get("source"), "catalog_release": c0.get("release"),
        "catalog_epoch": c0.get("epoch"),
        "iers_table_version": f"{iers.get('package')}; {iers.get('table')}", "iers": iers,
        "eop_file": opts.eop, "eop": eop,
        "apparent_frame": a0.get("frame"), "config": opts.config_path,
        "refraction_sources": sorted({fs.refraction_source for fs in frames}),
    }


def _frame_results(result: CycleResult, frames) -> list:
    """One :class:`FrameResult` per frame: its rows of the residual table (in the input
    order of the star table), its FrameState, its report."""
    from zenith_astrometry.camera import FrameState

    sol = result.solution
    res = sol.residuals
    index = {str(f.key): k for k, f in enumerate(sol.frames)}
    out, start = [], 0
    for fs in frames:
        n = len(fs.stars)
        stars = res[start:start + n].copy()
        start += n
        idx = index[str(fs.key)]
        fsol = sol.frames[idx]
        fd = fs.frame
        state = FrameState(rotation_deg=float(fd.rotation_deg),
                           dbeta_arcsec=float(fsol.dbeta_arcsec),
                           tilt_x_arcsec=float(fd.tilt_x_arcsec or 0.0),
                           tilt_y_arcsec=float(fd.tilt_y_arcsec or 0.0))
        stars["source_index"] = np.asarray(fs.stars["source_index"], int)
        stars["catalog_id"] = np.asarray(fs.stars["id"]).astype(str)
        stars["ra_deg"] = np.asarray(fs.stars["ra"], float)
        stars["dec_deg"] = np.asarray(fs.stars["dec"], float)
        report = dict(fs.report)
        report.update({"n_stars": int(fsol.n_stars), "n_rejected": int(fsol.n_rejected),
                       "rms_px": float(fsol.rms_px), "lat_deg": fsol.lat_deg,
                       "lon_deg": fsol.lon_deg, "sigma_lat_arcsec": fsol.sigma_lat_arcsec,
                       "sigma_lon_arcsec": fsol.sigma_lon_arcsec,
                       "notes": list(fs.notes) + list(result.notes)})
        out.append(FrameResult(name=fs.path, key=fs.key, stars=stars, model=sol.model,
                               frame_state=state, refraction=fs.refraction, report=report,
                               prepared=fs, index=idx, cycle=result))
    return out


# ============================================================================================
# outputs
# ============================================================================================

def _check_stems(inputs) -> None:
    stems = [output_stem(p) for p in inputs if isinstance(p, str | os.PathLike)]
    dup = sorted({s for s in stems if stems.count(s) > 1})
    if dup:
        raise InputError(f"frames with the same file name cannot share one output folder: "
                         f"{dup[0]}")


def _expected_bytes(frames) -> int:
    """About what a cycle's outputs take: a copy of every input frame (FITS, or float32
    pixels of a raster) plus sidecars and plots."""
    n = 0
    for f in frames:
        if isinstance(f, str | os.PathLike) and os.path.isfile(f):
            size = os.path.getsize(f)
            n += size if _is_fits_path(f) else 4 * size
        n += 200_000
    return n


def _in_transaction(out_dir, opts: ChainOptions, owner: str, inputs, work):
    """Run ``work(folder)`` inside an output transaction (:func:`zenith_astrometry.atomic.
    output_folder`: checked before any computation, locked, written into a temporary folder
    and moved in whole at the end; an earlier run's results are replaced only with
    ``overwrite``). Returns (work's result, the transaction)."""
    from zenith_astrometry import atomic

    paths = [os.fspath(p) for p in inputs if isinstance(p, str | os.PathLike)]
    _check_stems(paths)
    with atomic.output_folder(out_dir, overwrite=opts.overwrite, owner=owner, inputs=paths,
                              expected_bytes=_expected_bytes(inputs)) as tx:
        value = work(str(tx.path))
    return value, tx


def _relocate(result: CycleResult, tx) -> None:
    """The paths of a result written in a transaction's temporary folder → final paths."""
    def fix(v):
        if isinstance(v, str) and v.startswith(str(tx.path)):
            return tx.final_path(v)
        if isinstance(v, dict):
            return {k: fix(x) for k, x in v.items()}
        if isinstance(v, list):
            return [fix(x) for x in v]
        return v

    result.written = fix(result.written)
    result.outputs = fix(result.outputs)


def write_cycle(result: CycleResult, out_dir, options=None, *, fix_json=None) -> list[str]:
    """Write a solved cycle's outputs into ``out_dir``; returns the files written.

    Per frame ``<stem>.fits`` (a copy of the input with the TAN-SIP WCS of the model —
    refraction and aberration undone —, the ``ZA_`` keywords, ``ZA_STARS`` and ``ZA_TAN``;
    the input is never modified), and with ``sidecars`` ``<stem>.head`` (SCAMP-style TPV)
    and ``<stem>.wcs`` (astrometry.net-style TAN-SIP), with ``star_tables``
    ``stars/<stem>.ecsv`` (the frame's identified stars and everything a re-solve needs,
    :mod:`zenith_astrometry.starcache`); per cycle ``fix.json`` and, with
    ``plots``, ``residuals.png`` and ``fix_per_frame.png``. Every file is written
    atomically; on an error the files of this call are removed again.

    The frames and the plots are written in parallel processes (``options.workers``, as
    :func:`reduce_frames`; forked, so they share the solved cycle without copying it),
    serially for one job, where processes cannot be forked and inside a Dask worker.
    """
    opts = as_options(options) if options is not None else result.options
    with eop_context(opts):
        return _write_cycle(result, out_dir, opts, fix_json)


def _write_cycle(result, out_dir, opts, fix_json) -> list[str]:
    from zenith_astrometry import atomic

    fix_json = opts.fix_json if fix_json is None else fix_json
    out_dir = os.path.abspath(out_dir)
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise InputError(f"the output {out_dir} exists and is not a folder")
    _check_stems([f.name for f in result.frames]
                 + ([fs.path for fs, _ in result.left_out] if opts.star_tables else []))
    os.makedirs(out_dir, exist_ok=True)
    written = []
    outputs = {"sidecars": {}}
    # the plots (two jobs: the fit's, the check-plots) and, once they are done, the
    # deliverables (the report embeds the plots), written beside the frames' copies
    from zenith_astrometry.plots import CYCLE_PLOT_PARTS

    jobs = ([("plots", part) for part in CYCLE_PLOT_PARTS] if opts.plots else []) + \
        [("frame", j) for j in range(len(result.frames))]
    then = ("deliverables", None) if fix_json else None
    deliverables = []
    try:
        for kind, j, got in _run_write_jobs(result, out_dir, opts, jobs, fix_json, then):
            written.extend(got["written"])
            deliverables.extend(got.get("deliverables", ()))
            if kind == "frame":
                fr = result.frames[j]
                if got.get("out") is not None:
                    outputs[fr.key] = got["out"]
                if got.get("sidecars"):
                    outputs["sidecars"][fr.key] = got["sidecars"]
                if got.get("sip") is not None:
                    fr.__dict__["sip"] = got["sip"]   # the cached TAN-SIP of the worker
        if opts.star_tables and result.left_out:
            from zenith_astrometry import starcache

            for i, (fs, why) in enumerate(result.left_out):
                # marked, with the reason: resolve reconsiders them under its own options
                written.append(starcache.write_frame_table(
                    fs, out_dir, opts, position=len(result.frames) + i, left_out=why))
        result.outputs = {fr.key: outputs[fr.key] for fr in result.frames if fr.key in outputs}
        result.outputs["sidecars"] = {fr.key: outputs["sidecars"][fr.key]
                                      for fr in result.frames if fr.key in outputs["sidecars"]}
        if fix_json:
            path = os.path.join(out_dir, "fix.json")
            doc = outputs_document(result)
            atomic.write_json(path, doc)
            written.append(path)
        written.extend(deliverables)
    except BaseException:
        for p in written + deliverables:      # no half-written cycle
            if os.path.exists(p):
                os.unlink(p)
        raise
    result.written = list(written)
    return written


#: (result, out_dir, options, fix_json) of the write jobs, for forked workers (:func:`_write_job`)
_WRITE_STATE: tuple | None = None


def _run_write_jobs(result, out_dir, opts, jobs, fix_json=False, then=None):
    """Yield (kind, index, {"written", ...}) of every write job, in the jobs' order, then of
    ``then``, a job started once every ``"plots"`` job is done (the deliverables); in forked
    worker processes where that pays (see :func:`write_cycle`). Jobs are handed out one per
    free worker, in order, ``then`` first as soon as it may start: it never waits behind the
    frames' copies."""
    global _WRITE_STATE
    import multiprocessing as mp

    from tqdm.auto import tqdm

    everything = list(jobs) + ([then] if then is not None else [])
    workers = max(1, min(int(opts.workers or (os.cpu_count() or 1)), len(everything)))
    bar = dict(desc="write", unit="file", file=sys.stderr, disable=not opts.progress,
               total=len(everything), leave=False)
    _WRITE_STATE = (result, out_dir, opts, fix_json)
    try:
        if workers > 1 and "fork" in mp.get_all_start_methods() and not _in_dask_worker():
            got = _write_in_workers(jobs, then, workers, bar)
            yield from ((kind, j, got[(kind, j)]) for kind, j in everything)
        else:
            first = [job for job in jobs if job[0] == "plots"]
            rest = [job for job in jobs if job[0] != "plots"]
            order = first + ([then] if then is not None else []) + rest
            got = {job: _write_job(job) for job in tqdm(order, **bar)}
            yield from ((kind, j, got[(kind, j)]) for kind, j in everything)
    finally:
        _WRITE_STATE = None


def _write_in_workers(jobs, then, workers, bar) -> dict:
    """The write jobs in ``workers`` forked processes: job -> its record. On a failure the
    files of the jobs already done are removed and the error raised."""
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    from tqdm.auto import tqdm

    pending = list(jobs)
    plots = {job for job in jobs if job[0] == "plots"}
    running, got = {}, {}
    with tqdm(**bar) as progress, ProcessPoolExecutor(
            max_workers=workers, mp_context=mp.get_context("fork"),
            initializer=worker_init) as ex:
        try:
            while pending or running or (then is not None and then not in got):
                while len(running) < workers:
                    if then is not None and then not in got and \
                            then not in running.values() and plots <= got.keys():
                        job = then
                    elif pending:
                        job = pending.pop(0)
                    else:
                        break
                    running[ex.submit(_write_job, job)] = job
                finished, _ = wait(running, return_when=FIRST_COMPLETED)
                for fut in finished:
                    got[running.pop(fut)] = fut.result()
                    progress.update(1)
        except BaseException:
            for fut in running:
                fut.cancel()
            ex.shutdown(wait=True)
            # what the other workers finished is removed with the rest
            for fut in running:
                if fut.done() and not fut.cancelled() and fut.exception() is None:
                    got[running[fut]] = fut.result()
            for rec in got.values():
                for p in rec["written"] + rec.get("deliverables", []):
                    if os.path.exists(p):
                        os.unlink(p)
            raise
    return got


#: the files each plot job writes (its own clean-up on a failure)
_PLOT_FILES = {"fit": ("residuals.png", "fix_per_frame.png"), "quality": ()}


def _write_job(job) -> dict:
    """One write job (a part of the plots, the deliverables, or frame ``j``'s annotated
    copy and sidecars); the files it wrote are removed again when it fails."""
    kind, j = job
    result, out_dir, opts, _fix_json = _WRITE_STATE
    if kind in ("plots", "deliverables"):
        def mine(n):
            if kind == "deliverables":
                return n in DELIVERABLES
            if j == "quality":
                return n.startswith("quality_") and n.endswith(".png")
            return n in _PLOT_FILES[j]

        before = {n for n in os.listdir(out_dir) if mine(n)}
        try:
            if kind == "plots":
                from zenith_astrometry.plots import plot_cycle

                return {"written": plot_cycle(result.solution, out_dir, result.tan, part=j)}
            # the deliverables read the cycle's document, not the list of its outputs
            # (which the frames' jobs are still writing)
            return {"written": [],
                    "deliverables": write_deliverables(result, out_dir, result.document())}
        except BaseException:
            for n in os.listdir(out_dir):
                if mine(n) and n not in before:
                    os.unlink(os.path.join(out_dir, n))
            raise
    written = []
    try:
        return _write_frame(result.frames[j], result, out_dir, opts, written)
    except BaseException:
        for p in written:
            if os.path.exists(p):
                os.unlink(p)
        raise


def _write_frame(fr, result, out_dir, opts, written) -> dict:
    """Frame ``fr``'s annotated copy and (with ``sidecars``) its ``.head``/``.wcs``; the
    paths are appended to ``written`` as they are written."""
    from zenith_astrometry import annotate
    from zenith_astrometry import sidecars as sc

    fs = fr.prepared
    fd = fs.frame
    stem = output_stem(fs.path)
    got = {"out": None, "sip": None, "sidecars": None}
    if opts.annotated:
        target = os.path.join(out_dir, stem + ".fits")
        src = fs.path if (os.path.exists(fs.path) and _is_fits_path(fs.path)) else None
        data = header = None
        if src is None:
            if fd.data is None or fd.data.size == 0:
                raise InputError(f"{fs.path}: the pixel data were dropped; cannot annotate")
            data, header = fd.data, fd.header
        annotate.annotate_frame(src, target, result.solution, fr.key, tan=result.tan,
                                site=fd.site, time=fd.time, sip_order=opts.sip_order,
                                provenance=result.provenance, data=data, header=header,
                                refraction=fr.refraction, approx=fr.sip, frame=fd,
                                refraction_source=fs.refraction_source,
                                decision=(fs.identification or {}).get("decision"))
        written.append(target)
        got["out"] = target
    if opts.star_tables:
        from zenith_astrometry import starcache

        position = result.frames.index(fr)
        path = os.path.join(out_dir, starcache.FOLDER, stem + ".ecsv")
        if tuple(result.prewritten.get(fs.key, ())) == (path, position) and \
                os.path.isfile(path):
            written.append(path)       # written while the cycle was solved, still right
        else:
            written.append(starcache.write_frame_table(fs, out_dir, opts, position=position))
    if opts.sidecars:
        h, w = fr.model.height, fr.model.width
        tpv = sc.tpv_header(fr.model, fr.frame_state, order=opts.tpv_order,
                            site=fd.site, time=fd.time, refraction=fr.refraction)
        head = os.path.join(out_dir, stem + ".head")
        sc.write_scamp_head(head, tpv, image_shape=(h, w))
        written.append(head)
        wcsf = os.path.join(out_dir, stem + ".wcs")
        sc.write_anet_wcs(wcsf, fr.sip.header, fr.sip.max_error_px, image_shape=(h, w))
        written.append(wcsf)
        got["sidecars"] = {"head": head, "wcs": wcsf, "tpv_max_error_px": tpv.max_error_px,
                           "tpv_rms_error_px": tpv.rms_error_px,
                           "sip_max_error_px": fr.sip.max_error_px}
    if "sip" in fr.__dict__:
        got["sip"] = fr.sip
    got["written"] = list(written)
    return got


#: the per-cycle deliverables :func:`write_deliverables` writes
DELIVERABLES = ("dov.csv", "dov.geojson", "report.html")


def write_deliverables(result: CycleResult, out_dir, doc=None) -> list[str]:
    """A cycle's exchange table ``dov.csv``, ``dov.geojson`` (one row / point) and HTML
    report ``report.html`` (docs/deliverables.md) in ``out_dir``; the cycle is named by its
    mean epoch. Returns the files written."""
    from zenith_astrometry import export, report

    doc = doc if doc is not None else outputs_document(result)
    summ = result.summary()
    reg = result.register_station
    name = reg.name if reg is not None else ""
    cycle = str(summ.get("time_utc") or "cycle")[:19]
    rows = [export.cycle_row(doc, station=name, cycle=cycle, height_m=summ["height_m"])]
    entry = report.CycleEntry(cycle, name or "station", doc, plot_dir=out_dir,
                              reference=None if reg is None else reg.reference())
    return [export.write_exchange_csv(rows, os.path.join(out_dir, "dov.csv")),
            export.write_geojson(rows, os.path.join(out_dir, "dov.geojson")),
            report.write_report(os.path.join(out_dir, "report.html"), [entry],
                                title=f"zenith_astrometry: cycle of {cycle} UTC"
                                + (f" at {name}" if name else ""))]


def outputs_document(result: CycleResult) -> dict:
    """``fix.json``: :meth:`CycleResult.document` with the files written (``outputs``)."""
    doc = result.document()
    doc["outputs"] = {k: v for k, v in result.outputs.items() if k != "sidecars"}
    return doc


def reduce_cycle(frames, out_dir=None, options=None, *, sources=None, one_based=None,
                 write=True) -> CycleResult:
    """The whole chain over a cycle: :func:`reduce_frames`, :func:`solve_cycle` and, with
    ``write`` and ``out_dir``, :func:`write_cycle`.

    Raises
    ------
    InputError : no frames, or an output folder that cannot be used (checked first).
    SolveError : no solvable frame remains (nothing is written).
    """
    opts = as_options(options)
    frames = list(frames)
    if not frames:
        raise InputError("no frames given")

    def work(folder):
        idle = (lambda: warm_writing(opts)) if folder is not None else None
        good, skipped = reduce_frames(frames, opts, sources=sources, one_based=one_based,
                                      when_idle=idle)
        # the star tables need no solution: written beside the cycle's solve
        early = _EarlyTables(good, folder, opts) if folder is not None else None
        try:
            result = solve_cycle(good, opts, skipped=skipped)
        except BaseException:
            if early is not None:
                early.abandon()
            raise
        if folder is not None:
            from zenith_astrometry import atomic

            result.prewritten = early.result()
            atomic.checkpoint("write")
            write_cycle(result, folder, opts)
        return result

    if not (write and out_dir is not None):
        return work(None)
    result, tx = _in_transaction(out_dir, opts, "reduce", frames, work)
    _relocate(result, tx)
    return result


#: (frames, folder, options) of the star tables an :class:`_EarlyTables` process writes
_EARLY_STATE: tuple | None = None


class _EarlyTables:
    """The star tables (``stars/<stem>.ecsv``) of a cycle's frames, written in a forked
    process while this one solves the cycle: the tables need no solution, and the solve
    leaves the other core idle. Each frame's position is its place in ``frames``; a table
    whose frame ends elsewhere (left out of the fit, renamed) is written again by
    :func:`write_cycle`. Nothing is started for one frame, with ``star_tables`` off, one
    worker, where processes cannot be forked and inside a Dask worker."""

    def __init__(self, frames, folder, opts: ChainOptions):
        global _EARLY_STATE
        import multiprocessing as mp

        self.proc = self.conn = None
        workers = opts.workers or (os.cpu_count() or 1)
        if not (opts.star_tables and len(frames) > 1 and workers > 1
                and "fork" in mp.get_all_start_methods() and not _in_dask_worker()):
            return
        ctx = mp.get_context("fork")
        recv, send = ctx.Pipe(duplex=False)
        _EARLY_STATE = (list(frames), folder, opts)
        try:
            self.proc = ctx.Process(target=_early_tables_child, args=(send,), daemon=True)
            self.proc.start()
        finally:
            _EARLY_STATE = None
            send.close()
        self.conn = recv

    def result(self) -> dict:
        """frame key -> (path, position) of the tables written (empty: none, or the process
        failed — then :func:`write_cycle` writes them all)."""
        if self.proc is None:
            return {}
        try:
            got = self.conn.recv()
        except (EOFError, OSError):
            got = None
        self._end()
        if not got or "error" in got:
            log.debug("the star tables beside the solve: %s", (got or {}).get(
                "error", "no report"))
            return {}
        return got["tables"]

    def abandon(self) -> None:
        """Stop the process (the cycle failed): what it wrote goes with the transaction."""
        if self.proc is not None:
            self.proc.terminate()
            self._end()

    def _end(self):
        self.proc.join()
        self.conn.close()
        self.proc = self.conn = None


def _early_tables_child(conn):
    worker_init()
    frames, folder, opts = _EARLY_STATE
    try:
        from zenith_astrometry import starcache

        tables = {}
        for position, fs in enumerate(frames):
            tables[fs.key] = (starcache.write_frame_table(fs, folder, opts, position=position),
                              position)
        conn.send({"tables": tables})
    except BaseException as exc:   # reported; write_cycle writes the tables again
        conn.send({"error": f"{type(exc).__name__}: {exc}"})
    conn.close()


def _frame_records(result: CycleResult) -> list[dict]:
    out = []
    for fr in result.frames:
        rec = {"file": fr.name, "frame": fr.key, "out": result.outputs.get(fr.key),
               "sip_max_error_px": fr.sip.max_error_px}
        rec.update(result.outputs.get("sidecars", {}).get(fr.key, {}))
        rec.update({k: v for k, v in fr.report.items()
                    if k in ("source", "n_detected", "n_matched", "n_excluded", "n_stars",
                             "n_rejected", "rms_px", "lat_deg", "lon_deg", "sigma_lat_arcsec",
                             "sigma_lon_arcsec", "time_utc", "refraction_source")})
        out.append(rec)
    return out


def annotate_frames(frames, out_dir, options=None, *, sources=None, one_based=None,
                    cycle=False) -> dict:
    """Solve frames one by one (``cycle=False``: each its own one-frame solution, the pivot
    held) or jointly as one cycle, and write their annotated copies and sidecars (plus
    ``fix.json`` and the plots for a cycle). A frame that fails is skipped and named.

    Returns the document ``zenith-astrometry annotate --json`` prints: ``out``, ``mode``,
    ``frames`` (one record per written frame), ``skipped``.
    """
    opts = as_options(options)
    frames = list(frames)
    if not frames:
        raise InputError("no frames given")

    def work(folder):
        good, skipped = reduce_frames(frames, opts, sources=sources, one_based=one_based,
                                      when_idle=lambda: warm_writing(opts.but(
                                          plots=opts.plots and cycle, fix_json=cycle)))
        groups = [good] if cycle else [[g] for g in good]
        results = []
        for group in groups:
            if not group:
                continue
            try:
                result = solve_cycle(group, opts)
                write_cycle(result, folder, opts.but(fix_json=cycle,
                                                     plots=opts.plots and cycle,
                                                     star_tables=opts.star_tables and cycle))
            except Exception as exc:  # a frame (group) that fails is skipped, whatever it
                for fs in group:      # raises (an unexpected error marked as such)
                    skipped.append(log_skip(skip_record(fs.path, exc)))
                continue
            skipped.extend(s for s in result.skipped if s not in skipped)
            results.append(result)
        if not results:
            # nothing solved: the transaction is abandoned, the folder stays as it was
            raise _NothingSolved(skipped)
        return results, skipped

    try:
        (results, skipped), tx = _in_transaction(out_dir, opts, "annotate", frames, work)
    except _NothingSolved as exc:
        return {"out": os.path.abspath(out_dir), "mode": "cycle" if cycle else "per-frame",
                "frames": [], "skipped": exc.skipped}
    records = []
    for r in results:
        _relocate(r, tx)
        records.extend(_frame_records(r))
    return {"out": str(tx.final), "mode": "cycle" if cycle else "per-frame",
            "frames": records, "skipped": skipped}


class _NothingSolved(Exception):
    def __init__(self, skipped):
        super().__init__("no frame could be solved")
        self.skipped = skipped
