"""Solve a cycle or a campaign again from its stored star tables, without reading pixels.

SOURCE is an output folder of `reduce`, `annotate --cycle` or `watch` (its stars/ folder)
or of `campaign` (campaign.json and one folder per cycle). The apparent places are
computed again from the stored catalogue data, so --eop FILE (e.g. the final IERS values,
Bulletin B / EOP C04) changes the fix; --solver KEY=VALUE and --config change the solve.
The outputs in --out are those of `reduce` (or `campaign`): fix.json (provenance names the
star tables and the IERS file), sidecars, plots, the deliverables, new star tables, and the
annotated frames when the original frame files are still there unchanged.
"""

from __future__ import annotations

from zenith_astrometry.commands import add_eop_argument, number


def add_arguments(parser) -> None:
    parser.add_argument("source", metavar="SOURCE",
                        help="output folder of reduce / annotate --cycle / watch / campaign")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="the new output folder (not SOURCE)")
    add_eop_argument(parser)
    parser.add_argument("--config", metavar="FILE",
                        help="instrument TOML whose tables replace the stored run's "
                        "(default: the stored run's own options)")
    parser.add_argument("--solver", action="append", default=[], metavar="KEY=VALUE",
                        help="a solver option over the stored ones (TOML value, e.g. "
                        "clip=3.5, fit_distortion=true, mode=\"cycle\"); repeatable")
    ann = parser.add_mutually_exclusive_group()
    ann.add_argument("--annotate", dest="annotate", action="store_const", const=True,
                     default="auto", help="require the annotated frames (the original "
                     "files must be there unchanged)")
    ann.add_argument("--no-annotate", dest="annotate", action="store_const", const=False,
                     help="no annotated frames (default: written when the originals are "
                     "there unchanged)")
    parser.add_argument("--workers", type=number(0, 1024, integer=True), default=0,
                        metavar="N",
                        help="campaign only: Dask workers (default 0: serial)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an earlier run's results in --out")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--json", action="store_true",
                        help="print the new fix.json (a cycle) or campaign summary on stdout")


def parse_solver(items) -> dict:
    """``KEY=VALUE`` strings (TOML values; bare words as strings) → dict."""
    import tomllib

    from zenith_astrometry.exceptions import InputError

    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise InputError(f"--solver wants KEY=VALUE, not {item!r}")
        try:
            out[key] = tomllib.loads(f"v = {value.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            out[key] = value.strip()
    return out


def run(args) -> int:
    import os

    from zenith_astrometry.commands import emit_json, progress
    from zenith_astrometry.starcache import resolve

    res = resolve(args.source, args.out, config=args.config,
                  solver=parse_solver(args.solver), eop=args.eop, annotate=args.annotate,
                  overwrite=args.overwrite, progress=progress(args), workers=args.workers)
    doc = res["document"]
    if args.json:
        emit_json(doc)
        return 0
    for n in res["notes"]:
        print(f"note: {n}")
    if res["kind"] == "cycle":
        st = doc["station"]
        print(f"{doc['n_frames']} frame(s) solved again from their star tables, "
              f"{doc['n_stars']} stars, RMS {doc['rms_px']:.4f} px")
        print(f"station  Φ = {st['lat_deg']:.8f}° ± {st['sigma_lat_arcsec']:.4f}″   "
              f"Λ = {st['lon_deg']:.8f}° ± {st['sigma_lon_arcsec']:.4f}″")
        prov = doc.get("provenance") or {}
        print(f"Earth orientation: {prov.get('iers_table_version')}")
    else:
        print(f"{doc['n_ok']} of {doc['n_cycles']} cycles solved again; table {doc['table']}")
    print(f"wrote {os.path.abspath(args.out)}")
    return 0
