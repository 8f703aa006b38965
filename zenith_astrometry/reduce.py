"""``zenith-astrometry reduce``: a cycle of frames in, station fix and annotated frames out.

A thin door to the one reduction chain (:mod:`zenith_astrometry.chain`): the instrument
file (with its optional ``[solver]`` and ``[reduce]`` tables) becomes the chain's options,
and :func:`zenith_astrometry.chain.reduce_cycle` does the work — per frame extraction,
identification and apparent places (in parallel processes), one cycle fit, the TAN
comparison, then the annotated frames, their ``.head``/``.wcs`` sidecars, ``fix.json`` and
the plots. A frame that cannot be read, identified or fitted is skipped with a warning and
listed under ``skipped``; nothing is written unless a solvable cycle remains.

Pixel coordinates are 0-based, x = column.
"""

from __future__ import annotations

import logging
import os
import warnings
from dataclasses import dataclass

from zenith_astrometry import chain
from zenith_astrometry.chain import EXCLUDE_FLAGS, MIN_STARS, REDUCE_KEYS, SOLVER_KEYS
from zenith_astrometry.plots import plot_cycle

log = logging.getLogger(__name__)

__all__ = ["EXCLUDE_FLAGS", "MIN_STARS", "REDUCE_KEYS", "SOLVER_KEYS", "ReduceResult",
           "frame_stars", "load_config", "plot_cycle", "reduce_cycle"]


def load_config(path) -> tuple[dict, dict, dict]:
    """Instrument TOML (docs/frames.md) plus our ``[solver]`` and ``[reduce]`` tables.

    Returns (instrument config, solver options, reduce options).
    """
    opts = chain.ChainOptions.from_config(path)          # validates every table
    raw = chain._read_toml(path)
    return opts.instrument, dict(raw.get("solver", {})), dict(raw.get("reduce", {}))


@dataclass
class ReduceResult:
    """What :func:`reduce_cycle` did: the fix.json document, the solution, the files."""

    doc: dict
    solution: object
    tan: object
    written: list
    skipped: list
    cycle: object = None


def frame_stars(path, cfg=None, *, key=None, catalog=None, **kwargs):
    """Deprecated alias of :func:`zenith_astrometry.chain.reduce_frame` (one release)."""
    warnings.warn("reduce.frame_stars is deprecated: use chain.reduce_frame",
                  DeprecationWarning, stacklevel=2)
    opts = chain.ChainOptions.from_config(cfg, catalog=catalog, **kwargs)
    return chain.reduce_frame(path, opts, key=key)


def reduce_cycle(paths, out_dir, config=None, *, catalog=None, progress=True,
                 write=True, workers=None, overwrite=False, options=None,
                 inputs=None, priors=None, prior_scale=None, eop=None) -> ReduceResult:
    """Reduce a cycle of frames through the one chain.

    Parameters
    ----------
    paths : frame files (FITS, PNG, TIFF) of one cycle.
    out_dir : folder for the annotated frames, sidecars, plots and ``fix.json``.
    config : instrument TOML path or dict (docs/frames.md) with optional ``[solver]`` and
        ``[reduce]`` tables (docs/cli.md, section reduce).
    catalog : catalogue-star Table to use instead of the store (e.g. a simulator's field).
    workers : processes for the per-frame work (default: one per core).
    overwrite : replace an earlier run's results in ``out_dir`` (refused otherwise).
    options : ready :class:`~zenith_astrometry.chain.ChainOptions` (instead of ``config``).
    inputs : :class:`zenith_astrometry.ancillary.FrameInputs` (station register, GNSS event
        log, tilt series; docs/deliverables.md), applied to every frame as it is read.
    priors, prior_scale : the instrument's calibration from earlier cycles as priors (a
        prior file or fix; :class:`~zenith_astrometry.chain.ChainOptions`).
    eop : a user's IERS Earth-orientation file (``--eop``; ``ChainOptions.eop``).

    Raises
    ------
    SolveError
        No solvable cycle remains (nothing is written).
    """
    opts = options or chain.ChainOptions.from_config(config, catalog=catalog,
                                                     progress=progress, workers=workers,
                                                     overwrite=overwrite, inputs=inputs,
                                                     priors=priors, prior_scale=prior_scale,
                                                     eop=eop)
    paths = [os.fspath(p) for p in paths]
    res = chain.reduce_cycle(paths, out_dir if write else None, opts, write=write)
    doc = chain.outputs_document(res) if write else res.document()
    return ReduceResult(doc=doc, solution=res.solution, tan=res.tan, written=res.written,
                        skipped=res.skipped, cycle=res)
