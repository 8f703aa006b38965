"""Calibrate the tiltmeters: scale factor and axis orientation of each from a calibration run.

A calibration run is several cycles at one station between which the turntable's rotation
axis was tilted on purpose (or re-levelled). Each cycle is fitted with the tiltmeter
readings set to zero, which gives the direction of the rotation axis from the star images;
a least-squares adjustment of all frames' readings against those directions gives each
tiltmeter's scale factor, axis orientation and zero offset with their uncertainties, the
plumb line of the run and each cycle's tilt (docs/tilt-calibration.md). The result is an
instrument-file fragment: the new [tiltmeter] table (the --config file's table composed
with the calibration), written with --out.

Inputs: star tables (CSV/ECSV, one cycle each: columns x, y, lon, lat, frame, rotation,
sigma, tilt_x, tilt_y — the readings through the --config file's [tiltmeter] table), or
frames (FITS), grouped into cycles by station, time gaps and the turntable-angle sequence
(as campaign does) and reduced through the chain.
"""

from __future__ import annotations

import logging
import math
import os

from zenith_astrometry.commands import number

log = logging.getLogger(__name__)

TABLE_EXT = (".ecsv", ".csv")


def add_arguments(parser) -> None:
    parser.add_argument("inputs", nargs="*", metavar="FRAMES-or-STAR-TABLES",
                        help="star tables (.ecsv/.csv, one cycle each) or frames / folders "
                        "of frames (FITS; grouped into cycles); none with --plan: the "
                        "design's predicted σ only")
    parser.add_argument("--plan", nargs=2, metavar=("CYCLES", "TILT"), default=None,
                        help="a planned design: CYCLES tilted cycles of TILT arcsec at evenly "
                        "spaced azimuths; prints the σ of scale and orientation it will give "
                        "and whether it reaches the goal (0.1 %% and 0.05° at 3σ), with the "
                        "smallest tilt that does (docs/tilt-calibration.md)")
    parser.add_argument("--frames", type=number(2, 10000, integer=True), default=16,
                        metavar="K", help="--plan: frames per cycle (16)")
    parser.add_argument("--axis-sigma", type=number(0, 3600, unit="arcsec"), default=None,
                        metavar="ARCSEC",
                        help="--plan: σ per axis of one cycle's axis direction from its images "
                        "(e.g. a typical cycle's sigma_lat_arcsec); default the [budget] "
                        "frame_sigma_arcsec / √K (conservative)")
    parser.add_argument("--config", metavar="FILE",
                        help="instrument TOML file (docs/frames.md): the [tiltmeter] table the "
                        "readings were corrected with, and the reading of the frames")
    parser.add_argument("--out", metavar="FILE",
                        help="write the instrument-file fragment (the new [tiltmeter] table, "
                        "TOML) here")
    parser.add_argument("--width", type=number(1, integer=True), default=None,
                        help="sensor width (px) for star tables (default: from the stars)")
    parser.add_argument("--height", type=number(1, integer=True),
                        default=None, help="sensor height (px)")
    parser.add_argument("--focal-mm", type=number(field="focal_mm"), default=None,
                        help="nominal focal length for star tables (mm; default: the "
                        "--config file's, else from the data)")
    parser.add_argument("--pixel-um", type=number(field="pixel_x_um"), default=None,
                        help="pixel size for star tables (µm; default: the --config file's, "
                        "else 9)")
    parser.add_argument("--reading-sigma", type=number(0, 3600, open_low=True, unit="arcsec"),
                        default=None, metavar="ARCSEC",
                        help="tiltmeter noise per reading (arcsec); default: estimated")
    parser.add_argument("--cycle-sigma", type=number(0, 3600, unit="arcsec"), default=None,
                        metavar="ARCSEC",
                        help="σ of an error common to a cycle and independent between cycles "
                        "(anomalous refraction common to a cycle, a wandering station), added "
                        "to every axis direction; default: estimated from the run")
    parser.add_argument("--max-gap", type=number(0, 1e7, open_low=True, unit="s"),
                        default=None, metavar="SECONDS",
                        help="frames: a longer gap starts a new cycle (default: 5 x the "
                        "median gap, at least 60 s)")
    parser.add_argument("--eop", metavar="FILE",
                        help="frames: UT1−UTC and polar motion from this IERS file "
                        "(finals2000A / Bulletin A or EOP C04 / Bulletin B; offline)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--json", action="store_true",
                        help="print one JSON document (docs/cli.md, section calibrate-tilt)")


def _is_table(path):
    return path.lower().endswith(TABLE_EXT)


