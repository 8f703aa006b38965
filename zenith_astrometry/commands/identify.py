"""Identify the stars of one frame: extraction (or a source list) and catalogue matching.

  zenith-astrometry identify FRAME [--config FILE] [--wcs-hint FILE | --radec RA,DEC
      [--radius DEG]] [--scale ARCSEC_PER_PX] [--scale-tolerance FRAC]
      [--method sep|photutils] [--sources FILE] [--plot PNG] --json

Starts, in this order: ``--radec`` (approximate field centre, ICRS deg) with ``--scale``
(approximate plate scale, ±3 %; default from FOCALLEN and XPIXSZ) — rotation and parity
unknown; ``--wcs-hint`` (a FITS header with a celestial WCS, e.g. astrometry.net's
``.wcs``); a celestial WCS in the frame's own header; site + time + focal length + pixel
size from the header or ``--config`` (the zenith-camera case). Write a negative declination
as ``--radec=182.0,-15.9``. Pixels are 0-based, x the column.
"""

from __future__ import annotations

import logging
import os
import sys

from zenith_astrometry.commands import emit_json, number, parse_numbers
from zenith_astrometry.exceptions import InputError

log = logging.getLogger(__name__)


def add_arguments(parser) -> None:
    parser.add_argument("frame", help="FITS, PNG or TIFF frame")
    parser.add_argument("--config", metavar="FILE", help="instrument TOML file (docs/frames.md)")
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--wcs-hint", metavar="FILE", help="FITS header with an approximate WCS")
    g.add_argument("--radec", metavar="RA,DEC", help="approximate field centre, ICRS deg")
    parser.add_argument("--scale", type=number(0, 3600, open_low=True, unit="arcsec/px"),
                        metavar="ARCSEC_PER_PX",
                        help="approximate plate scale (±3 %%, or --scale-tolerance)")
    parser.add_argument("--scale-tolerance", type=number(0, 1, open_low=True, open_high=True),
                        metavar="FRAC", default=0.03,
                        help="relative uncertainty of the plate scale (default 0.03; "
                             "e.g. 0.1 for ±10 %%)")
    parser.add_argument("--radius", type=number(0, 180, open_low=True, unit="deg"), metavar="DEG",
                        help="with --radec: how far the true centre may be from it (deg; "
                             "default a quarter of the field width); a search wider than "
                             "half the field diagonal is tiled")
    parser.add_argument("--time", metavar="ISO",
                        help="mid-exposure time, UTC (overrides the header/instrument file)")
    parser.add_argument("--site", metavar="LAT,LON,HEIGHT",
                        help="station: geodetic deg, deg east, m (write --site=-33.9,-70.7,2500)")
    parser.add_argument("--focal-mm", type=number(field="focal_mm"),
                        metavar="MM", help="nominal focal length")
    parser.add_argument("--pixel-um", type=number(field="pixel_x_um"),
                        metavar="UM", help="pixel size (µm)")
    parser.add_argument("--rotation", type=number(field="rotation_deg"), metavar="DEG",
                        help="nominal turntable angle β (deg; ROTANGLE)")
    parser.add_argument("--method", choices=("sep", "photutils"), default="sep",
                        help="extraction engine (default sep)")
    parser.add_argument("--sources", metavar="FILE",
                        help="use this source list (SExtractor FITS_LDAC/ASCII_HEAD, "
                             "astrometry.net .axy/.xyls/.corr) instead of extracting")
    parser.add_argument("--sources-hdu", metavar="N",
                        help="the table of --sources to read (HDU index or EXTNAME) when the "
                             "file has several (default: the FITS_LDAC table of the frame's "
                             "image HDU)")
    parser.add_argument("--threshold", type=number(0, 1000, open_low=True), default=5.0,
                        help="detection threshold in σ of the frame's filtered noise (5)")
    parser.add_argument("--epoch", type=number(1900, 2100, unit="yr"), metavar="YEAR",
                        help="epoch (Julian year) for catalogue proper motions when the frame "
                             "has no time (default: the catalogue epoch)")
    parser.add_argument("--mag-limit", type=number(-2, 25, unit="mag"),
                        metavar="M", help="faintest catalogue mag")
    parser.add_argument("--sip-order", type=number(1, 7, integer=True), metavar="N",
                        help="TAN-SIP order of the final fit (default: from the match count)")
    parser.add_argument("--store", metavar="DIR", help="catalogue store folder")
    parser.add_argument("--wcs-out", metavar="FILE", help="write the fitted WCS (FITS header)")
    parser.add_argument("--plot", metavar="PNG",
                        help="write an overview: detections, identified stars, residuals")
    parser.add_argument("--json", action="store_true", help="one JSON document on stdout")


