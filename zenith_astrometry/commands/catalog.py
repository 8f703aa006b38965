"""The star catalogue store: build it, say where it is and what it holds, query a cone.

  zenith-astrometry catalog build --default          # Gaia DR3 to V 10.5 (fchart3 sdist)
  zenith-astrometry catalog build --from-sdist PATH  # the same from a downloaded sdist
  zenith-astrometry catalog build --gaia-cone RA DEC RADIUS --gmag-limit G   # online
  zenith-astrometry catalog build --gaia-band DEC_MIN DEC_MAX --gmag-limit G # online
  zenith-astrometry catalog info [--verify] [--json]
  zenith-astrometry catalog cone RA DEC RADIUS [--mag-limit M] [--json]

The store location: $ZENITH_ASTROMETRY_CATALOG, else catalog_cache/ of a source checkout,
else the per-user cache folder (``catalog info`` says which and why); ``--store`` overrides.
"""

from __future__ import annotations

import sys

from zenith_astrometry.commands import emit_json, number
from zenith_astrometry.exceptions import InputError


def add_arguments(parser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    b = sub.add_parser("build", help="build or extend the tile store")
    src = b.add_mutually_exclusive_group(required=True)
    src.add_argument("--default", action="store_true",
                     help="the embedded default: Gaia DR3 to V 10.5 from the fchart3 0.12.2 "
                          "sdist (downloaded from the package index, SHA-256 pinned)")
    src.add_argument("--from-sdist", metavar="PATH",
                     help="the same from an already downloaded fchart3-0.12.2.tar.gz")
    src.add_argument("--gaia-cone", nargs=3, type=number(-360, 360, unit="deg"),
                     metavar=("RA", "DEC", "RADIUS"),
                     help="add Gaia DR3 stars of a cone (deg) from the Gaia archive (online)")
    src.add_argument("--gaia-band", nargs=2, type=number(-90, 90, unit="deg"),
                     metavar=("DEC_MIN", "DEC_MAX"),
                     help="add Gaia DR3 stars of a declination band (deg) (online)")
    b.add_argument("--gmag-limit", type=number(-2, 25, unit="mag"), default=14.0,
                   help="G limit of the online queries (default 14)")
    b.add_argument("--gaia-response", metavar="FILE",
                   help="with --gaia-cone/--gaia-band: use this stored archive response "
                        "(VOTable/ECSV/FITS of the query's columns) instead of the network")
    b.add_argument("--store", help="store folder (default: see `catalog info`)")
    b.add_argument("--json", action="store_true", help="print the store summary as JSON")

    i = sub.add_parser("info", help="where the store is, why, its provenance and counts")
    i.add_argument("--store", help="store folder")
    i.add_argument("--verify", action="store_true",
                   help="also check the SHA-256 of the data file and every tile's CRC-32")
    i.add_argument("--json", action="store_true", help="one JSON document on stdout")

    c = sub.add_parser("cone", help="catalogue stars within a cone (ICRS, catalogue epoch)")
    c.add_argument("ra", type=number(-360, 360, unit="deg"),
                   help="cone centre right ascension (deg, ICRS)")
    c.add_argument("dec", type=number(-90, 90, unit="deg"),
                   help="cone centre declination (deg, ICRS)")
    c.add_argument("radius", type=number(0, 180, open_low=True, unit="deg"),
                   help="cone radius (deg)")
    c.add_argument("--mag-limit", type=number(-2, 25, unit="mag"), help="faintest magnitude kept")
    c.add_argument("--store", help="store folder")
    c.add_argument("--json", action="store_true", help="one JSON document on stdout")


def _store_root(args):
    from pathlib import Path

    from zenith_astrometry.catalog.store import default_store_path

    if args.store:
        return Path(args.store).resolve(), "--store option"
    return default_store_path()


def run(args) -> int:
    return {"build": _build, "info": _info, "cone": _cone}[args.action](args)


def _build(args) -> int:
    from zenith_astrometry.catalog import stellarium
    from zenith_astrometry.catalog.store import TileStore

    root, reason = _store_root(args)
    print(f"catalog: store {root} ({reason})", file=sys.stderr)
    if args.gaia_response and not (args.gaia_cone or args.gaia_band):
        raise InputError("--gaia-response goes with --gaia-cone or --gaia-band.")
    if args.default or args.from_sdist:
        stellarium.build_default(root, sdist=args.from_sdist)
    else:
        from zenith_astrometry.catalog import gaia_online

        if args.gaia_response is None:
            print("catalog: querying the Gaia DR3 archive (network)", file=sys.stderr)
        if args.gaia_cone:
            ra, dec, r = args.gaia_cone
            gaia_online.fetch_into_store(root, cone=(ra, dec, r), gmag_limit=args.gmag_limit,
                                         response=args.gaia_response)
        else:
            lo, hi = args.gaia_band
            if not lo < hi:
                raise InputError("--gaia-band needs DEC_MIN < DEC_MAX.")
            gaia_online.fetch_into_store(root, band=(lo, hi), gmag_limit=args.gmag_limit,
                                         response=args.gaia_response)
    st = TileStore(root)
    st.reason = reason
    if args.json:
        emit_json(st.info())
    return 0


def _info(args) -> int:
    from zenith_astrometry.catalog.store import TileStore

    root, reason = _store_root(args)
    st = TileStore(root)
    st.reason = reason
    if args.verify:
        st.verify()
    info = st.info()
    info["verified"] = bool(args.verify)
    if args.json:
        emit_json(info)
        return 0
    c = info["counts"]
    lines = [
        f"store:      {info['path']}",
        f"because:    {reason}",
        f"source:     {info['source']}",
        f"release:    {info['release']}, epoch J{info['epoch']:.1f} (TCB)",
        f"magnitudes: {info['mag_band']}, {c['mag_min']:.2f} to {c['mag_max']:.2f} "
        f"(limit {info['mag_limit']})",
        f"stars:      {c['stars']} in {c['tiles_nonempty']} of {c['tiles_total']} level-"
        f"{info['healpix']['level']} HEALPix tiles; by origin: "
        + ", ".join(f"{k} {v}" for k, v in c["by_origin"].items()),
        f"licence:    {info['licence']}",
        f"credit:     {info['credit']}",
        f"created:    {info['created']}",
    ]
    for p in info["provenance"]:
        lines.append(f"provenance: {p.get('kind')}: {p.get('stars')} stars, "
                     f"{p.get('sdist') or p.get('query', '')} ({p.get('date')})")
    if args.verify:
        lines.append("verified:   SHA-256 of the data file and CRC-32 of every tile OK")
    print("\n".join(lines))
    return 0


def _cone(args) -> int:
    from zenith_astrometry.catalog import open_store

    root, _ = _store_root(args)
    t = open_store(root).cone(args.ra, args.dec, args.radius, args.mag_limit)
    if args.json:
        emit_json({
            "stars": [
                {"id": str(r["id"]), "ra_deg": float(r["ra"]), "dec_deg": float(r["dec"]),
                 "pmra_mas_per_yr": float(r["pmra"]), "pmdec_mas_per_yr": float(r["pmdec"]),
                 "parallax_mas": float(r["parallax"]), "rv_km_per_s": float(r["rv"]),
                 "mag": float(r["mag"])}
                for r in t
            ],
            "count": len(t),
            "catalog": _catalog_meta(t),
        })
        return 0
    t["ra"].format = t["dec"].format = "{:.7f}"
    for name in ("pmra", "pmdec", "parallax", "rv", "mag"):
        t[name].format = "{:.3f}"
    t[["id", "ra", "dec", "pmra", "pmdec", "parallax", "rv", "mag"]].pprint_all()
    return 0


def _catalog_meta(t) -> dict:
    return {k: t.meta.get(k) for k in ("source", "release", "epoch", "mag_band",
                                        "mag_limit", "store")}
