"""Source lists from other tools → our detections table (``docs/architecture.md``).

Supported inputs:

* SExtractor catalogues, ``FITS_LDAC`` (the ``LDAC_OBJECTS`` table) and ``ASCII_HEAD``
  (``# n NAME description [unit]`` header lines). Positions ``XWIN_IMAGE``/``YWIN_IMAGE``
  when present, else ``X_IMAGE``/``Y_IMAGE`` (or ``XPEAK_IMAGE``/``YPEAK_IMAGE``);
  uncertainties ``ERRX2WIN_IMAGE``/``ERRY2WIN_IMAGE`` (variances, px²) or ``ERRX2_IMAGE``/
  ``ERRY2_IMAGE``; flux ``FLUX_AUTO``, ``FLUX_ISO``, ``FLUX_APER`` (first) or ``FLUX_BEST``
  with their ``FLUXERR_*``; ``FWHM_IMAGE``; ``FLAGS`` mapped to :data:`~zenith_astrometry.
  extraction.FLAGS` (1, 2 → blended; 4 → saturated; 8, 16 → edge); ``A_IMAGE``/``B_IMAGE``
  for the elongated flag.
* astrometry.net ``.axy`` and ``.xyls`` (``X``, ``Y``, optional ``FLUX``, ``BACKGROUND``) and
  ``.corr`` (``field_x``, ``field_y``; the matched reference star ``index_ra``,
  ``index_dec`` are kept as ``ra``, ``dec``, and ``index_id``/``field_id`` too).

Both tools write **1-based FITS pixels** (the centre of the first pixel is (1, 1)); they are
converted to our 0-based convention (the centre of the first pixel at (0, 0)) by
``x = X − 1``, ``y = Y − 1``. Columns a tool does not provide are NaN (``sigma_x``,
``sigma_y``, ``snr``, ``fwhm``); ``meta["sigma_known"]`` says whether uncertainties came
with the file.
"""

from __future__ import annotations

import os

import numpy as np
from astropy.io import fits
from astropy.table import Table

from zenith_astrometry.exceptions import InputError
from zenith_astrometry.extraction import ELONGATED_RATIO, FLAGS

__all__ = ["detections_from_table", "read_astrometry_net", "read_sextractor", "read_sources"]

#: offset from 1-based FITS pixel coordinates to ours
FITS_TO_ZERO_BASED = -1.0


def _col(t, *names):
    low = {c.lower(): c for c in t.colnames}
    for n in names:
        if n.lower() in low:
            return low[n.lower()]
    return None


def _arr(t, name, n):
    if name is None:
        return np.full(n, np.nan)
    v = np.asarray(t[name], dtype=float)
    if v.ndim > 1:  # vector column (e.g. FLUX_APER): first element
        v = v[:, 0]
    return v


def _validated(t, where, positions, measures=(), flags=(), labels=()):
    """The columns of another tool's source list that we use, checked by the one
    validation layer (:func:`zenith_astrometry.validate.star_table`): positions numbers,
    finite, in pixels (no unit or ``pix``); measurements numbers (missing ones NaN); flag
    bits whole numbers; no row repeating another's position (a star counted twice shrinks
    the σ); one line naming the file, the column and the row otherwise. A vector column
    (``FLUX_APER``) gives its first element; a vector position is refused."""
    from zenith_astrometry import validate

    sub = Table()
    spec = {}
    for names, kind in ((positions, "pixel"), (measures, "measure"), (flags, "integer"),
                        (labels, "label")):
        for c in names:
            if c is None or c in spec:
                continue
            col = t[c]
            if getattr(col, "ndim", 1) > 1:
                if kind == "pixel":
                    raise InputError(f"{where}: column {c!r} holds vectors of "
                                     f"{col.shape[1:]}, not one position per row")
                col = col[:, 0] if col.shape[1:] and col.shape[1] else col
            sub[c] = col
            spec[c] = (kind, kind == "pixel")
    return validate.star_table(sub, where, spec, key=tuple(positions), what="source list")


def _read_fits_table(h):
    """A FITS table HDU as an astropy Table with its units (TUNIT) kept."""
    import warnings

    from astropy.units import UnitsWarning

    with warnings.catch_warnings():
        # other tools' units ('pixels', 'degrees', 'count'): checked where they matter
        warnings.simplefilter("ignore", UnitsWarning)
        return Table.read(h, mask_invalid=False)


