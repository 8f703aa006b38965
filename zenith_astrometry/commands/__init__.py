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
    parser.add_argument("--prior-scale", type=float, default=None, metavar="K",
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

    from zenith_astrometry.exceptions import InputError

    if not os.path.isfile(path):
        raise InputError(f"no such catalogue table: {path}")
    try:
        return Table.read(path)
    except Exception as exc:
        raise InputError(f"cannot read the catalogue table {path}: {exc}") from exc
