"""The stage contract: the small API every pipeline adapter calls (docs/stage.md).

An adapter (the BANZAI stage, ``zenith-astrometry annotate``, the Dask campaign) hands a
frame in, and optionally a source table, and gets identified stars, the camera model and its
WCS, the ``ZA_`` keywords and a report back — for one frame (:func:`solve_frame`) or for a
whole turntable cycle (:func:`solve_cycle`). The stage holds no science of its own: these
functions only turn keyword arguments into :class:`~zenith_astrometry.chain.ChainOptions`
and call the one reduction chain (:mod:`zenith_astrometry.chain`), exactly as ``reduce``
does.

A frame may be given as a path (FITS, PNG, TIFF), a :class:`~zenith_astrometry.frames.
FrameData`, a ``(data, header)`` pair, an astropy ``CCDData``, an ``HDUList`` (its first
image HDU) or an image HDU. A source table may be given as a file (SExtractor FITS_LDAC /
ASCII_HEAD, astrometry.net ``.axy``/``.xyls``/``.corr``: read by :mod:`~zenith_astrometry.
interop`), or as an in-memory table with ``x``, ``y`` (state ``one_based=True`` for FITS
pixels, e.g. BANZAI's ``CAT``).

Pixel coordinates are 0-based everywhere in this API, x the column, the centre of the first
pixel at (0, 0); 1-based inputs are converted on entry. World coordinates are ICRS degrees,
with the normal refraction and aberration of the apparent places undone. Errors are
:class:`~zenith_astrometry.exceptions.ZenithError` subclasses with one clear sentence.
"""

from __future__ import annotations

import logging
import os

from zenith_astrometry import chain
from zenith_astrometry.annotate import frame_keywords
from zenith_astrometry.chain import CycleResult, FrameResult
from zenith_astrometry.chain import FrameStars as PreparedFrame
from zenith_astrometry.exceptions import InputError
from zenith_astrometry.interop import detections_from_table

log = logging.getLogger(__name__)

__all__ = [
    "CycleResult",
    "FrameResult",
    "PreparedFrame",
    "as_frame",
    "detections_from_table",
    "frame_keywords",
    "options",
    "prepare_frame",
    "solve_cycle",
    "solve_frame",
    "write_cycle",
]


def options(*, instrument=None, radec=None, scale_arcsec=None, extract_options=None,
            identify_options=None, solver_options=None, sip_order=3, compare_tan=True,
            **extra) -> chain.ChainOptions:
    """The chain options of the stage's keyword arguments (see :func:`prepare_frame`)."""
    opts = chain.ChainOptions.from_config(instrument, radec=radec, scale_arcsec=scale_arcsec,
                                          extract=dict(extract_options or {}),
                                          identify=dict(identify_options or {}),
                                          solver=dict(solver_options or {}),
                                          sip_order=int(sip_order), tan=bool(compare_tan),
                                          **extra)
    return opts


def as_frame(frame, header=None, *, instrument=None, name=None, **overrides):
    """Any supported frame → :class:`~zenith_astrometry.frames.FrameData` (the chain's
    :func:`~zenith_astrometry.chain.load_frame`: one header reader for files and arrays)."""
    return chain.load_frame(frame, options(instrument=instrument), header=header, name=name,
                            **overrides)


def prepare_frame(frame, *, header=None, sources=None, one_based=None, instrument=None,
                  name=None, radec=None, scale_arcsec=None, extract_options=None,
                  identify_options=None, keep_data=True, **overrides) -> PreparedFrame:
    """Read a frame, extract (or take) its stars, identify them, compute their apparent
    places: the chain's :func:`~zenith_astrometry.chain.reduce_frame`.

    Parameters
    ----------
    frame, header, instrument, name, **overrides : the frame (see :func:`as_frame`).
    sources : a source file (SExtractor, astrometry.net) or an in-memory table; None
        extracts with :func:`zenith_astrometry.extraction.extract`.
    one_based : for an in-memory ``sources`` table: True for FITS (1-based) pixels.
    radec : (ra, dec) ICRS deg, an approximate field centre for identification.
    scale_arcsec : approximate plate scale (arcsec/px).
    extract_options, identify_options : keyword arguments of ``extraction.extract`` and
        ``identify.identify_frame``.
    keep_data : keep the pixel array (False for campaigns: annotation re-reads the file).

    Returns
    -------
    PreparedFrame (:class:`zenith_astrometry.chain.FrameStars`): ``frame``, ``detections``,
    ``identified``, ``stars`` (the solver star table), ``report``, ``shape``.
    """
    opts = options(instrument=instrument, radec=radec, scale_arcsec=scale_arcsec,
                   extract_options=extract_options, identify_options=identify_options)
    return chain.reduce_frame(frame, opts, sources=sources, one_based=one_based, header=header,
                              name=name, keep_data=keep_data, **overrides)