def _finish(x, y, sx, sy, flux, snr, fwhm, flags, meta, extra=None):
    t = Table({"x": x + FITS_TO_ZERO_BASED, "y": y + FITS_TO_ZERO_BASED, "sigma_x": sx,
               "sigma_y": sy, "flux": flux, "snr": snr, "fwhm": fwhm,
               "flags": np.asarray(flags, dtype=np.int32)}, meta=meta)
    for k, v in (extra or {}).items():
        t[k] = v
    if np.all(np.isfinite(t["flux"])):
        order = np.argsort(-t["flux"], kind="stable")
        t = t[order]
    return t


def _sextractor_table(t, path):
    n = len(t)
    cx = _col(t, "XWIN_IMAGE", "X_IMAGE", "XPEAK_IMAGE")
    cy = _col(t, "YWIN_IMAGE", "Y_IMAGE", "YPEAK_IMAGE")
    if cx is None or cy is None:
        raise InputError(f"{path}: SExtractor catalogue without X_IMAGE/Y_IMAGE "
                         "(or XWIN_IMAGE/YWIN_IMAGE) columns")
    win = cx.upper().startswith("XWIN")
    ex2 = _col(t, "ERRX2WIN_IMAGE" if win else "ERRX2_IMAGE", "ERRX2WIN_IMAGE", "ERRX2_IMAGE")
    ey2 = _col(t, "ERRY2WIN_IMAGE" if win else "ERRY2_IMAGE", "ERRY2WIN_IMAGE", "ERRY2_IMAGE")
    fcols = [_col(t, c) for c in ("FLUX_AUTO", "FLUX_ISO", "FLUX_APER", "FLUX_BEST",
                                  "FLUX_PSF")]
    fcols += [_col(t, c.replace("FLUX_", "FLUXERR_")) for c in fcols if c]
    t = _validated(t, path, (cx, cy),
                   measures=[ex2, ey2, *fcols, _col(t, "FWHM_IMAGE"), _col(t, "A_IMAGE"),
                             _col(t, "B_IMAGE")],
                   flags=[_col(t, "FLAGS")], labels=[_col(t, "NUMBER")])
    n = len(t)
    sx = np.sqrt(_arr(t, ex2, n))
    sy = np.sqrt(_arr(t, ey2, n))
    fname = None
    for cand in ("FLUX_AUTO", "FLUX_ISO", "FLUX_APER", "FLUX_BEST", "FLUX_PSF"):
        if _col(t, cand):
            fname = cand
            break
    flux = _arr(t, _col(t, fname) if fname else None, n)
    ferr = _arr(t, _col(t, fname.replace("FLUX_", "FLUXERR_")) if fname else None, n)
    with np.errstate(divide="ignore", invalid="ignore"):
        snr = flux / ferr
    fwhm = _arr(t, _col(t, "FWHM_IMAGE"), n)
    sflags = np.asarray(t[_col(t, "FLAGS")], dtype=np.int64) if _col(t, "FLAGS") else \
        np.zeros(n, dtype=np.int64)
    flags = np.zeros(n, dtype=np.int32)
    flags[(sflags & 3) != 0] |= FLAGS["blended"]
    flags[(sflags & 4) != 0] |= FLAGS["saturated"]
    flags[(sflags & 24) != 0] |= FLAGS["edge"]
    ca, cb = _col(t, "A_IMAGE"), _col(t, "B_IMAGE")
    extra = {}
    if ca and cb:
        with np.errstate(divide="ignore", invalid="ignore"):
            el = _arr(t, ca, n) / _arr(t, cb, n)
        flags[np.nan_to_num(el, nan=1.0) > ELONGATED_RATIO] |= FLAGS["elongated"]
        # the PSF axes and their ratio, as our extraction gives them (identify uses the
        # elongation to tell trails from stars)
        extra.update(a=_arr(t, ca, n), b=_arr(t, cb, n), elongation=el)
    meta = {"source": "sextractor", "path": os.fspath(path), "position_columns": [cx, cy],
            "sigma_known": bool(ex2 and ey2)}
    if _col(t, "NUMBER"):
        extra["number"] = np.asarray(t[_col(t, "NUMBER")])
    return _finish(_arr(t, cx, n), _arr(t, cy, n), sx, sy, flux, snr, fwhm, flags, meta,
                   extra)


#: keywords that tell the image HDUs of one file apart (compared where both headers have them)
_HDU_KEYS = ("EXTNAME", "EXTVER", "CCDNAME", "CCDNUM", "CCD_ID", "DETSEC", "IMAGEID",
             "DETECTOR")


def _imhead(hdul, k):
    """The image header SExtractor stored before the LDAC_OBJECTS table at index k."""
    if k < 1 or hdul[k - 1].name != "LDAC_IMHEAD":
        return None
    try:
        card = hdul[k - 1].data[0][0]
        text = card if isinstance(card, str) else "".join(np.asarray(card).astype(str))
        return fits.Header.fromstring(text)
    except Exception:
        return None