def _table_cycles(paths, args, cfg):
    import numpy as np

    from zenith_astrometry.camera import CameraModel, unit_vector, vector_to_lonlat
    from zenith_astrometry.commands.fit_stars import read_star_table
    from zenith_astrometry.exceptions import InputError

    defaults = cfg.get("defaults", {})
    focal = args.focal_mm or defaults.get("focal_mm")
    pixel = args.pixel_um or defaults.get("pixel_x_um") or 9.0
    out = []
    for p in paths:
        t = read_star_table(p)
        missing = [c for c in ("x", "y", "lon", "lat", "frame", "rotation", "tilt_x", "tilt_y")
                   if c not in t.colnames]
        if missing:
            raise InputError(f"{p}: the star table lacks the column(s) {', '.join(missing)} "
                             "(a calibration cycle needs them)")
        if (args.width is None) != (args.height is None):
            raise InputError("give both --width and --height")
        w, h = args.width, args.height
        if w is None:
            w = math.ceil(float(np.max(np.asarray(t["x"], float)))) + 1
            h = math.ceil(float(np.max(np.asarray(t["y"], float)))) + 1
            log.warning("%s: no sensor size given: assuming %d x %d px from the stars' "
                        "extent", p, w, h)
        lon0, lat0 = vector_to_lonlat(unit_vector(np.asarray(t["lon"], float),
                                                  np.asarray(t["lat"], float)).mean(axis=0))
        model0 = CameraModel(lon_deg=float(lon0), lat_deg=float(lat0), width=w, height=h,
                             pixel_um=float(pixel), focal_mm=float(focal or 600.0))
        out.append((os.path.basename(p), t, model0, {}))
    return out


def _frame_cycles(paths, args):
    import tempfile

    import numpy as np

    from zenith_astrometry import campaign
    from zenith_astrometry.exceptions import InputError
    from zenith_astrometry.reduce import reduce_cycle

    files = campaign.find_frames(paths)
    if not files:
        raise InputError("no frames found in the inputs")
    infos = [campaign.header_info(f, args.config) for f in files]
    cycles = campaign.group_cycles(infos, max_gap_s=args.max_gap)
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for c in cycles:
            log.info("cycle %s: %d frames", c.name, len(c.files))
            res = reduce_cycle(c.files, os.path.join(tmp, c.name), args.config,
                               progress=not args.no_progress, write=False)
            sol = res.solution
            t = sol.residuals[~np.asarray(sol.residuals["rejected"])]
            out.append((c.name, t, sol.nominal, {"floor": "estimate"}))
    return out


def run(args) -> int:
    from zenith_astrometry.commands import emit_json
    from zenith_astrometry.exceptions import InputError
    from zenith_astrometry.frames import Tiltmeter
    from zenith_astrometry.reduce import load_config
    from zenith_astrometry.tiltcal import calibrate, cycle_axes

    cfg, _, _ = load_config(args.config)
    current = Tiltmeter.from_table(cfg.get("tiltmeter", {}))
    if args.out and args.config and os.path.abspath(args.out) == os.path.abspath(args.config):
        raise InputError("--out must not overwrite the --config file (inputs are never "
                         "modified): write the fragment elsewhere and merge it")
    if args.out:
        from zenith_astrometry import atomic

        atomic.check_output_file(args.out, inputs=[*args.inputs, args.config, args.eop],
                                 what="--out")
    if args.reading_sigma is not None and not args.reading_sigma > 0:
        raise InputError("--reading-sigma must be positive (arcsec)")
    if args.cycle_sigma is not None and not args.cycle_sigma >= 0:
        raise InputError("--cycle-sigma must be 0 or positive (arcsec)")
    plan = _plan(args, cfg) if args.plan is not None else None
    if not args.inputs:
        if plan is None:
            raise InputError("give the frames or star tables of a calibration run (or --plan "
                             "CYCLES TILT for a design's predicted σ)")
        if args.json:
            emit_json({"plan": plan})
        else:
            _print_plan(plan)
        return 0
    tables = [p for p in args.inputs if _is_table(p)]
    frames = [p for p in args.inputs if not _is_table(p)]
    if tables and frames:
        raise InputError("give star tables or frames, not both")
    if tables and args.eop:
        raise InputError("--eop applies to frames: star tables carry their apparent places "
                         "(reduce them again with --eop)")
    if tables:
        runs = _table_cycles(tables, args, cfg)
    else:
        from zenith_astrometry.apparent import use_eop_file

        with use_eop_file(args.eop):
            runs = _frame_cycles(frames, args)
    axes = cycle_axes(runs)
    for a in axes:
        log.info("cycle %s: axis at Λ = %.7f°, Φ = %.7f° (%d stars)", a.name, a.lon_deg,
                 a.lat_deg, a.n_stars)
    cal = calibrate(axes, current, reading_sigma_arcsec=args.reading_sigma,
                    cycle_sigma_arcsec=args.cycle_sigma)
    fragment = cal.fragment()
    if args.out:
        from zenith_astrometry import atomic

        atomic.write_text(args.out, fragment)
    doc = cal.to_dict()
    doc["plan"] = plan
    doc["inputs"] = list(args.inputs)
    doc["config"] = args.config
    doc["fragment"] = fragment
    doc["fragment_file"] = args.out
    if args.json:
        emit_json(doc)
        return 0
    if plan is not None:
        _print_plan(plan)
    _print_text(cal, args.out)
    return 0


