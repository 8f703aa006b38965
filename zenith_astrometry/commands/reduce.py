"""Reduce a cycle of zenith-camera frames: extraction, identification, apparent places,
the compensator, the TAN comparison; annotated FITS frames and fix.json in --out.

A frame that cannot be read, identified or fitted is skipped with a warning and listed in
fix.json under "skipped"; the exit status is 0 while a solvable cycle remains, and 2 (with
nothing written) when none does. Pixels are 0-based, x = column.
"""

from __future__ import annotations

import logging

from zenith_astrometry.commands import (
    add_eop_argument,
    add_frame_input_arguments,
    add_prior_arguments,
    number,
)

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
    add_frame_input_arguments(parser)
    add_eop_argument(parser)
    add_prior_arguments(parser)
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an earlier run's results in --out (as a whole, at the "
                        "end); without it such a folder is refused before any computation")
    parser.add_argument("--workers", type=number(1, 1024, integer=True), default=None, metavar="N",
                        help="processes for the per-frame work and the writing "
                        "(default: one per core)")
    parser.add_argument("--json", action="store_true",
                        help="print the fix.json document on stdout")


def run(args) -> int:
    import os

    from zenith_astrometry.commands import (
        emit_json,
        frame_inputs,
        prior_options,
        progress,
        read_catalog_table,
    )
    from zenith_astrometry.reduce import reduce_cycle

    cat = read_catalog_table(args.catalog)
    inputs = frame_inputs(args)
    res = reduce_cycle(args.frames, args.out, args.config, catalog=cat,
                       progress=progress(args), workers=args.workers,
                       overwrite=args.overwrite, inputs=inputs, eop=args.eop,
                       **prior_options(args))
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