def _describe(hdul, k):
    head = _imhead(hdul, k)
    bits = []
    if head is not None:
        for key in _HDU_KEYS:
            if key in head:
                bits.append(f"{key}={head[key]}")
        if "NAXIS1" in head and "NAXIS2" in head:
            bits.append(f"{head['NAXIS1']}×{head['NAXIS2']}")
    return f"HDU {k} {hdul[k].name}" + (f" ({', '.join(bits)})" if bits else "")


def _belongs(head, image_header):
    """Whether an LDAC_IMHEAD header describes the frame's image HDU: every identifying
    keyword both have agrees, at least one is shared, and the image size agrees."""
    if head is None:
        return False
    shared = [k for k in _HDU_KEYS if k in head and k in image_header]
    if not shared:
        return False
    if any(str(head[k]).strip() != str(image_header[k]).strip() for k in shared):
        return False
    for k in ("NAXIS1", "NAXIS2"):
        if k in head and k in image_header and int(head[k]) != int(image_header[k]):
            return False
    return True


def _select_table(hdul, path, hdu, image_header):
    """The catalogue table of a FITS source list: ``hdu`` (index or EXTNAME) if given; the
    only LDAC_OBJECTS (or the only table); the LDAC_OBJECTS whose LDAC_IMHEAD belongs to
    the frame's image HDU; else InputError listing the tables."""
    if hdu is not None:
        try:
            h = hdul[int(hdu)] if str(hdu).lstrip("-").isdigit() else hdul[str(hdu)]
        except (KeyError, IndexError):
            raise InputError(f"{path}: no HDU {hdu!r} (--sources-hdu)") from None
        if not isinstance(h, fits.BinTableHDU):
            raise InputError(f"{path}: HDU {hdu!r} is not a table (--sources-hdu)")
        return h
    ldac = [k for k, h in enumerate(hdul) if h.name == "LDAC_OBJECTS"]
    if len(ldac) == 1:
        return hdul[ldac[0]]
    if len(ldac) > 1:
        if image_header is not None:
            own = [k for k in ldac if _belongs(_imhead(hdul, k), image_header)]
            if len(own) == 1:
                return hdul[own[0]]
        listing = "; ".join(_describe(hdul, k) for k in ldac)
        raise InputError(f"{path}: {len(ldac)} catalogue tables and none is known to belong "
                         f"to the frame's image HDU ({listing}): pick one with "
                         "--sources-hdu N")
    tables = [k for k, h in enumerate(hdul) if isinstance(h, fits.BinTableHDU)]
    if not tables:
        raise InputError(f"{path}: no LDAC_OBJECTS (or any) table")
    if len(tables) > 1:
        listing = "; ".join(f"HDU {k} {hdul[k].name or '(no name)'}" for k in tables)
        raise InputError(f"{path}: {len(tables)} tables ({listing}): pick one with "
                         "--sources-hdu N")
    return hdul[tables[0]]


