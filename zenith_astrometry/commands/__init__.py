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


def read_catalog_table(path):
    """A ``--catalog`` star table (ECSV/FITS) or None; one-line error when unreadable."""
    if not path:
        return None
    import os

    from astropy.table import Table

    from zenith_astrometry.exceptions import InputError

    if not os.path.isfile(path):
        raise InputError(f"no such catalogue table: {path}")
    try:
        return Table.read(path)
    except Exception as exc:
        raise InputError(f"cannot read the catalogue table {path}: {exc}") from exc
