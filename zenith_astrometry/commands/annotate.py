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
import os
import sys

from zenith_astrometry.commands import emit_json, progress
from zenith_astrometry.exceptions import InputError, ZenithError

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
    parser.add_argument("--radec", metavar="RA,DEC",
                        help="approximate field centre (ICRS deg) for identification")
    parser.add_argument("--scale", type=float, metavar="ARCSEC_PER_PX",
                        help="approximate plate scale (±3 %%)")
    parser.add_argument("--sip-order", type=int, default=3, metavar="N",
                        help="TAN-SIP order of the written WCS and .wcs sidecar (default 3)")
    parser.add_argument("--tpv-order", type=int, default=3, metavar="N",
                        help="TPV polynomial order of the .head sidecar (default 3)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def _radec(text):
    if text is None:
        return None
    try:
        ra, dec = (float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"--radec wants RA,DEC in degrees, not {text!r}") from None
    return ra, dec


def run(args) -> int:
    from tqdm import tqdm

    from zenith_astrometry import stage

    if args.sources is not None and len(args.sources) != len(args.frames):
        raise InputError(f"--sources names {len(args.sources)} files for "
                         f"{len(args.frames)} frames (one per frame, in the same order)")
    radec = _radec(args.radec)
    common = {"instrument": args.config, "radec": radec, "scale_arcsec": args.scale}
    os.makedirs(args.out, exist_ok=True)
    frames_out, skipped = [], []
    groups = ([list(range(len(args.frames)))] if args.cycle
              else [[i] for i in range(len(args.frames))])
    bar = tqdm(total=len(args.frames), desc="annotate", unit="frame", file=sys.stderr,
               disable=not progress(args))
    for group in groups:
        prepared = []
        for i in group:
            try:
                prepared.append(stage.prepare_frame(
                    args.frames[i], sources=None if args.sources is None else args.sources[i],
                    **common))
            except ZenithError as exc:
                log.warning("%s skipped: %s", args.frames[i], exc)
                skipped.append({"file": args.frames[i], "reason": str(exc)})
        if not prepared:
            bar.update(len(group))
            continue
        try:
            result = stage.solve_cycle(prepared, sip_order=args.sip_order)
            written = stage.write_cycle(result, args.out, skipped=None,
                                        tpv_order=args.tpv_order, fix_json=args.cycle)
        except ZenithError as exc:
            for p in prepared:
                log.warning("%s skipped: %s", p.name, exc)
                skipped.append({"file": p.name, "reason": str(exc)})
            continue
        finally:
            bar.update(len(group))
        frames_out.extend(written)
    bar.close()
    doc = {"out": os.path.abspath(args.out), "mode": "cycle" if args.cycle else "per-frame",
           "frames": frames_out, "skipped": skipped}
    failed = "zenith-astrometry annotate: error: no frame could be solved"
    if not frames_out:  # the failure's error object, within the one JSON document
        doc.update(error=failed, command="annotate")
    if args.json:
        emit_json(doc)
    else:
        for f in frames_out:
            print(f"{f['file']} -> {f['out']}: {f['n_stars']} stars, rms {f['rms_px']:.3f} px; "
                  f"TAN-SIP err {f['sip_max_error_px']:.3g} px, TPV err "
                  f"{f['tpv_max_error_px']:.3g} px")
        for s in skipped:
            print(f"{s['file']}: skipped: {s['reason']}")
    if not frames_out:
        print(failed, file=sys.stderr)
        return 2
    return 0
