"""Reduce many cycles (a night of one station, or many stations) on dask.distributed.

Frames found in the given folders are grouped into cycles by station, time gaps and the
turntable-angle sequence (or by a manifest), extracted in parallel (one task per frame) and
solved once per cycle; a failing cycle is reported with its reason while the others finish.
Writes one folder per cycle (annotated frames, fix.json), cycles.ecsv/cycles.csv (Φ, Λ, ξ, η
with σ, star counts, rms), campaign.json and fix_vs_time.png into --out.
"""

from __future__ import annotations

import logging
import os
import sys

from zenith_astrometry.commands import (
    add_eop_argument,
    add_frame_input_arguments,
    add_prior_arguments,
    emit_json,
    frame_inputs,
    number,
    prior_options,
    progress,
)
from zenith_astrometry.exceptions import InputError

log = logging.getLogger(__name__)


def add_arguments(parser):
    parser.add_argument("inputs", nargs="+", metavar="DIR",
                        help="folders (or files) holding the frames (FITS)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--workers", type=number(0, 1024, integer=True), default=None, metavar="N",
                       help="worker processes of a local Dask cluster (default: the number "
                            "of cores); 0 runs serially without Dask")
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="address of an existing dask.distributed scheduler, "
                            "e.g. tcp://127.0.0.1:8786")
    parser.add_argument("--manifest", metavar="FILE",
                        help="CSV/ECSV (columns file, cycle[, station]) or JSON "
                             "{\"cycles\": {name: [files]}} naming the cycles")
    parser.add_argument("--max-gap", type=number(0, 1e7, open_low=True, unit="s"),
                        default=None, metavar="SECONDS",
                        help="a longer gap between frames starts a new cycle "
                             "(default: 5 x the median gap, at least 60 s)")
    parser.add_argument("--config", metavar="FILE", help="instrument TOML file")
    add_frame_input_arguments(parser)
    add_eop_argument(parser)
    add_prior_arguments(parser)
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an earlier run's results in --out (as a whole, at the "
                             "end)")
    parser.add_argument("--dashboard", metavar="ADDRESS", default=None,
                        help="address of the local Dask cluster's dashboard (default "
                             "127.0.0.1 on a free port; ':8787' for every interface; 'none')")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--json", action="store_true",
                        help="print the campaign summary as JSON on stdout")


def run(args) -> int:
    from zenith_astrometry import atomic, campaign

    # the output folder first: a read-only or occupied --out fails before any work
    atomic.check_output_folder(args.out, overwrite=args.overwrite, owner="campaign")
    skipped = []
    if args.manifest:
        cycles = campaign.read_manifest(args.manifest)
    else:
        files = campaign.find_frames(args.inputs)
        infos, skipped = campaign.scan_frames(files, args.config)
        for k in skipped:
            log.warning("skipped %s: %s", k["file"], k["reason"])
        cycles = campaign.group_cycles(infos, max_gap_s=args.max_gap)
    if not cycles:
        raise InputError("no cycle found" + (f" ({len(skipped)} frame(s) unreadable, e.g. "
                                             f"{skipped[0]['reason']})" if skipped else ""))
    for c in cycles:
        log.info("cycle %s: %d frames (%s)%s", c.name, len(c.files), c.station,
                 "; " + "; ".join(c.notes) if c.notes else "")
    workers = args.workers if args.workers is not None else (os.cpu_count() or 1)
    inputs = frame_inputs(args)
    options = {"prepare": {"instrument": args.config, "keep_data": False, "inputs": inputs,
                           "eop": args.eop, **prior_options(args)}}
    summary = campaign.run_campaign(cycles, args.out, workers=workers,
                                    scheduler=args.scheduler, progress=progress(args),
                                    options=options, overwrite=args.overwrite,
                                    dashboard=args.dashboard, skipped_files=skipped)
    failed = "zenith-astrometry campaign: error: no cycle could be solved"
    if summary["n_ok"] == 0:  # the failure's error object, within the one JSON document
        summary = {**summary, "error": failed, "command": "campaign"}
    if args.json:
        emit_json(summary)
    else:
        for c in summary["cycles"]:
            if c["status"] == "ok":
                print(f"{c['cycle']}: Φ = {c['lat_deg']:.7f}° ± {c['sigma_lat_arcsec']:.3f}\"  "
                      f"Λ = {c['lon_deg']:.7f}° ± {c['sigma_lon_arcsec']:.3f}\"  "
                      f"{c['n_stars']} stars, rms {c['rms_px']:.3f} px")
            else:
                print(f"{c['cycle']}: FAILED: {c['reason']}")
        print(f"{summary['n_ok']} of {summary['n_cycles']} cycles solved in "
              f"{summary['wall_s']:.1f} s ({summary['mode']}); " +
              (f"table {summary['table']}" if summary.get("written") else
               f"nothing written ({summary['out_dir']} as it was)"))
        if summary.get("exchange"):
            print(f"exchange table {summary['exchange']}, GeoJSON {summary['geojson']}")
        for night, path in (summary.get("reports") or {}).items():
            print(f"report of the night of {night}: {path}")
    if summary["n_ok"] == 0:
        print(failed, file=sys.stderr)
        return 2
    return 0
