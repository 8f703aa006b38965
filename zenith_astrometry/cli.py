"""The ``zenith-astrometry`` command line.

Each sub-command lives in ``zenith_astrometry/commands/<name>.py`` with two functions,
``add_arguments(parser)`` and ``run(args) -> int``; the modules import the heavy core lazily
so that ``--help`` stays fast. Output rules (docs/cli.md): ``--json`` prints exactly one
JSON document on stdout; progress, logs and warnings go to stderr; a user error is one line
on stderr and a non-zero exit.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
import warnings

from zenith_astrometry._version import __version__
from zenith_astrometry.exceptions import ZenithError

#: sub-command name -> (module in zenith_astrometry.commands, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "errors": ("errors", "the paper's error analysis: image-coordinate changes per error factor"),
    "catalog": ("catalog", "the star catalogue tile store: build, info, cone"),
    "stars": ("stars", "stars around a site's geodetic zenith with apparent places"),
    "identify": ("identify", "extract and identify the stars of one frame against the catalogue"),
    "fit-stars": ("fit_stars", "fit the camera model to a star table: station fix, parameters, "
                  "TAN comparison"),
    "reduce": ("reduce", "reduce a cycle of frames: station fix, annotated frames, fix.json"),
    "simulate": ("simulate", "simulated DZC cycles with a known truth (FITS frames + truth.json)"),
    "demo": ("demo", "the main job: simulate a paper-like cycle and reduce it end to end"),
    "annotate": ("annotate", "generic pipeline stage: annotated FITS + SCAMP .head (TPV) and "
                 "astrometry.net .wcs (TAN-SIP) sidecars"),
    "campaign": ("campaign", "many cycles on dask.distributed: per-cycle fixes, table, plot"),
    "calibrate-tilt": ("calibrate_tilt", "tiltmeter scale factors and orientations from a run"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="zenith-astrometry",
        description="Reduction of digital zenith camera frames to astronomical latitude and "
        "longitude and the deflection of the vertical.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging on stderr")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module, help_text) in COMMANDS.items():
        mod = importlib.import_module(f"zenith_astrometry.commands.{module}")
        p = sub.add_parser(name, help=help_text, description=(mod.__doc__ or help_text).strip())
        mod.add_arguments(p)
        p.set_defaults(_module=mod)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s: %(message)s",
        stream=sys.stderr,
    )
    # Warnings go to stderr through logging, never to stdout; the filters and the hook are
    # restored on return, so that a caller's (e.g. pytest's) warning policy is untouched.
    with warnings.catch_warnings():
        logging.captureWarnings(True)
        if not sys.warnoptions:
            warnings.simplefilter("default")
        try:
            return _run(args)
        finally:
            logging.captureWarnings(False)


def _run(args) -> int:
    try:
        return int(args._module.run(args) or 0)
    except ZenithError as exc:
        # One line: a wrapped library message may span several (e.g. astropy's format list).
        lines = str(exc).strip().splitlines() or [type(exc).__name__]
        print(f"zenith-astrometry {args.command}: error: {lines[0]}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("zenith-astrometry: interrupted", file=sys.stderr)
        return 130

if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
