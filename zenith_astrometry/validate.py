"""The one validation layer: paths, names, frame headers, star tables, manifests, duplicates.

Every check here either passes the value on (converted where a unit says how), warns
(:class:`~zenith_astrometry.exceptions.ZenithWarning`) where a value is legal but unusual,
or raises an :class:`~zenith_astrometry.exceptions.InputError` whose message is one line
naming the file, the keyword or column and what is wrong. Callers never see a traceback of
a library for a bad input. The table of cases and behaviours is docs/reliability.md.

Confinement
    :func:`inside` resolves a path read from a file (a manifest, a store index) and refuses
    it unless it lies inside the folder it belongs to (no ``..``, no absolute paths, no
    symbolic link leading out). :func:`safe_name` turns a cycle or station name into one
    harmless folder-name component.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import warnings
from pathlib import Path

import numpy as np

from zenith_astrometry.exceptions import InputError, ZenithWarning

__all__ = [
    "DETECTION_COLUMNS",
    "HEADER_RANGES",
    "MAX_PIXELS",
    "SOLVER_COLUMNS",
    "ConfinementError",
    "check_geocentric",
    "check_number",
    "check_time",
    "content_digest",
    "duplicate_groups",
    "duplicate_keywords",
    "first_line",
    "fits_images",
    "inside",
    "safe_name",
    "star_table",
    "unique_frames",
    "unique_names",
]


class ConfinementError(InputError):
    """A path read from a file points outside the folder it belongs to."""


# --------------------------------------------------------------------------- confinement
def inside(folder, name, what: str = "path", *, must_exist: bool = False) -> Path:
    """``folder/name``, refused unless the name stays inside ``folder``.

    The name is resolved as text: absolute paths, any ``..`` component, NUL bytes and empty
    names are refused (``..`` is refused outright, not normalised, because ``link/..`` is
    the parent of the link's target for the operating system). A symbolic link *inside* the
    folder was put there by the folder's owner and is followed.

    Parameters
    ----------
    folder : path
        The folder the name belongs to (a store, a manifest's folder).
    name : str or path
        The name read from a file.
    what : str
        What the name is, for the message (e.g. ``"catalogue data file"``).
    must_exist : bool
        Also refuse a name that does not exist.

    Returns
    -------
    pathlib.Path : ``folder`` (absolute) joined with the name.

    Raises
    ------
    ConfinementError
    """
    if not isinstance(name, str | os.PathLike) or not os.fspath(name):
        raise ConfinementError(f"{what} {name!r} is not a file name")
    name = os.fspath(name)
    root = Path(os.path.abspath(os.fspath(folder)))
    if "\x00" in name:
        raise ConfinementError(f"{what} {name!r} contains a NUL byte")
    if os.path.isabs(name) or name.startswith("~"):
        raise ConfinementError(f"{what} {name!r} is an absolute path; only names inside "
                               f"{root} are accepted")
    parts = re.split(r"[/\\]", name)
    if ".." in parts:
        raise ConfinementError(f"{what} {name!r} leads outside {root} (a '..' component); "
                               "refused")
    target = root.joinpath(*[p for p in parts if p not in ("", ".")])
    if must_exist and not target.exists():
        raise InputError(f"{what} {target} does not exist")
    return target


_UNSAFE = re.compile(r"[^A-Za-z0-9._+,=@-]+")


def safe_name(name, what: str = "name", max_len: int = 100) -> str:
    """One harmless folder-name component made of ``name``.

    Path separators, control characters, spaces and other unusual characters become ``_``;
    a leading dot (``.``, ``..``, hidden files) gets a ``_`` in front; the result is at most
    ``max_len`` characters. ``"../../x"`` → ``"_.._.._x"``, ``"/abs/x"`` → ``"_abs_x"``.

    Raises
    ------
    InputError
        If nothing usable is left (an empty name).
    """
    s = _UNSAFE.sub("_", str(name)).strip()
    if s.startswith("."):
        s = "_" + s
    s = s[:max_len]
    if not s.strip("_"):
        raise InputError(f"{what} {name!r} gives no usable folder name")
    return s


def unique_names(names, what: str = "name", *, reserved=(), fallback: str = "unnamed"
                 ) -> list[str]:
    """:func:`safe_name` of each name, made unique (``-2``, ``-3``, … appended; compared
    without case) and different from the ``reserved`` names, so that two names that differ
    only in unsafe characters never share a folder. A name with nothing usable becomes
    ``fallback``."""
    out, seen = [], {str(r).lower() for r in reserved}
    for n in names:
        try:
            base = safe_name(n, what)
        except InputError:
            base = fallback
        s, k = base, 2
        while s.lower() in seen:
            s = f"{base}-{k}"
            k += 1
        seen.add(s.lower())
        out.append(s)
    return out


# --------------------------------------------------------------------------- duplicates
def content_digest(obj) -> str:
    """SHA-256 (hex) of a file's bytes (a path) or of an array's values (an ndarray)."""
    h = hashlib.sha256()
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.view(np.uint8).reshape(-1) if a.size else b"")
        return h.hexdigest()
    with open(obj, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def duplicate_groups(items, key=content_digest) -> dict[str, list]:
    """Items whose ``key`` (default: content digest of a path or array) is shared:
    ``{digest: [items...]}`` for every digest held by more than one item (first first)."""
    groups: dict[str, list] = {}
    for it in items:
        groups.setdefault(key(it), []).append(it)
    return {k: v for k, v in groups.items() if len(v) > 1}


# --------------------------------------------------------------------------- numbers
def _warn(msg: str) -> None:
    warnings.warn(msg, ZenithWarning, stacklevel=3)


#: field -> (error if outside [lo, hi] (None: open), warn if outside [wlo, whi], unit text).
#: Bounds are physical: a value outside the error range cannot be a real measurement.
HEADER_RANGES: dict[str, tuple] = {
    # exposure (s): negative is impossible; DZC exposures are fractions of a second to a
    # few seconds
    "exptime": ((0.0, 86400.0), (1e-4, 600.0), "s"),
    # hPa: negative impossible; 0 means "refraction off" (docs/frames.md); the highest
    # sea-level pressure ever measured is 1084 hPa
    "pressure_hpa": ((0.0, 1200.0), (300.0, 1090.0), "hPa"),
    # degrees Celsius: -100 °C is colder than anywhere on the Earth's surface
    "temperature_c": ((-100.0, 80.0), (-60.0, 50.0), "°C"),
    # percent
    "humidity_pct": ((0.0, 100.0), (0.0, 100.0), "%"),
    # mm
    "focal_mm": ((0.0, 1e5), (10.0, 1e4), "mm"),
    # µm
    "pixel_x_um": ((0.0, 1000.0), (0.5, 50.0), "µm"),
    "pixel_y_um": ((0.0, 1000.0), (0.5, 50.0), "µm"),
    # arcsec: a tiltmeter reading beyond 1° is not a levelled instrument
    "tilt_x_arcsec": ((-3600.0, 3600.0), (-600.0, 600.0), "arcsec"),
    "tilt_y_arcsec": ((-3600.0, 3600.0), (-600.0, 600.0), "arcsec"),
    # deg: any angle is legal, but more than two turns is a unit or sign mistake
    "rotation_deg": ((-720.0, 720.0), (-360.0, 360.0), "deg"),
    # m above the ellipsoid
    "site_height": ((-11000.0, 100000.0), (-500.0, 6000.0), "m"),
    "site_lat": ((-90.0, 90.0), (-90.0, 90.0), "deg"),
    # FITS OBSGEO-L may be written in [0, 360): (-180, 360] is accepted
    "site_lon": ((-180.0, 360.0), (-180.0, 360.0), "deg"),
    # geocentric metres (one coordinate)
    "site_x": ((-6.5e6, 6.5e6), (-6.5e6, 6.5e6), "m"),
    "site_y": ((-6.5e6, 6.5e6), (-6.5e6, 6.5e6), "m"),
    "site_z": ((-6.5e6, 6.5e6), (-6.5e6, 6.5e6), "m"),
    "gain": ((0.0, 1e6), (0.01, 1000.0), "e-/ADU"),
    "saturation": ((-1e300, 1e300), (-1e300, 1e300), ""),
}

#: fields where the lower bound itself is refused (a zero focal length is no camera)
_OPEN_LOW = {"focal_mm", "pixel_x_um", "pixel_y_um", "site_lon"}


def check_number(value, key: str, where, field: str | None = None):
    """A header or table number, checked: a real finite number (not a boolean, not text)
    inside the physical range of ``field`` (:data:`HEADER_RANGES`); a warning where it is
    legal but unusual. ``None`` passes as ``None``.

    Parameters
    ----------
    value : the value read.
    key : the keyword or column it came from (for the message).
    where : the file (for the message).
    field : our field name (``exptime``, ``pressure_hpa``, …); no range check without.
    """
    if value is None:
        return None
    if isinstance(value, bool | np.bool_):
        raise InputError(f"{where}: {key} = {value!r} is a boolean, not a number")
    if isinstance(value, str):
        try:
            v = float(value.strip())
        except ValueError:
            raise InputError(f"{where}: {key} = {value!r} is not a number") from None
    else:
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise InputError(f"{where}: {key} = {value!r} is not a number") from None
    if not math.isfinite(v):
        raise InputError(f"{where}: {key} = {value!r} is not a finite number")
    if field in HEADER_RANGES:
        (lo, hi), (wlo, whi), unit = HEADER_RANGES[field]
        low_bad = v <= lo if field in _OPEN_LOW else v < lo
        if low_bad or v > hi:
            lo_s = "(" if field in _OPEN_LOW else "["
            raise InputError(f"{where}: {key} = {value!r} is outside the physical range "
                             f"{lo_s}{lo:g}, {hi:g}] {unit}".rstrip())
        if not (wlo <= v <= whi) and not (field == "pressure_hpa" and v == 0.0):
            _warn(f"{where}: {key} = {v:g} {unit} is unusual (expected {wlo:g} to {whi:g}); "
                  "check the header")
    return v


# --------------------------------------------------------------------------- star tables
#: the solver's star table (docs/architecture.md): column -> (kind, required)
SOLVER_COLUMNS = {
    "x": ("pixel", True), "y": ("pixel", True), "lon": ("deg", True), "lat": ("deg", True),
    "frame": ("label", False), "rotation": ("deg", False), "sigma": ("pixel", False),
    "id": ("label", False), "tilt_x": ("arcsec", False), "tilt_y": ("arcsec", False),
}

#: a detections table (extraction, interop): column -> (kind, required)
DETECTION_COLUMNS = {
    "x": ("pixel", True), "y": ("pixel", True), "sigma_x": ("pixel", False),
    "sigma_y": ("pixel", False), "flux": ("number", False), "snr": ("number", False),
    "fwhm": ("pixel", False), "flags": ("number", False),
}

_PIXEL_UNITS = {"", "pix", "pixel", "pixels", "px"}
_KIND_UNIT = {"deg": "deg", "arcsec": "arcsec"}


_DEGREE_NAMES = {"deg", "degree", "degrees"}


def _numeric_column(col, name, where, finite: bool = True):
    """A column as float64: text values, masked (empty) cells and non-finite values
    refused with the first offending row (1-based); ``finite=False``: empty cells and
    non-finite values become NaN (a measurement that may be missing)."""
    mask = np.ma.getmaskarray(col) if hasattr(col, "mask") else np.zeros(len(col), bool)
    if mask.any() and not finite:
        col = np.ma.filled(np.ma.asarray(col).astype(float), np.nan) \
            if np.asarray(col).dtype.kind in "iuf" else col
        mask = np.zeros(len(col), bool)
    if mask.any():
        i = int(np.flatnonzero(mask)[0])
        raise InputError(f"{where}: column {name!r} row {i + 1} is empty")
    data = np.asarray(col)
    if data.dtype.kind == "b":
        raise InputError(f"{where}: column {name!r} holds booleans, not numbers")
    if data.dtype.kind not in "iuf":
        out = np.empty(len(data))
        for i, v in enumerate(data):
            try:
                if isinstance(v, bool | np.bool_):
                    raise ValueError
                out[i] = float(str(v).strip()) if isinstance(v, str | bytes | np.str_) \
                    else float(v)
            except (TypeError, ValueError):
                v = v.item() if hasattr(v, "item") else v
                raise InputError(f"{where}: column {name!r} row {i + 1} holds {v!r}, "
                                 "not a number") from None
        data = out
    data = data.astype(np.float64)
    bad = ~np.isfinite(data)
    if not finite:
        data[bad] = np.nan
        return data
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"{where}: column {name!r} row {i + 1} is {float(data[i])!r}, not "
                         "a finite number")
    return data


def star_table(table, where, columns=None, *, duplicates: str = "error", key=None,
               what: str = "star table"):
    """A star table checked and converted for the reduction.

    Parameters
    ----------
    table : astropy.table.Table
        As read (CSV, ECSV, FITS).
    where : str
        The file (for the messages).
    columns : dict, optional
        ``{name: (kind, required)}``, kind ``pixel`` (unit none or pix), ``deg`` or
        ``arcsec`` (an angle: any angular unit is converted, ``rad`` included; a non-angle
        unit is refused; no unit means the kind's unit), ``number`` (finite), ``measure``
        (a number that may be missing: NaN and ±inf become NaN), ``integer`` (finite whole
        numbers, e.g. flag bits) or ``label`` (kept). Default :data:`SOLVER_COLUMNS`.
    duplicates : ``"error"`` (default) or ``"drop"``
        Rows repeating an earlier row's position (``key``, default ``frame``, ``x``, ``y``)
        are refused (or dropped with a warning): a star counted twice shrinks the σ.
    key : the columns that identify a star (for the duplicates).
    what : what the table is, for the messages (``"source list"``).

    Returns
    -------
    astropy.table.Table : a copy; numeric columns as float64 in their kind's unit.

    Raises
    ------
    InputError : one line naming the file, the column and the first bad row.
    """
    import astropy.units as u
    from astropy.table import Table

    columns = SOLVER_COLUMNS if columns is None else columns
    if not isinstance(table, Table):
        raise InputError(f"{where}: not a table")
    if len(table) == 0:
        raise InputError(f"{where}: the {what} has no rows")
    missing = [c for c, (_, req) in columns.items() if req and c not in table.colnames]
    if missing:
        raise InputError(f"{where}: the {what} lacks the column(s) {', '.join(missing)} "
                         f"(it has {', '.join(table.colnames[:12]) or 'none'}"
                         f"{', …' if len(table.colnames) > 12 else ''})")
    out = Table(table, copy=True, masked=False) if not table.masked else table.copy()
    for name, (kind, _) in columns.items():
        if name not in out.colnames or kind == "label":
            continue
        col = out[name]
        if getattr(col, "ndim", 1) != 1:
            raise InputError(f"{where}: column {name!r} is not a plain column")
        unit = getattr(col, "unit", None)
        if isinstance(unit, u.UnrecognizedUnit) and unit.name.lower() in _DEGREE_NAMES:
            unit = u.deg  # astrometry.net's 'degrees'
        if kind == "measure":
            data = _numeric_column(col, name, where, finite=False)
        else:
            data = _numeric_column(col, name, where)
        if kind == "integer" and np.any(data != np.round(data)):
            i = int(np.flatnonzero(data != np.round(data))[0])
            raise InputError(f"{where}: column {name!r} row {i + 1} is {float(data[i])!r}, not "
                             "a whole number (flag bits)")
        ustr = "" if unit is None else unit.to_string()
        if kind == "pixel":
            if ustr.lower() not in _PIXEL_UNITS:
                raise InputError(f"{where}: column {name!r} has the unit {ustr!r}; pixel "
                                 "columns take none or 'pix'")
            newunit = u.pix if ustr else None
        elif kind in _KIND_UNIT:
            target = u.Unit(_KIND_UNIT[kind])
            if unit is not None:
                if not unit.is_equivalent(u.rad):
                    raise InputError(f"{where}: column {name!r} has the unit {ustr!r}, not "
                                     f"an angle ({_KIND_UNIT[kind]} expected)")
                if unit != target:
                    data = (data * unit).to_value(target)
            newunit = target
        else:
            newunit = unit
        out.replace_column(name, data)
        if newunit is not None:
            out[name].unit = newunit
    if duplicates not in ("error", "drop"):
        raise ValueError(f"duplicates must be 'error' or 'drop', not {duplicates!r}")
    key = ("frame", "x", "y") if key is None else tuple(key)
    keys = [c for c in key if c in out.colnames]
    if set(key[-2:]) <= set(keys):
        seen: dict = {}
        dup = []
        for i, row in enumerate(zip(*(np.asarray(out[c]).tolist() for c in keys),
                                    strict=True)):
            if row in seen:
                dup.append((seen[row], i))
            else:
                seen[row] = i
        if dup:
            a, b = dup[0]
            msg = (f"{where}: {len(dup)} row(s) repeat an earlier star (e.g. rows {a + 1} and "
                   f"{b + 1}: same {', '.join(keys)}); a star counted twice shrinks the σ")
            if duplicates == "error":
                raise InputError(msg + "; remove the duplicates")
            _warn(msg + ": duplicates dropped")
            drop = {b for _, b in dup}
            out = out[[i for i in range(len(out)) if i not in drop]]
    return out


# --------------------------------------------------------------------------- frames
#: the largest image accepted (pixels): 2^28 = 16384 × 16384; larger is no DZC frame and
#: would need gigabytes of memory
MAX_PIXELS = 2**28
#: the instants accepted (UTC years): before 1960 there is no UTC, after 2100 no
#: Earth-orientation model worth the name
TIME_RANGE_YEARS = (1960.0, 2100.0)


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (its type where it has none)."""
    if isinstance(exc, OSError) and exc.strerror:
        text = exc.strerror + (f": {exc.filename}" if exc.filename else "")
    else:
        text = str(exc)
    lines = text.strip().splitlines()
    return lines[0] if lines else type(exc).__name__


def fits_images(hdul, where) -> None:
    """Check the image HDUs of an open FITS file before their data are read: a size that
    fits in memory (:data:`MAX_PIXELS`) and, for uncompressed files, data that the file
    really holds (a truncated file is refused instead of read as garbage)."""
    path = os.fspath(where)
    try:
        with open(path, "rb") as fh:
            gz = fh.read(2) == b"\x1f\x8b"
        size = os.path.getsize(path)
    except OSError:
        gz, size = True, None
    for i, h in enumerate(hdul):
        if not getattr(h, "is_image", False):
            continue
        hdr = h.header
        comp = "ZNAXIS" in hdr or h.__class__.__name__ == "CompImageHDU"
        prefix = "ZNAXIS" if "ZNAXIS" in hdr else "NAXIS"
        n_ax = hdr.get(prefix, 0)
        if not isinstance(n_ax, int) or isinstance(n_ax, bool) or not 0 <= n_ax <= 999:
            raise InputError(f"{where}: HDU {i} has {prefix} = {n_ax!r}")
        npix = 1
        for k in range(1, n_ax + 1):
            v = hdr.get(f"{prefix}{k}")
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise InputError(f"{where}: HDU {i} has {prefix}{k} = {v!r}, not a size")
            npix *= v
        if n_ax and npix > MAX_PIXELS:
            dims = " × ".join(str(hdr.get(f"{prefix}{k}")) for k in range(1, n_ax + 1))
            raise InputError(f"{where}: HDU {i} is {dims} pixels, more than the "
                             f"{MAX_PIXELS} accepted")
        if n_ax and not comp and not gz and size is not None:
            info = hdul.fileinfo(i)
            end = info["datLoc"] + h.size if info else None
            if end is not None and end > size:
                raise InputError(f"{where}: truncated: HDU {i}'s data need {end} bytes, the "
                                 f"file has {size}")


def check_time(t, where, key: str = "DATE-OBS/DATE-AVG") -> None:
    """An observation instant inside :data:`TIME_RANGE_YEARS`."""
    try:
        year = float(t.utc.jyear)
    except Exception as exc:  # an astropy Time that cannot be converted
        raise InputError(f"{where}: the time {t} cannot be used ({first_line(exc)})") from None
    lo, hi = TIME_RANGE_YEARS
    if not lo <= year <= hi:
        raise InputError(f"{where}: the time {t.utc.isot} ({key}) is outside {lo:.0f}–"
                         f"{hi:.0f}")


def duplicate_keywords(header, keys, where) -> None:
    """Refuse a header that gives one of ``keys`` more than once with different values
    (which one holds is not known: astropy would silently take the first). Repeats with
    the same value pass."""
    for k in dict.fromkeys(k for k in keys if k):
        try:
            n = header.count(k)
        except (KeyError, ValueError):
            continue
        if n < 2:
            continue
        values = [c.value for c in header.cards if c.keyword == k.upper()]
        if len({repr(v) for v in values}) > 1:
            shown = ", ".join(repr(v) for v in values[:3]) + (", …" if n > 3 else "")
            raise InputError(f"{where}: {k} appears {n} times with different values "
                             f"({shown}); which one holds is not known")


#: geocentric distance of a station (m): from the Dead Sea shore to 100 km altitude
GEOCENTRIC_RANGE_M = (6.34e6, 6.48e6)


def check_geocentric(x, y, z, where) -> None:
    """OBSGEO-X/Y/Z (m) at a distance from the geocentre a station can have."""
    r = math.sqrt(x * x + y * y + z * z)
    lo, hi = GEOCENTRIC_RANGE_M
    if not lo <= r <= hi:
        raise InputError(f"{where}: OBSGEO-X/Y/Z are {r:.0f} m from the geocentre, not a "
                         f"place on the Earth ({lo:.3g}–{hi:.3g} m); are they in metres?")


def unique_frames(frames, *, name=lambda f: getattr(f, "path", str(f))):
    """Frames with identical pixels (the same frame under two names) counted once.

    ``frames`` are objects with a ``data`` array (:class:`~zenith_astrometry.frames.FrameData`)
    in cycle order. Returns ``(kept, skipped)``, ``skipped`` a list of ``{"file",
    "reason"}``: counted twice a frame would shrink the σ of the fix.
    """
    kept, skipped, seen = [], [], {}
    for f in frames:
        data = getattr(f, "data", None)
        if data is None or not getattr(data, "size", 0):
            kept.append(f)
            continue
        d = content_digest(np.asarray(data))
        if d in seen:
            skipped.append({"file": name(f), "reason": f"the same frame as {name(seen[d])} "
                            "(identical pixels): used once, counted twice it would shrink "
                            "the σ"})
            continue
        seen[d] = f
        kept.append(f)
    return kept, skipped