def _plan(args, cfg) -> dict:
    """The --plan design's predicted σ (tiltcal.design_sigma), the [budget] of --config."""
    from zenith_astrometry.exceptions import InputError
    from zenith_astrometry.tiltcal import design_sigma

    try:
        c, t = int(args.plan[0]), float(args.plan[1])
    except ValueError:
        raise InputError(f"--plan needs CYCLES (an integer) and TILT (arcsec), not "
                         f"{' '.join(args.plan)!r}") from None
    if c < 2 or not (math.isfinite(t) and t > 0):
        raise InputError("--plan needs at least 2 tilted cycles and a positive tilt (arcsec)")
    return design_sigma(c, t, frames_per_cycle=args.frames, axis_sigma_arcsec=args.axis_sigma,
                        cycle_sigma_arcsec=args.cycle_sigma,
                        reading_sigma_arcsec=(0.05 if args.reading_sigma is None
                                              else args.reading_sigma),
                        budget=cfg.get("budget"))


def _verdict(d) -> str:
    ok = "reaches" if d["meets_goal"] else "does NOT reach"
    return (f"σ(scale) {100 * d['sigma_scale']:.3f} %, σ(orientation) "
            f"{d['sigma_rotation_deg']:.4f}°: {ok} the goal ({100 * d['goal_scale']:.2g} % and "
            f"{d['goal_rotation_deg']:.2g}° at {d['goal_sigmas']:.0f}σ); with "
            f"{d['n_tilted']} cycles the tilt must be ≥ {d['required_tilt_arcsec']:.0f}″, at "
            f"{d['tilt_arcsec']:.0f}″ at least {d['required_cycles']} cycles are needed")


def _print_plan(plan) -> None:
    print(f"planned run: {plan['n_tilted']} tilted cycles of {plan['tilt_arcsec']:g}″, "
          f"{plan['frames_per_cycle']} frames each; axis direction σ "
          f"{plan['axis_sigma_arcsec']:.3g}″ per cycle, error common to a cycle "
          f"{plan['cycle_sigma_arcsec']:.3g}″, tiltmeter noise {plan['reading_sigma_arcsec']:.3g}″")
    print("  predicted " + _verdict(plan))


def _print_text(cal, out) -> None:
    p, s = cal.parameters, cal.sigma
    print(f"tiltmeter calibration: {len(cal.cycles)} cycles, {cal.n_frames} frames")
    print("cycle            tilt east [″]        tilt north [″]      reading rms [″]")
    for c in cal.cycles:
        print(f"  {c['name']:<14} {c['tilt_east_arcsec']:9.3f} ± {c['sigma_tilt_east_arcsec']:.3f}"
              f"   {c['tilt_north_arcsec']:9.3f} ± {c['sigma_tilt_north_arcsec']:.3f}"
              f"   {c['reading_rms_arcsec']:.4f}")
    print("relative to the current [tiltmeter] table:")
    for ax in ("x", "y"):
        print(f"  tiltmeter {ax.upper()}: sensitivity {p['g_' + ax]:.5f} ± {s['g_' + ax]:.5f}, "
              f"axis {p['phi_' + ax + '_deg']:+.4f}° ± {s['phi_' + ax + '_deg']:.4f}°, "
              f"zero {p['zero_' + ax + '_arcsec']:+.4f}″ ± {s['zero_' + ax + '_arcsec']:.4f}″")
    st = cal.station
    print(f"plumb line of the run: Φ = {st['lat_deg']:.8f}° ± {st['sigma_lat_arcsec']:.4f}″, "
          f"Λ = {st['lon_deg']:.8f}° ± {st['sigma_lon_arcsec']:.4f}″ (on the sky)")
    print(f"tiltmeter noise σ_t = {cal.reading_sigma_arcsec:.4f}″ per reading; error common "
          f"to a cycle {cal.cycle_sigma_arcsec:.4f}″ per axis")
    print(cal.fragment().rstrip())
    if out:
        print(f"fragment written to {out}")
    g = cal.goal()
    t = g["three_sigma"]
    print(f"goal ({100 * g['goal_scale']:.2g} % and {g['goal_rotation_deg']:.2g}° at "
          f"{g['goal_sigmas']:.0f}σ): {'reached' if g['met'] else 'NOT reached'} — 3σ of "
          f"scale_x {100 * t['scale_x']:.3f} %, scale_y {100 * t['scale_y']:.3f} %, "
          f"rotation_x {t['rotation_x_deg']:.4f}°, rotation_y {t['rotation_y_deg']:.4f}°")
    if g["design"] is not None:
        print("  this run's design with its own σ: " + _verdict(g["design"]))
    for n in cal.notes:
        print(f"note: {n}")
