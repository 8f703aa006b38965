"""Fit the physical camera model to a star table (one frame or a turntable cycle).

The table (CSV or ECSV) has columns x, y (0-based px, x = column), lon, lat (deg, the
stars' apparent Earth-fixed directions), optional frame, rotation (deg, turntable angle),
sigma (px, centroid 1σ per axis), id, tilt_x, tilt_y (arcsec, tiltmeter readings). Prints
the station fix, the fitted parameters with their 1σ, the error parameters (like the
paper's Table 5) and the standard TAN / TAN-SIP comparison fits of the same stars.
With one frame the pivot is held at the sensor centre ((W − 1)/2, (H − 1)/2) unless
--xc/--yc give it.
"""

from __future__ import annotations

import logging
import math
import os

from zenith_astrometry.commands import number

log = logging.getLogger(__name__)


def add_arguments(parser) -> None:
    parser.add_argument("table", metavar="TABLE", help="star table, CSV or ECSV")
    parser.add_argument("--width", type=number(1, integer=True),
                        default=None, help="sensor width (px)")
    parser.add_argument("--height", type=number(1, integer=True),
                        default=None, help="sensor height (px)")
    parser.add_argument("--xc", type=number(-1e5, 1e5, unit="px"), default=None,
                        help="pivot x (px, 0-based); held fixed in one frame")
    parser.add_argument("--yc", type=number(-1e5, 1e5, unit="px"), default=None,
                        help="pivot y (px, 0-based)")
    parser.add_argument("--lon", type=number(field="site_lon"), default=None,
                        help="nominal station longitude (deg, east positive; the start and "
                        "the TAN projection point; default: the mean star direction)")
    parser.add_argument("--lat", type=number(field="site_lat"),
                        default=None, help="nominal station latitude (deg)")
    parser.add_argument("--focal-mm", type=number(field="focal_mm"), default=None,
                        help="nominal focal length (mm; default: from the data)")
    parser.add_argument("--pixel-um", type=number(field="pixel_x_um"), default=9.0,
                        help="pixel size (µm; only converts F to mm, default 9)")
    parser.add_argument("--geodetic", nargs=2, type=number(-180, 360, unit="deg"),
                        metavar=("LON", "LAT"),
                        default=None,
                        help="geodetic longitude and latitude (deg) for the deflection of "
                        "the vertical")
    parser.add_argument("--parity", type=int, choices=[1, -1], default=None,
                        help="impose the image parity (default: determined from the data)")
    parser.add_argument("--sense", type=int, choices=[1, -1], default=None,
                        help="impose the rotation sense (default: determined from the data)")
    parser.add_argument("--mode", choices=["lm", "paper"], default="lm",
                        help="lm: weighted Gauss-Newton/Levenberg-Marquardt with variance "
                        "components and σ-clipping (default); paper: the paper's iteration")
    parser.add_argument("--clip", type=number(0, 100, open_low=True), default=4.0,
                        help="σ-clipping threshold (robust 2-D scale units, default 4)")
    parser.add_argument("--no-robust", action="store_true", help="no outlier rejection")
    parser.add_argument("--frame-sigma", type=number(0, 3600, unit="arcsec"), default=None,
                        help="per-frame common error (arcsec on the sky); default: estimated "
                        "in a cycle of >= 4 frames, 0 otherwise")
    parser.add_argument("--floor", default=None, metavar="PX|estimate",
                        help="error floor added in quadrature to every σ: a number (px) or "
                        "'estimate' (a third variance component); default none")
    parser.add_argument("--distortion", action="store_true",
                        help="also fit radial distortion k1, k2 about the sensor centre")
    parser.add_argument("--dbeta-constraint", choices=["sum", "first"], default="sum",
                        help="how Δβ is separated from θ₀: sum of Δβ = 0 (default) or Δβ of "
                        "the first frame = 0")
    parser.add_argument("--priors", "--prior", dest="prior", metavar="FILE",
                        help="the instrument's calibration from an earlier cycle as priors: "
                        "its fix.json (or fit-stars --json output) or a TOML prior file "
                        "(docs/solver.md, Priors)")
    parser.add_argument("--prior-scale", type=number(0, 1e6, open_low=True),
                        default=1.0, metavar="K",
                        help="multiply every prior σ by K (drift between cycles; default 1)")
    parser.add_argument("--no-tan", action="store_true", help="skip the TAN comparison fits")
    parser.add_argument("--json", action="store_true",
                        help="print one JSON document (docs/cli.md, section fit-stars)")


def read_star_table(path):
    """Read a CSV/ECSV star table (InputError on failure)."""
    from astropy.table import Table

    from zenith_astrometry.exceptions import InputError

    if not os.path.isfile(path):
        raise InputError(f"no such star table: {path}")
    ext = os.path.splitext(path)[1].lower()
    fmt = {".ecsv": "ascii.ecsv", ".csv": "ascii.csv"}.get(ext)
    try:
        t = Table.read(path, format=fmt) if fmt else Table.read(path)
    except Exception as exc:
        from zenith_astrometry.validate import first_line

        raise InputError(f"cannot read the star table {path}: {first_line(exc)}") from None
    if len(t) == 0:
        raise InputError(f"the star table {path} has no rows")
    from zenith_astrometry import validate

    # types, units (angles in radians converted), empty cells, duplicated stars
    return validate.star_table(t, path)