def read_sextractor(path, hdu=None, image_header=None) -> Table:
    """Read a SExtractor FITS_LDAC or ASCII_HEAD catalogue (1-based → 0-based pixels).

    A FITS_LDAC file with several catalogue tables (one per image extension) gives the one
    whose ``LDAC_IMHEAD`` belongs to ``image_header`` (the frame's image HDU: EXTNAME,
    EXTVER, CCDNAME, … and the image size agree), or ``hdu`` (index or EXTNAME) picks one;
    otherwise :class:`InputError` lists the tables.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputError(f"source file {path} does not exist")
    with open(path, "rb") as fh:
        head = fh.read(80)
    if head.startswith(b"SIMPLE"):
        try:
            with fits.open(path) as hdul:
                t = _read_fits_table(_select_table(hdul, path, hdu, image_header))
        except (OSError, ValueError, TypeError, KeyError, IndexError) as exc:
            from zenith_astrometry.validate import first_line

            raise InputError(f"{path}: not a readable FITS source list "
                             f"({first_line(exc)})") from None
    else:
        if hdu is not None:
            raise InputError(f"{path}: --sources-hdu applies to FITS source lists only")
        try:
            t = Table.read(path, format="ascii.sextractor")
        except Exception as exc:
            from zenith_astrometry.validate import first_line

            raise InputError(f"{path}: not a SExtractor ASCII_HEAD catalogue "
                             f"({first_line(exc)})") from None
    return _sextractor_table(t, path)


def read_astrometry_net(path) -> Table:
    """Read an astrometry.net ``.axy``/``.xyls`` or ``.corr`` file (1-based → 0-based)."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputError(f"source file {path} does not exist")
    import warnings

    from astropy.units import UnitsWarning

    try:
        with warnings.catch_warnings():
            # astrometry.net writes units such as 'pixels' and 'degrees'
            warnings.simplefilter("ignore", UnitsWarning)
            with fits.open(path) as hdul:
                tabs = [h for h in hdul if isinstance(h, fits.BinTableHDU)]
                if not tabs:
                    raise InputError(f"{path}: no table extension")
                t = _read_fits_table(tabs[0])
    except (OSError, ValueError, TypeError, KeyError, IndexError) as exc:
        from zenith_astrometry.validate import first_line

        raise InputError(f"{path}: not a FITS file ({first_line(exc)})") from None
    cx = _col(t, "field_x", "X")
    cy = _col(t, "field_y", "Y")
    if cx is None or cy is None:
        raise InputError(f"{path}: no X/Y (or field_x/field_y) columns")
    t = _validated(t, path, (cx, cy), measures=[_col(t, "FLUX"), _col(t, "BACKGROUND")],
                   labels=[_col(t, c) for c in ("index_ra", "index_dec", "index_id",
                                                "field_id", "match_weight")])
    n = len(t)
    flux = _arr(t, _col(t, "FLUX"), n)
    extra = {}
    corr = cx.lower() == "field_x"
    if corr:
        for ours, theirs in (("ra", "index_ra"), ("dec", "index_dec"),
                             ("index_id", "index_id"), ("field_id", "field_id"),
                             ("match_weight", "match_weight")):
            c = _col(t, theirs)
            if c:
                extra[ours] = np.asarray(t[c])
    meta = {"source": "astrometry.net " + ("corr" if corr else "xylist"),
            "path": path, "position_columns": [cx, cy], "sigma_known": False}
    nan = np.full(n, np.nan)
    return _finish(_arr(t, cx, n), _arr(t, cy, n), nan, nan.copy(), flux, nan.copy(),
                   nan.copy(), np.zeros(n), meta, extra)


def read_sources(path, format=None, hdu=None, image_header=None) -> Table:
    """Read a source list, detecting its kind from the extension and content.

    Parameters
    ----------
    path : str or path-like
    format : {'sextractor', 'astrometry.net'}, optional
        Force the reader.
    hdu : int or str, optional
        The FITS table to read (``--sources-hdu``), for a file with several.
    image_header : astropy Header, optional
        The frame's image HDU header: picks its catalogue table in a multi-extension
        FITS_LDAC file (:func:`read_sextractor`).

    Returns
    -------
    astropy.table.Table
        Detections with 0-based pixel coordinates (x = column).
    """
    path = os.fspath(path)
    if format == "sextractor":
        return read_sextractor(path, hdu=hdu, image_header=image_header)
    if format in ("astrometry.net", "astrometry_net", "axy", "xyls", "corr"):
        return read_astrometry_net(path)
    if format is not None:
        raise InputError(f"unknown source-list format {format!r}")
    if not os.path.exists(path):
        raise InputError(f"source file {path} does not exist")
    low = path.lower()
    if low.endswith((".axy", ".xyls", ".xy", ".corr", ".rdls")):
        return read_astrometry_net(path)
    with open(path, "rb") as fh:
        head = fh.read(80)
    if not head.startswith(b"SIMPLE"):
        return read_sextractor(path)
    with fits.open(path) as hdul:
        names = [h.name for h in hdul]
        cols = []
        for h in hdul:
            if isinstance(h, fits.BinTableHDU):
                cols = [c.lower() for c in h.columns.names]
                break
    if "LDAC_OBJECTS" in names or any(c.endswith("_image") for c in cols):
        return read_sextractor(path, hdu=hdu, image_header=image_header)
    return read_astrometry_net(path)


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
    try:
        t = Table(table, copy=False)
    except (TypeError, ValueError) as exc:
        raise InputError(f"the source table is not a table ({exc})") from None
    for col in ("x", "y"):
        if col not in t.colnames:
            raise InputError(f"the source table has no column {col!r}")
    where = t.meta.get("path") or "the source table"
    # the one validation layer: types, units, finite positions, flag bits, duplicates
    t = _validated(t, where, ("x", "y"),
                   measures=[c for c in ("flux", "fluxerr", "snr", "sigma_x", "sigma_y",
                                         "x2", "y2", "a", "b", "fwhm") if c in t.colnames],
                   flags=[c for c in ("flags", "flag", "FLAGS") if c in t.colnames])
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