def _parse_radec(text):
    ra, dec = parse_numbers(text, "--radec", ("RA", "declination"),
                            {"RA": (-360.0, 360.0), "declination": (-90.0, 90.0)},
                            form="RA,DEC")
    return ra % 360.0, dec


def _read_wcs(path):
    import warnings

    from astropy.io import fits
    from astropy.wcs import WCS, FITSFixedWarning

    if not os.path.exists(path):
        raise InputError(f"WCS hint {path} does not exist")
    try:
        hdr = fits.getheader(path)
    except OSError as exc:
        raise InputError(f"{path}: not a FITS header ({exc})") from None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FITSFixedWarning)
        w = WCS(hdr)
    if not w.has_celestial:
        raise InputError(f"{path} holds no celestial WCS")
    return w.celestial


def _write_wcs(wcs, path):
    hdr = wcs.to_header(relax=True)
    if wcs.pixel_shape:  # the image size, as astrometry.net writes it
        hdr["IMAGEW"], hdr["IMAGEH"] = wcs.pixel_shape
    from astropy.io import fits

    from zenith_astrometry.atomic import atomic_path

    with atomic_path(path, suffix=".fits") as tmp:
        fits.PrimaryHDU(header=hdr).writeto(tmp, overwrite=True)


def _decision_json(d):
    """The accept/reject decision for JSON (docs/cli.md, ``decision``)."""
    from zenith_astrometry.identify import DECISION_KEYS, decision_summary

    return decision_summary(d) or {k: None for k in DECISION_KEYS}


def check_outputs(args) -> None:
    """Every output path of the command checked before any computation (one line, exit 2):
    a file (not a folder) in an existing, writable folder, and not the input frame."""
    from zenith_astrometry.atomic import check_output_file

    inputs = (args.frame, args.sources, args.wcs_hint, args.config)
    for flag, path in (("--wcs-out", args.wcs_out), ("--plot", args.plot)):
        if path:
            check_output_file(path, what=f"{flag} file", inputs=inputs)


