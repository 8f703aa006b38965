"""Command-line glue: one module per sub-command (see zenith_astrometry.cli).

Nothing here imports numpy or the core at import time: ``zenith-astrometry --help`` must stay
fast.
"""

import sys


def emit_json(doc) -> None:
    """Print one strict JSON document on stdout (NaN/inf become null)."""
    from zenith_astrometry.atomic import json_text

    sys.stdout.write(json_text(doc, indent=None))
    sys.stdout.flush()


def progress(args) -> bool:
    """Whether the command shows progress bars: not with ``--no-progress`` or ``-q``."""
    return not (getattr(args, "no_progress", False) or getattr(args, "quiet", False))


def add_frame_input_arguments(parser) -> None:
    """``--stations``, ``--station``, ``--events``, ``--tilts``: the ancillary inputs of the
    reducing commands (docs/deliverables.md), read by :func:`frame_inputs`."""
    parser.add_argument("--stations", metavar="FILE",
                        help="station register (CSV or TOML, docs/deliverables.md): frames "
                        "take their station by --station, else the STATION keyword, else "
                        "the entry within 100 m of their OBSGEO")
    parser.add_argument("--station", metavar="NAME",
                        help="the register station of every frame")
    parser.add_argument("--events", metavar="FILE",
                        help="GNSS event log (CSV: file, utc): mid-exposure times that win "
                        "over the headers'")
    parser.add_argument("--tilts", metavar="FILE",
                        help="tiltmeter series (CSV: utc, tilt_x, tilt_y arcsec), "
                        "interpolated to each frame's mid-exposure")


def add_eop_argument(parser) -> None:
    """``--eop FILE``: a user's IERS Earth-orientation file for every reducing command
    (``ChainOptions.eop``; docs/apparent-places.md)."""
    parser.add_argument("--eop", metavar="FILE",
                        help="IERS Earth-orientation file (finals2000A / Bulletin A or EOP "
                        "C04 / Bulletin B; offline) for UT1-UTC and polar motion instead of "
                        "astropy's bundled table; named with its values in fix.json")


def frame_inputs(args):
    """The :class:`zenith_astrometry.ancillary.FrameInputs` of the parsed arguments, or
    None when none is given."""
    from zenith_astrometry.ancillary import FrameInputs

    return FrameInputs.from_options(args.stations, args.station, args.events, args.tilts)


def add_prior_arguments(parser) -> None:
    """``--priors FILE``, ``--prior-scale K``: the instrument's calibration from earlier
    cycles as priors of the cycle fit (docs/solver.md, Priors), read by
    :func:`prior_options`."""
    parser.add_argument("--priors", metavar="FILE",
                        help="the instrument's calibration from an earlier cycle as priors of "
                        "the cycle fit: its fix.json or a TOML prior file (docs/solver.md, "
                        "Priors); default: the --config file's [reduce] priors, else none")
    parser.add_argument("--prior-scale", type=number(0, 1e6, open_low=True), default=None,
                        metavar="K",
                        help="multiply every prior σ by K (drift between cycles; default 1)")


def prior_options(args) -> dict:
    """The ``ChainOptions`` keywords of ``--priors``/``--prior-scale`` (only those given)."""
    out = {}
    if getattr(args, "priors", None):
        out["priors"] = args.priors
    if getattr(args, "prior_scale", None) is not None:
        out["prior_scale"] = args.prior_scale
    return out


