"""A generic pipeline stage: solve frames and write annotated FITS plus WCS sidecar files.

For every frame: the annotated FITS (input untouched; TAN-SIP WCS, ZA_ keywords, ZA_STARS,
ZA_TAN), a SCAMP-style .head (TPV polynomials, read by SWarp and SCAMP) and an
astrometry.net-style .wcs (TAN-SIP), each with its approximation error against the camera
model. Sources come from our extraction, or per frame from a SExtractor FITS_LDAC /
ASCII_HEAD catalogue or an astrometry.net .axy/.xyls/.corr file (--sources, in the order of
the frames).
"""

from __future__ import annotations

import logging
import sys

from zenith_astrometry.commands import (
    add_eop_argument,
    add_prior_arguments,
    emit_json,
    number,
    parse_numbers,
    prior_options,
    progress,
)
from zenith_astrometry.exceptions import InputError

log = logging.getLogger(__name__)


def add_arguments(parser):
    parser.add_argument("frames", nargs="+", metavar="FRAME", help="frames (FITS)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    parser.add_argument("--sources", nargs="+", metavar="FILE",
                        help="one source list per frame (SExtractor FITS_LDAC/ASCII_HEAD, "
                             "astrometry.net .axy/.xyls/.corr; 1-based pixels converted)")
    parser.add_argument("--config", metavar="FILE", help="instrument TOML file")
    parser.add_argument("--cycle", action="store_true",
                        help="solve all frames jointly as one turntable cycle (default: each "
                             "frame on its own)")
    add_prior_arguments(parser)
    parser.add_argument("--radec", metavar="RA,DEC",
                        help="approximate field centre (ICRS deg) for identification")
    parser.add_argument("--scale", type=number(0, 3600, open_low=True, unit="arcsec/px"),
                        metavar="ARCSEC_PER_PX",
                        help="approximate plate scale (±3 %%)")
    parser.add_argument("--sip-order", type=number(1, 7, integer=True), default=3, metavar="N",
                        help="TAN-SIP order of the written WCS and .wcs sidecar (default 3)")
    parser.add_argument("--tpv-order", type=number(1, 7, integer=True), default=3, metavar="N",
                        help="TPV polynomial order of the .head sidecar (default 3)")
    add_eop_argument(parser)
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an earlier run's results in --out (as a whole, at the "
                        "end); without it such a folder is refused before any computation")
    parser.add_argument("--workers", type=number(1, 1024, integer=True), default=None, metavar="N",
                        help="processes for the per-frame work (default: one per core)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def _radec(text):
    if text is None:
        return None
    return parse_numbers(text, "--radec", ("RA", "declination"),
                         {"RA": (-360.0, 360.0), "declination": (-90.0, 90.0)},
                         form="RA,DEC")


def run(args) -> int:
    from zenith_astrometry import chain

    if args.sources is not None and len(args.sources) != len(args.frames):
        raise InputError(f"--sources names {len(args.sources)} files for "
                         f"{len(args.frames)} frames (one per frame, in the same order)")
    opts = chain.ChainOptions.from_config(args.config, radec=_radec(args.radec),
                                          scale_arcsec=args.scale, sip_order=args.sip_order,
                                          tpv_order=args.tpv_order, progress=progress(args),
                                          overwrite=args.overwrite, workers=args.workers,
                                          eop=args.eop, **prior_options(args))
    doc = chain.annotate_frames(args.frames, args.out, opts, sources=args.sources,
                                cycle=args.cycle)
    frames_out, skipped = doc["frames"], doc["skipped"]
    failed = "zenith-astrometry annotate: error: no frame could be solved"
    if not frames_out:  # the failure's error object, within the one JSON document
        doc.update(error=failed, command="annotate")
    if args.json:
        emit_json(doc)
    else:
        for f in frames_out:
            tpv = f.get("tpv_max_error_px")     # none without the sidecars
            print(f"{f['file']} -> {f['out']}: {f['n_stars']} stars, rms {f['rms_px']:.3f} px; "
                  f"TAN-SIP err {f['sip_max_error_px']:.3g} px"
                  + ("" if tpv is None else f", TPV err {tpv:.3g} px"))
        for s in skipped:
            print(f"{s['file']}: skipped: {s['reason']}")
    if not frames_out:
        print(failed, file=sys.stderr)
        return 2
    return 0
