"""Reduce each frame as the camera completes it: the running station fix, its σ and the
per-frame plot in --out, and a message when --target-sigma is reached.

A frame (FITS, in name order) is taken when its writer has closed it (Linux inotify; else,
or with --no-inotify, when its size has been stable for --stable seconds) and its FITS
structure is complete (a partly written file is waited for, never read half).
fix.json and fix_per_frame.png in --out are replaced atomically after every frame; at the
end (--max-frames frames, --idle-timeout seconds without a new frame, or Ctrl-C) the
cycle's annotated frames, sidecars, plots and fix.json are written, as `reduce` writes
them. Progress and the running fix go to stderr; --json prints the final fix.json document
(with its "watch" section) on stdout. Pixels are 0-based, x = column.
"""

from __future__ import annotations

from zenith_astrometry.commands import (
    add_eop_argument,
    add_frame_input_arguments,
    add_prior_arguments,
    number,
)


def add_arguments(parser) -> None:
    parser.add_argument("folder", metavar="DIR", help="the folder the camera writes into")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output folder (running fix.json, plots, annotated frames)")
    parser.add_argument("--target-sigma", type=number(0, 3600, open_low=True, unit="arcsec"),
                        default=None, metavar="ARCSEC",
                        help="station σ (arcsec, the larger of Φ and Λ·cos Φ) at which to "
                        "say that the cycle is good enough")
    parser.add_argument("--stop-at-target", action="store_true",
                        help="stop watching when the target σ is reached")
    parser.add_argument("--max-frames", type=number(1, integer=True), default=None, metavar="N",
                        help="stop after N frames (e.g. the cycle's length)")
    parser.add_argument("--idle-timeout", type=number(0, 1e7, unit="s"), default=None, metavar="S",
                        help="stop when no new frame has completed for S seconds")
    parser.add_argument("--poll", type=number(0, 3600, open_low=True, unit="s"),
                        default=0.5, metavar="S",
                        help="polling interval (default 0.5 s)")
    parser.add_argument("--stable", type=number(0, 3600, unit="s"), default=1.0, metavar="S",
                        help="a file's size must stay unchanged this long where its "
                        "writer's close is not seen (default 1 s)")
    parser.add_argument("--no-inotify", action="store_true",
                        help="wait for a stable size (--stable) for every file, also for "
                        "those whose writer's close inotify reports (e.g. a camera that "
                        "closes and reopens a frame while writing it)")
    parser.add_argument("--config", metavar="FILE",
                        help="instrument TOML (docs/frames.md) with optional [solver] and "
                        "[reduce] tables (docs/cli.md)")
    parser.add_argument("--catalog", metavar="TABLE",
                        help="catalogue-star table (ECSV/FITS) instead of the catalogue store")
    add_frame_input_arguments(parser)
    add_eop_argument(parser)
    add_prior_arguments(parser)
    parser.add_argument("--json", action="store_true",
                        help="print the final fix.json document on stdout")


def run(args) -> int:
    import os

    from zenith_astrometry.chain import ChainOptions
    from zenith_astrometry.commands import (
        emit_json,
        frame_inputs,
        prior_options,
        read_catalog_table,
    )
    from zenith_astrometry.watch import watch

    # numeric options are checked by their argparse types (commands.number)
    cat = read_catalog_table(args.catalog)
    inputs = frame_inputs(args)
    opts = ChainOptions.from_config(args.config, catalog=cat, workers=1, inputs=inputs,
                                    eop=args.eop, **prior_options(args))
    res = watch(args.folder, args.out, opts, target_sigma_arcsec=args.target_sigma,
                max_frames=args.max_frames, idle_timeout_s=args.idle_timeout,
                poll_s=args.poll, stable_s=args.stable, stop_at_target=args.stop_at_target,
                close_events=not args.no_inotify)
    doc = res.document
    if args.json:
        emit_json(doc)
        return 0
    st = doc["station"]
    w = doc["watch"]
    print(f"{doc['n_frames']} frame(s) fitted, {len(doc['skipped'])} skipped; "
          f"Φ = {st['lat_deg']:.8f}° ± {st['sigma_lat_arcsec']:.4f}″   "
          f"Λ = {st['lon_deg']:.8f}° ± {st['sigma_lon_arcsec']:.4f}″")
    if w["target_sigma_arcsec"] is not None:
        print("target σ reached after frame " + str(w["target_reached_at_frame"])
              if w["target_reached"] else "target σ not reached")
    print(f"wrote {len(res.written)} file(s) to {os.path.abspath(args.out)}")
    return 0