def read_catalog_table(path):
    """A ``--catalog`` star table (ECSV/FITS) or None; one-line error when unreadable."""
    if not path:
        return None
    import os

    from astropy.table import Table

    from zenith_astrometry import validate
    from zenith_astrometry.exceptions import InputError

    if not os.path.isfile(path):
        raise InputError(f"no such catalogue table: {path}")
    try:
        t = Table.read(path)
    except Exception as exc:
        raise InputError(f"cannot read the catalogue table {path}: "
                         f"{validate.first_line(exc)}") from None
    # the one validation layer, before any frame is read: numbers, angles in degrees (a
    # unit converted), no star twice, directions on the sky
    t = validate.star_table(t, path, {"ra": ("deg", True), "dec": ("deg", True),
                                      "mag": ("measure", False), "pmra": ("measure", False),
                                      "pmdec": ("measure", False),
                                      "parallax": ("measure", False),
                                      "rv": ("measure", False), "id": ("label", False)},
                            key=("ra", "dec"), what="catalogue table")
    import numpy as np

    bad = np.flatnonzero(np.abs(np.asarray(t["dec"])) > 90.0)
    if bad.size:
        raise InputError(f"{path}: column 'dec' row {bad[0] + 1} is {t['dec'][bad[0]]:g}°, "
                         "outside [-90, 90]")
    return t


def number(low=None, high=None, *, integer: bool = False, open_low: bool = False,
           open_high: bool = False, unit: str = "", field: str | None = None):
    """An argparse ``type`` for a numeric option: a finite number (an integer with
    ``integer``) inside ``[low, high]`` (``open_low``/``open_high``: the bound itself is
    refused; ``None``: unbounded). ``field`` takes the range of a header quantity from
    :data:`zenith_astrometry.validate.HEADER_RANGES` (the same bounds as the headers', one
    validation layer). A value outside is refused by argparse: one line, exit status 2,
    before any work (``--max-gap -1``, ``--workers nan``, ``--scale 0``).

    Returns
    -------
    callable : text → int or float, raising :class:`argparse.ArgumentTypeError`.
    """
    import argparse
    import math

    def bounds():
        if field is None:
            return low, high, open_low, open_high, unit
        from zenith_astrometry.validate import _OPEN_LOW, HEADER_RANGES

        (lo, hi), _, u = HEADER_RANGES[field]
        return lo, hi, field in _OPEN_LOW, False, u

    def describe():
        lo, hi, olo, ohi, u = bounds()
        kind = "an integer" if integer else "a number"
        if lo is not None and hi is not None:
            rng = f"in {'(' if olo else '['}{lo:g}, {hi:g}{')' if ohi else ']'}"
        elif lo is not None:
            rng = f"{'>' if olo else '≥'} {lo:g}"
        elif hi is not None:
            rng = f"{'<' if ohi else '≤'} {hi:g}"
        else:
            rng = "(finite)"
        return f"{kind} {rng}" + (f" {u}" if u else "")

    def convert(text):
        lo, hi, olo, ohi, _ = bounds()
        try:
            value = int(text, 10) if integer else float(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"{text!r} is not {describe()}") from None
        bad = not math.isfinite(value)
        if lo is not None:
            bad = bad or (value <= lo if olo else value < lo)
        if hi is not None:
            bad = bad or (value >= hi if ohi else value > hi)
        if bad:
            raise argparse.ArgumentTypeError(f"{text!r} is not {describe()}")
        return value

    convert.__name__ = "integer" if integer else "number"
    return convert


def parse_numbers(text, option: str, names, ranges=None, form: str | None = None) -> tuple:
    """A comma-separated option (``--radec RA,DEC``, ``--site LAT,LON,HEIGHT``): exactly
    ``len(names)`` finite numbers, each inside its ``ranges[name]`` = ``(low, high)``
    (inclusive; a missing entry: any finite number). ``form`` is the option's value as the
    help writes it (default: the names upper-cased). One-line ``InputError`` otherwise."""
    import math

    from zenith_astrometry.exceptions import InputError

    ranges = ranges or {}
    parts = str(text).split(",")
    want = form or ",".join(n.upper() for n in names)
    try:
        if len(parts) != len(names):
            raise ValueError
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise InputError(f"{option} {text!r} is not {want} ({len(names)} numbers); write a "
                         f"negative first value as {option}=…") from None
    for name, v in zip(names, values, strict=True):
        if not math.isfinite(v):
            raise InputError(f"{option} {name} = {v} is not a finite number")
        lo, hi = ranges.get(name, (None, None))
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise InputError(f"{option} {name} = {v:g} is not in [{lo:g}, {hi:g}]")
    return values
