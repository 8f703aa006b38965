"""Stars around a site's geodetic zenith at an instant, with their apparent places.

  zenith-astrometry stars --site LAT,LON,HEIGHT --time ISO --radius DEG [--mag-limit M] --json

LAT, LON are geodetic (WGS84, degrees, east positive), HEIGHT in metres above the
ellipsoid; write southern/western sites with ``=``: ``--site=-33.9,-70.7,2500``. ``--time``
is UTC (ISO 8601). A star is listed when its apparent topocentric direction lies within
``--radius`` of the geodetic zenith.
"""

from __future__ import annotations

from zenith_astrometry.commands import emit_json, number, parse_numbers
from zenith_astrometry.exceptions import InputError


def add_arguments(parser) -> None:
    parser.add_argument("--site", required=True, metavar="LAT,LON,HEIGHT",
                        help="geodetic latitude, longitude (deg, east +) and height (m); "
                             "use --site=-33.9,-70.7,2500 for negative values")
    parser.add_argument("--time", required=True, metavar="ISO", help="instant, UTC (ISO 8601)")
    parser.add_argument("--radius", required=True, type=number(0, 180, open_low=True, unit="deg"),
                        metavar="DEG",
                        help="radius about the geodetic zenith (deg)")
    parser.add_argument("--mag-limit", type=number(-2, 25, unit="mag"),
                        metavar="M", help="faintest magnitude")
    parser.add_argument("--frame", choices=("itrs", "gast"), default="itrs",
                        help="itrs: topocentric ITRS (default); gast: L = α_app − GAST")
    parser.add_argument("--refraction", metavar="P,T,RH,WL",
                        help="normal refraction: pressure hPa, temperature °C, humidity 0-1, "
                             "wavelength µm (default: none)")
    parser.add_argument("--store", help="catalogue store folder")
    parser.add_argument("--plot", metavar="PNG",
                        help="write a chart of the stars about the zenith (sky view: north up, "
                             "east left; marker size by magnitude)")
    parser.add_argument("--json", action="store_true", help="one JSON document on stdout")


def parse_site(text: str):
    """``"LAT,LON,HEIGHT"`` (deg, deg east, m) → EarthLocation (WGS84)."""
    import astropy.units as u
    from astropy.coordinates import EarthLocation

    lat, lon, h = parse_numbers(text, "--site", ("latitude", "longitude", "height"),
                                {"latitude": (-90.0, 90.0), "longitude": (-360.0, 360.0),
                                 "height": (-11000.0, 100000.0)}, form="LAT,LON,HEIGHT")
    return EarthLocation.from_geodetic(lon * u.deg, lat * u.deg, h * u.m, ellipsoid="WGS84")


def parse_time(text: str):
    from astropy.time import Time

    try:
        return Time(text, scale="utc")
    except ValueError as exc:
        raise InputError(f"--time {text!r} is not an ISO 8601 instant.") from exc


def parse_refraction(text):
    if not text:
        return None
    p, t, rh, wl = parse_numbers(
        text, "--refraction", ("pressure", "temperature", "humidity", "wavelength"),
        {"pressure": (0.0, 1200.0), "temperature": (-100.0, 80.0), "humidity": (0.0, 1.0),
         "wavelength": (0.1, 30.0)}, form="P,T,RH,WL")
    return {"pressure": p, "temperature": t, "humidity": rh, "wavelength": wl}


def run(args) -> int:
    if args.plot:
        from zenith_astrometry import atomic

        atomic.check_output_file(args.plot, what="--plot")
    site = parse_site(args.site)
    time = parse_time(args.time)
    refr = parse_refraction(args.refraction)
    from zenith_astrometry.apparent import zenith_stars

    ap = zenith_stars(site, time, args.radius, args.mag_limit, args.frame, refr, args.store)
    cmeta, zenith = ap.meta["catalog"], ap.meta["zenith"]
    doc = {
        "stars": [
            {"id": str(r["id"]), "ra_deg": float(r["ra"]), "dec_deg": float(r["dec"]),
             "mag": float(r["mag"]), "lon_deg": float(r["lon"]), "lat_deg": float(r["lat"])}
            for r in ap
        ],
        "count": len(ap),
        "site": {"lat_deg": ap.meta["site"]["lat"],
                 "lon_deg": float(zenith["lon_deg"]),
                 "height_m": ap.meta["site"]["height"]},
        "time_utc": ap.meta["time_utc"],
        "radius_deg": args.radius,
        "zenith": zenith,
        "frame": ap.meta["frame"],
        "iers": ap.meta["iers"],
        "refraction": ap.meta["refraction"],
        "warnings": ap.meta["warnings"],
        "catalog": {k: cmeta.get(k) for k in ("source", "release", "epoch", "mag_band",
                                               "mag_limit", "store")},
    }
    if args.plot:
        doc["plot"] = plot_stars(ap, zenith, args.radius, args.plot, doc)
    if args.json:
        emit_json(doc)
        return 0
    print(f"{len(ap)} stars within {args.radius}° of the geodetic zenith "
          f"({zenith['lat_deg']:.5f}, {zenith['lon_deg']:.5f}) at {doc['time_utc']} UTC; "
          f"{doc['frame']}; IERS {doc['iers']['status']}")
    for w in doc["warnings"]:
        print(f"warning: {w}")
    for s in doc["stars"]:
        print(f"{s['id']:>20s} {s['mag']:6.2f} ra {s['ra_deg']:11.6f} dec {s['dec_deg']:+10.6f}"
              f"  L {s['lon_deg']:+11.6f} B {s['lat_deg']:+10.6f}")
    return 0


def plot_stars(ap, zenith, radius, path, doc) -> str:
    """Chart of the stars about the geodetic zenith: :func:`zenith_astrometry.plots.
    plot_star_chart` (kept here as an alias for one release)."""
    from zenith_astrometry import plots

    return plots.plot_star_chart(ap, zenith, radius, path, doc)
