"""The main job: simulate one paper-like 16-frame cycle (4096 x 4096) and reduce it.

Needs no argument besides --out: the embedded default is the `paper` scenario of the
simulator with real Gaia DR3 stars from the catalogue store. Prints the station fix with its
σ beside the simulated truth and the TAN-based fix; writes the frames, annotated frames,
plots (residual quiver, fix per frame), report.md and demo.json into the output folder.
"""

from __future__ import annotations

from zenith_astrometry.commands import number


def add_arguments(parser):
    parser.add_argument("--out", required=True, help="output folder (created)")
    parser.add_argument("--seed", type=number(0, 2**32 - 1, integer=True), default=None,
                        help="simulation seed (default: the README's)")
    parser.add_argument("--size", type=number(64, 16384, integer=True, unit="px"), default=None,
                        help="sensor size N instead of 4096 (same field; for quick looks)")
    parser.add_argument("--eop", metavar="FILE",
                        help="UT1−UTC and polar motion from this IERS file (finals2000A / "
                        "Bulletin A or EOP C04 / Bulletin B; offline): the cycle is simulated "
                        "and reduced with it")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--json", action="store_true",
                        help="print the JSON summary on stdout (docs/cli.md)")


def run(args) -> int:
    import math
    import sys

    from zenith_astrometry.commands import emit_json, progress
    from zenith_astrometry.demo import DEFAULT_SEED, run_demo

    s = run_demo(args.out, seed=DEFAULT_SEED if args.seed is None else args.seed,
                 size=args.size, progress=progress(args), eop=args.eop)
    if args.json:
        emit_json(s)
        return 0
    t, f, tf = s["truth"], s["fix"], s["tan_fix"]
    cphi = math.cos(math.radians(t["lat_deg"]))

    def row(name, lat, lon, slat="", slon=""):
        if lat is None:
            return f"{name:<22} (not available)"
        dlat = (lat - t["lat_deg"]) * 3600
        dlon = ((lon - t["lon_deg"] + 180) % 360 - 180) * 3600 * cphi
        return (f"{name:<22} Φ = {lat:12.7f}°  Λ = {lon:12.7f}°  {slat:>9} {slon:>9}  "
                f"ΔΦ = {dlat:+7.3f}″  ΔΛcosΦ = {dlon:+7.3f}″")

    out = sys.stdout
    print(row("truth (astronomical)", t["lat_deg"], t["lon_deg"]), file=out)
    print(row("fix (physical model)", f["lat_deg"], f["lon_deg"],
              f"σΦ={f['sigma_lat_arcsec']:.3f}″", f"σΛ={f['sigma_lon_arcsec']:.3f}″"), file=out)
    print(row("TAN-based fix", tf["lat_deg"], tf["lon_deg"]), file=out)
    print(f"pulls: Φ {s['pull']['lat']:+.2f}σ, Λ {s['pull']['lon']:+.2f}σ; "
          f"{s['n_stars']} stars in {s['n_frames']} frames, rms {s['rms_px']:.3f} px; "
          f"wall {s['wall_s']:.1f} s; report {s['report']}", file=out)
    return 0