def run(args) -> int:
    from zenith_astrometry.chain import ChainOptions, _header_wcs, nominal_camera
    from zenith_astrometry.commands.stars import parse_site, parse_time
    from zenith_astrometry.extraction import extract, flag_names
    from zenith_astrometry.frames import load_instrument, read_frame
    from zenith_astrometry.identify import identify_frame, wcs_summary
    from zenith_astrometry.interop import read_sources

    check_outputs(args)
    cfg = load_instrument(args.config)
    if args.wcs_out and args.plot and os.path.abspath(args.wcs_out) == \
            os.path.abspath(args.plot):
        raise InputError("--wcs-out and --plot name the same file")
    over = {}
    if args.time:
        over["time"] = parse_time(args.time)
    if args.site:
        over["site"] = parse_site(args.site)
    if args.focal_mm is not None:
        over["focal_mm"] = args.focal_mm
    if args.pixel_um is not None:
        over["pixel_um"] = (args.pixel_um, args.pixel_um)
    if args.rotation is not None:
        over["rotation_deg"] = args.rotation
    frame = read_frame(args.frame, cfg, **over)
    if args.sources_hdu is not None and not args.sources:
        raise InputError("--sources-hdu needs --sources")
    reextract = None
    if args.sources:
        det = read_sources(args.sources, hdu=args.sources_hdu, image_header=frame.header)
        method = det.meta.get("source", "file")
    else:
        opts = dict(cfg.get("extraction", {}))
        opts.setdefault("threshold", args.threshold)
        if frame.bad_pixels is not None:
            opts.setdefault("mask", frame.bad_pixels)
        det = extract(frame, method=args.method, **opts)
        method = args.method

        def reextract(threshold):  # the extraction-depth retry of a refused frame
            return extract(frame, method=args.method, **{**opts, "threshold": threshold})
    log.info("%s: %d sources (%s)", args.frame, len(det), method)
    if not 0.0 < args.scale_tolerance < 0.5:
        raise InputError(f"--scale-tolerance {args.scale_tolerance} is not in (0, 0.5)")
    if args.radius is not None and not 0.0 < args.radius <= 90.0:
        raise InputError(f"--radius {args.radius} is not in (0, 90] degrees")
    if args.radius is not None and not args.radec:
        raise InputError("--radius needs --radec (the centre it is measured from)")
    kw = dict(mag_limit=args.mag_limit, store=args.store, sip_order=args.sip_order,
              epoch=args.epoch, scale_tolerance=args.scale_tolerance, reextract=reextract)
    kw.update(cfg.get("identify", {}))
    scale = args.scale if args.scale is not None else frame.scale_arcsec
    if args.radec:
        if scale is None:
            raise InputError("--radec needs --scale (or FOCALLEN and XPIXSZ in the header)")
        res = identify_frame(det, frame.shape, radec=_parse_radec(args.radec),
                             scale_arcsec=scale, time=frame.time,
                             search_radius_deg=args.radius, **kw)
    elif args.wcs_hint:
        res = identify_frame(det, frame.shape, wcs_hint=_read_wcs(args.wcs_hint),
                             time=frame.time, **kw)
    else:
        hw = _header_wcs(frame.header)
        cam = None if frame.time is None else nominal_camera(
            frame, ChainOptions(instrument=cfg))
        if hw is not None:
            res = identify_frame(det, frame.shape, wcs_hint=hw, time=frame.time, **kw)
        elif cam is not None:
            res = identify_frame(det, frame.shape, site=frame.site, time=frame.time,
                                 camera=cam, rotation_deg=frame.rotation_deg, **kw)
        else:
            raise InputError(f"{args.frame}: no start for identification: give --radec RA,DEC "
                             "with --scale, or --wcs-hint FILE, or a frame with time, site, "
                             "focal length and pixel size")
    if args.wcs_out:
        _write_wcs(res.wcs, args.wcs_out)
    if args.plot:
        from zenith_astrometry.identify import plot_identification

        plot_identification(res, frame.data, args.plot, title=os.path.basename(args.frame))
    summary = wcs_summary(res.wcs)
    stars = []
    for r in res.stars:
        cid = r["catalog_id"]
        stars.append({
            "x": float(r["x"]), "y": float(r["y"]),
            "sigma_x": float(r["sigma_x"]), "sigma_y": float(r["sigma_y"]),
            "flux": float(r["flux"]), "flags": int(r["flags"]),
            "catalog_id": None if cid is None else str(cid),
            "ra_deg": float(r["ra_deg"]), "dec_deg": float(r["dec_deg"]),
            "snr": float(r["snr"]), "fwhm": float(r["fwhm"]),
            "flag_names": flag_names(int(r["flags"])),
            "mag": float(r["mag"]), "resid_x": float(r["resid_x"]),
            "resid_y": float(r["resid_y"]), "ambiguous": bool(r["ambiguous"]),
            "rejected_as": str(r["rejected_as"]) or None,
        })
    doc = {
        "frame": os.path.abspath(args.frame),
        "n_detected": res.n_detected,
        "n_matched": res.n_matched,
        "n_unmatched": res.n_unmatched,
        "n_ambiguous": res.n_ambiguous,
        "n_in_field": res.n_in_field,
        "rms_px": res.rms_px,
        "rms_arcsec": res.rms_px * summary["scale_arcsec"],
        "tolerance_px": res.tolerance_px,
        "expected_false": res.expected_false,
        "decision": _decision_json(res.decision),
        "start": res.start,
        "method": method,
        "time_utc": None if frame.time is None else frame.time.utc.isot,
        "tiltmeter": frame.has_tiltmeter,
        "wcs": summary,
        "notes": list(frame.notes) + list(res.notes),
        "stars": stars,
    }
    if args.json:
        emit_json(doc)
    else:
        dec = res.decision
        print(f"{args.frame}: identified, ln odds {dec.get('log_odds', float('nan')):.1f} "
              f"against chance (threshold {dec.get('threshold', float('nan')):.1f}, "
              f"{dec.get('trials', 0)} trials)")
        print(f"{args.frame}: {res.n_detected} detected, {res.n_matched} matched, "
              f"{res.n_unmatched} unmatched, {res.n_ambiguous} ambiguous; TAN-SIP rms "
              f"{res.rms_px:.3f} px; centre RA {summary['center_ra']:.5f} Dec "
              f"{summary['center_dec']:.5f}, {summary['scale_arcsec']:.3f}\"/px, rotation "
              f"{summary['rotation_deg']:.2f}°, parity {summary['parity']:+d}")
        for n in doc["notes"]:
            print(f"  note: {n}", file=sys.stderr)
    return 0
