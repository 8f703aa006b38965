"""Simulate a digital zenith camera cycle: FITS frames and truth.json.

Writes ``frame_NN.fits`` (16-bit, the header conventions of docs/frames.md), ``truth.json``
(the physical truth: astronomical and geodetic station, camera, error factors, per-frame
Δβ, tilt, times; docs/simulator.md lists every key) and ``truth_stars.ecsv`` (each rendered
star's true mid-exposure pixel and apparent direction) into the output folder.
"""

from __future__ import annotations

import time

from zenith_astrometry.commands import number


def add_arguments(parser):
    from zenith_astrometry.simulate import SCENARIOS

    parser.add_argument("--scenario", default="paper", choices=sorted(SCENARIOS),
                        help="named set-up (default: paper); see docs/simulator.md")
    parser.add_argument("--out", required=True, help="output folder (created)")
    parser.add_argument("--seed", type=number(0, 2**32 - 1, integer=True),
                        default=0, help="random seed (default 0)")
    parser.add_argument("--size", type=number(64, 16384, integer=True, unit="px"), default=None,
                        help="sensor size N (N x N px) instead of the scenario's")
    parser.add_argument("--keep", choices=("field", "scale"), default="field",
                        help="with --size: keep the field of view (shorter focal length, "
                        "default) or the plate scale (smaller field)")
    parser.add_argument("--positions", type=int, choices=(2, 8, 16), default=None,
                        help="frames per cycle (default: the scenario's)")
    parser.add_argument("--direction", choices=("cw", "ccw", "cw+ccw"), default=None,
                        help="turntable direction (16 positions are always cw+ccw)")
    parser.add_argument("--timesys", choices=("UTC", "TAI", "GPS", "TT"), default=None,
                        help="time scale of the header's DATE-OBS / DATE-AVG")
    parser.add_argument("--start", default=None,
                        help="true UTC start of the first exposure (ISO), default the "
                        "scenario's")
    parser.add_argument("--synthetic-stars", action="store_true",
                        help="random stars instead of the catalogue (no catalogue needed)")
    parser.add_argument("--workers", type=number(1, 1024, integer=True), default=None,
                        help="rendering processes (default: up to 2)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--json", action="store_true", help="print a JSON summary on stdout")


def run(args) -> int:
    import logging
    import os

    from zenith_astrometry.commands import emit_json, progress
    from zenith_astrometry.exceptions import InputError
    from zenith_astrometry.simulate import scenario, simulate_cycle, synthetic_star_field

    t0 = time.perf_counter()
    over = {}
    if args.positions is not None:
        over["positions"] = args.positions
        if args.direction is None:
            over["direction"] = "cw+ccw" if args.positions == 16 else "cw"
    if args.direction is not None:
        over["direction"] = args.direction
    if args.timesys is not None:
        over["timesys"] = args.timesys
    if args.start is not None:
        over["start_utc"] = args.start
    if args.seed < 0:
        raise InputError("--seed must be a non-negative integer")
    sc = scenario(args.scenario, size=args.size, keep=args.keep, **over)
    stars = synthetic_star_field(sc, seed=args.seed) if args.synthetic_stars else None
    cyc = simulate_cycle(sc, args.out, seed=args.seed, stars=stars, workers=args.workers,
                         progress=progress(args))
    wall = time.perf_counter() - t0
    tr = cyc.truth
    if args.json:
        emit_json({
            "scenario": sc.name,
            "out": os.path.abspath(args.out),
            "files": [os.path.abspath(f) for f in cyc.files],
            "truth": os.path.abspath(cyc.truth_path),
            "n_frames": len(cyc.files),
            "station": {k: tr["station"][k] for k in ("lat_deg", "lon_deg", "geodetic_lat_deg",
                                                      "geodetic_lon_deg")},
            "wall_s": wall,
        })
    else:
        st = tr["station"]
        logging.getLogger(__name__).info(
            "simulated %d frames of scenario %s into %s in %.1f s (truth: Φ = %.6f°, "
            "Λ = %.6f°)", len(cyc.files), sc.name, args.out, wall, st["lat_deg"], st["lon_deg"])
    return 0