def solve_frame(frame, *, header=None, sources=None, one_based=None, instrument=None,
                name=None, radec=None, scale_arcsec=None, sip_order=3, solver_options=None,
                compare_tan=False, **kwargs) -> FrameResult:
    """Solve one frame on its own (the pivot is held at the sensor centre: one frame cannot
    locate it, and the report says so).

    Parameters are those of :func:`prepare_frame` (a :class:`PreparedFrame` is accepted as
    ``frame``), plus ``sip_order`` (the TAN-SIP order of the written WCS) and
    ``solver_options`` (keyword arguments of :func:`zenith_astrometry.solver.fit_cycle`);
    ``compare_tan`` also runs the TAN comparison fits (off by default for one frame).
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
                compare_tan=True, extract_options=None, identify_options=None,
                keep_data=True, priors=None, prior_scale=None, **overrides) -> CycleResult:
    """Solve a whole turntable cycle (or one frame) with one shared camera model.

    Parameters
    ----------
    frames : list of frames (anything :func:`as_frame` takes) or :class:`PreparedFrame`.
    sources : None, or one source file / table per frame.
    compare_tan : run the standard TAN / TAN-SIP comparison fits and the TAN-based fix.
    header, one_based, instrument, name, radec, scale_arcsec, sip_order, solver_options
        As in :func:`solve_frame` (and the further keyword arguments).
    priors, prior_scale : the instrument's calibration from earlier cycles as priors of the
        fit (a prior file or a fix; :class:`~zenith_astrometry.chain.ChainOptions`,
        docs/solver.md, Priors); the instrument file's ``[reduce]`` ``priors`` otherwise.

    Returns
    -------
    CycleResult (:class:`zenith_astrometry.chain.CycleResult`)
    """
    frames = list(frames)
    if not frames:
        raise InputError("a cycle needs at least one frame")
    if sources is not None and len(sources) != len(frames):
        raise InputError(f"{len(sources)} source tables for {len(frames)} frames")
    opts = options(instrument=instrument, radec=radec, scale_arcsec=scale_arcsec,
                   extract_options=extract_options, identify_options=identify_options,
                   solver_options=solver_options, sip_order=sip_order,
                   compare_tan=compare_tan,
                   **{k: v for k, v in (("priors", priors), ("prior_scale", prior_scale))
                      if v is not None})
    prepared, skipped = [], []
    one = len(frames) == 1
    for i, f in enumerate(frames):
        if isinstance(f, PreparedFrame):
            prepared.append(f)
            continue
        try:
            prepared.append(chain.reduce_frame(
                f, opts, sources=None if sources is None else sources[i],
                one_based=one_based, header=header if one else None,
                name=name if one else None, keep_data=keep_data, **overrides))
        except Exception as exc:  # one bad frame of a cycle is skipped
            if one:
                raise
            # named in the result's ``skipped`` (an unexpected error as such, its
            # traceback logged at DEBUG), as the command line's reduce does
            label = f if isinstance(f, str | os.PathLike) else \
                getattr(f, "path", None) or f"frame {i}"
            skipped.append(chain.log_skip(chain.skip_record(label, exc)))
    return chain.solve_cycle(prepared, opts, skipped=skipped)


def write_cycle(result: CycleResult, out_dir: str, *, skipped=None, tpv_order=3,
                fix_json=True, sidecars=True) -> list[dict]:
    """Write the annotated frames, their sidecars and ``fix.json`` of a cycle (the chain's
    :func:`~zenith_astrometry.chain.write_cycle`).

    Returns
    -------
    list of dict, one per frame: ``file``, ``out``, ``head``, ``wcs``, their approximation
    errors and the frame report.
    """
    if skipped:
        result.skipped = list(result.skipped) + [s for s in skipped
                                                 if s not in result.skipped]
    opts = result.options.but(tpv_order=int(tpv_order), sidecars=bool(sidecars),
                              fix_json=bool(fix_json), plots=bool(fix_json) and
                              result.options.plots)
    chain.write_cycle(result, out_dir, opts)
    return chain._frame_records(result)