def run(args) -> int:
    import numpy as np

    from zenith_astrometry.camera import CameraModel, unit_vector, vector_to_lonlat
    from zenith_astrometry.commands import emit_json
    from zenith_astrometry.exceptions import InputError
    from zenith_astrometry.solver import fit_cycle, stars_from_table
    from zenith_astrometry.tanfit import tan_comparison

    table = read_star_table(args.table)
    st = stars_from_table(table)
    w, h = args.width, args.height
    if (w is None) != (h is None):
        raise InputError("give both --width and --height")
    if w is None:
        if st.n_frames == 1 and (args.xc is None or args.yc is None):
            raise InputError("one frame: give --width and --height (the pivot defaults to the "
                             "sensor centre) or the pivot with --xc and --yc")
        w = math.ceil(float(np.max(st.x))) + 1
        h = math.ceil(float(np.max(st.y))) + 1
        log.warning("no sensor size given: assuming %d x %d px from the stars' extent", w, h)
    if args.lon is None or args.lat is None:
        lon0, lat0 = vector_to_lonlat(unit_vector(st.lon, st.lat).mean(axis=0))
        lon0, lat0 = float(lon0), float(lat0)
    else:
        lon0, lat0 = args.lon, args.lat
    model0 = CameraModel(lon_deg=lon0, lat_deg=lat0, width=w, height=h, xc=args.xc, yc=args.yc,
                         pixel_um=args.pixel_um,
                         focal_mm=args.focal_mm if args.focal_mm else 600.0)
    floor = args.floor
    if floor is not None and floor != "estimate":
        try:
            floor = float(floor)
        except ValueError:
            raise InputError(f"--floor takes a number (px) or 'estimate', not {floor!r}") from None
    parity, sense, priors = args.parity, args.sense, None
    if args.prior:
        from zenith_astrometry.priors import load_priors, refuse_tiltmeter

        pr = refuse_tiltmeter(load_priors(args.prior, scale=args.prior_scale,
                                          pixel_um=args.pixel_um))
        priors = pr["priors"]
        parity = parity if parity is not None else pr["parity"]
        sense = sense if sense is not None else pr["sense"]
    sol = fit_cycle(table, model0, geodetic=args.geodetic, parity=parity, floor=floor,
                    sense=sense, mode=args.mode, clip=args.clip,
                    robust=not args.no_robust, frame_sigma_arcsec=args.frame_sigma,
                    fit_distortion=args.distortion, dbeta_constraint=args.dbeta_constraint,
                    priors=priors)
    if args.prior:
        sol.prior_source = pr
    tan = None
    if not args.no_tan:
        rej = np.asarray(sol.residuals["rejected"])
        tan = tan_comparison(table, (lon0, lat0), exclude=rej, width=w, height=h)
    doc = sol.to_dict()
    out = {
        "n_stars": doc["n_stars"],
        "n_input": len(table),
        "n_frames": doc["n_frames"],
        "rms_px": doc["rms_px"],
        "parameters": doc["parameters"],
        "sigma": doc["sigma"],
        "tan": None, "tan_sip": None, "tan_weighted": None, "tan_fix": None,
        "rejected": doc["rejected"],
        "station": doc["station"],
        "dov": doc["dov"],
        "error_parameters": doc["error_parameters"],
        "frames": doc["frames"],
        "rotation_sense": doc["rotation_sense"],
        "pivot_fixed": doc["pivot_fixed"],
        "dbeta_constraint": doc["dbeta_constraint"],
        "sigma_scale": doc["sigma_scale"],
        "frame_sigma_arcsec": doc["frame_sigma_arcsec"],
        "frame_sigma_estimated": doc["frame_sigma_estimated"],
        "floor_px": doc["floor_px"],
        "chi2_reduced": doc["chi2_reduced"],
        "mode": doc["mode"],
        "converged": doc["converged"],
        "notes": doc["notes"],
        "error_budget": doc["error_budget"],
        "systematic_budget": doc["systematic_budget"],
        "frame_sigma_east_arcsec": doc["frame_sigma_east_arcsec"],
        "frame_sigma_north_arcsec": doc["frame_sigma_north_arcsec"],
        "frame_components": doc["frame_components"],
        "priors": doc["priors"],
    }
    if tan is not None:
        td = tan.to_dict()
        out["tan"] = td.get("tan", {"rms_px": None})
        out["tan_sip"] = td["tan_sip"]
        out["tan_weighted"] = td.get("tan_weighted", {"rms_px": None})
        out["tan_fix"] = td["fix"]
        out["tan_proj_point"] = td["proj_point"]
    if args.json:
        emit_json(out)
        return 0
    _print_text(out, sol)
    return 0


def _fmt(v, nd=4):
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{nd}f}"


