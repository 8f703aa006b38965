"""Reduce a cycle of zenith-camera frames: extraction, identification, apparent places,
the compensator, the TAN comparison; annotated FITS frames and fix.json in --out.

A frame that cannot be read, identified or fitted is skipped with a warning and listed in
fix.json under "skipped"; the exit status is 0 while a solvable cycle remains, and 2 (with
nothing written) when none does. Pixels are 0-based, x = column.
"""

from __future__ import annotations

import logging

log = logging.getLogger(__name__)


def add_arguments(parser) -> None:
    parser.add_argument("frames", nargs="+", metavar="FRAMES", help="the frames of one cycle")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output folder (annotated frames, fix.json); not the input folder")
    parser.add_argument("--config", metavar="FILE",
                        help="instrument TOML (docs/frames.md) with optional [solver] and "
                        "[reduce] tables (docs/cli.md)")
    parser.add_argument("--catalog", metavar="TABLE",
                        help="catalogue-star table (ECSV/FITS, docs/architecture.md) to use "
                        "instead of the catalogue store")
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
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an earlier run's results in --out (as a whole, at the "
                        "end); without it such a folder is refused before any computation")
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help="processes for the per-frame work (default: one per core)")
    parser.add_argument("--json", action="store_true",
                        help="print the fix.json document on stdout")


def run(args) -> int:
    import os

    from zenith_astrometry.commands import emit_json, progress
    from zenith_astrometry.exceptions import InputError
    from zenith_astrometry.reduce import reduce_cycle

    cat = None
    if args.catalog:
        from astropy.table import Table

        if not os.path.isfile(args.catalog):
            raise InputError(f"no such catalogue table: {args.catalog}")
        try:
            cat = Table.read(args.catalog)
        except Exception as exc:
            raise InputError(f"cannot read the catalogue table {args.catalog}: {exc}") from exc
    from zenith_astrometry.ancillary import FrameInputs

    inputs = FrameInputs.from_options(args.stations, args.station, args.events, args.tilts)
    res = reduce_cycle(args.frames, args.out, args.config, catalog=cat,
                       progress=progress(args), workers=args.workers,
                       overwrite=args.overwrite, inputs=inputs)
    doc = res.doc
    if args.json:
        emit_json(doc)
        return 0
    st = doc["station"]
    print(f"{doc['n_frames']} frame(s) fitted, {len(doc['skipped'])} skipped, "
          f"{doc['n_stars']} stars, RMS {doc['rms_px']:.4f} px")
    print(f"station  Φ = {st['lat_deg']:.8f}° ± {st['sigma_lat_arcsec']:.4f}″   "
          f"Λ = {st['lon_deg']:.8f}° ± {st['sigma_lon_arcsec']:.4f}″")
    if doc["dov"]:
        d = doc["dov"]
        print(f"DOV  ξ = {d['xi_arcsec']:.3f}″ ± {d['sigma_xi_arcsec']:.3f}″   "
              f"η = {d['eta_arcsec']:.3f}″ ± {d['sigma_eta_arcsec']:.3f}″")
    if doc["tan_fix"]:
        t = doc["tan_fix"]
        print(f"TAN-based fix  Φ = {t['lat_deg']:.8f}°   Λ = {t['lon_deg']:.8f}°")
    for s in doc["skipped"]:
        print(f"skipped {s['file']}: {s['reason']}")
    print(f"wrote {len(res.written)} file(s) to {os.path.abspath(args.out)} (report.html, "
          "dov.csv, dov.geojson: docs/deliverables.md)")
    return 0