def _print_text(out, sol) -> None:
    st = out["station"]
    print(f"stars used {out['n_stars']} of {out['n_input']} in {out['n_frames']} frame(s); "
          f"rejected {len(out['rejected'])}; residual RMS {out['rms_px']:.4f} px per axis")
    print(f"station  Φ = {st['lat_deg']:.8f}° ± {st['sigma_lat_arcsec']:.4f}″   "
          f"Λ = {st['lon_deg']:.8f}° ± {st['sigma_lon_arcsec']:.4f}″ (on the sky; statistical)")
    print(f"σ (Φ / Λ on the sky): statistical {st['sigma_lat_stat_arcsec']:.4f}″ / "
          f"{st['sigma_lon_stat_arcsec']:.4f}″, systematic {st['sigma_lat_sys_arcsec']:.4f}″ / "
          f"{st['sigma_lon_sys_arcsec']:.4f}″, total {st['sigma_lat_total_arcsec']:.4f}″ / "
          f"{st['sigma_lon_total_arcsec']:.4f}″")
    for r in out["systematic_budget"].get("terms", []):
        print(f"  {r['term']:<14} σ {r['value']:.4g} {r['unit']:<6} → {r['sigma_lat_arcsec']:.4f}″"
              f" / {r['sigma_lon_arcsec']:.4f}″")
    if out["dov"]:
        d = out["dov"]
        print(f"deflection of the vertical  ξ = {d['xi_arcsec']:.4f}″ ± "
              f"{d['sigma_xi_arcsec']:.4f}″   η = {d['eta_arcsec']:.4f}″ ± "
              f"{d['sigma_eta_arcsec']:.4f}″")
    p, s = out["parameters"], out["sigma"]
    print(f"F = {p['focal_px']:.3f} ± {s['focal_px']:.3f} px (f = {p['focal_mm']:.4f} mm)   "
          f"θ₀ = {p['theta_deg']:.6f}° ± {s['theta_deg'] * 3600:.3f}″   parity {p['parity']:+d}"
          f"   sense {out['rotation_sense']:+d}")
    print(f"pivot ({p['xc']:.3f} ± {s['xc']:.3f}, {p['yc']:.3f} ± {s['yc']:.3f}) px"
          + ("  [fixed]" if out["pivot_fixed"] else ""))
    b = out["error_budget"]
    if "predicted" in b:
        print("station σ (Φ / Λ on the sky): predicted from the centroid σ "
              f"{b['predicted']['sigma_lat_arcsec']:.4f}″ / "
              f"{b['predicted']['sigma_lon_arcsec']:.4f}″, achieved "
              f"{b['achieved']['sigma_lat_arcsec']:.4f}″ / "
              f"{b['achieved']['sigma_lon_arcsec']:.4f}″")
    print(f"σ scale {out['sigma_scale']:.4f}, per-frame error σ_f = "
          f"{out['frame_sigma_arcsec']:.4f}″, reduced χ² {out['chi2_reduced']:.3f}")
    print("error parameters (relative to the nominal/initial model, like the paper's Table 5):")
    for row in sol.error_table():
        print(f"  {row['parameter']:<22} {row['value']:>12.4f} ± {_fmt(float(row['sigma']))} "
              f"{row['unit']}")
    if len(out["frames"]) > 1:
        print("frame  rotation   Δβ [″]        Φ − Φ̄ [″]   Λ − Λ̄ [″ sky]  n  rms [px]")
        cphi = math.cos(math.radians(st["lat_deg"]))
        for f in out["frames"]:
            dl = (f["lat_deg"] - st["lat_deg"]) * 3600
            dn = (f["lon_deg"] - st["lon_deg"]) * 3600 * cphi
            print(f"  {f['frame']!s:<5} {f['rotation_deg']:8.2f} {f['dbeta_arcsec']:8.3f} ± "
                  f"{f['sigma_dbeta_arcsec']:.3f} {dl:9.4f} {dn:11.4f} {f['n_stars']:4d} "
                  f"{f['rms_px']:.4f}")
    if out["tan"] is not None:
        print(f"TAN comparison (per-frame fits, same stars): TAN {_fmt(out['tan']['rms_px'])} px,"
              f" TAN-SIP {_fmt(out['tan_sip']['rms_px'])} px, weighted TAN "
              f"{_fmt(out['tan_weighted']['rms_px'])} px")
        if out["tan_fix"]:
            tf = out["tan_fix"]
            print(f"TAN-based fix ({tf['n_pairs']} opposite pairs): Φ = {tf['lat_deg']:.8f}°  "
                  f"Λ = {tf['lon_deg']:.8f}°")
    if out["priors"]:
        print("priors (the instrument's calibration carried from an earlier cycle, "
              f"{out['priors']['source']}):")
        for p in out["priors"]["parameters"]:
            print(f"  {p['parameter']:<9} prior {p['prior']:.6g} ± {p['sigma_prior']:.3g} → "
                  f"fitted {p['fitted']:.6g} ± {p['sigma_fitted']:.3g} {p['unit']}, moved "
                  f"{p['moved']:+.4g} ({p['moved_sigma']:+.2f}σ)")
    for n in out["notes"]:
        print(f"note: {n}")
