"""A live fix in the field: reduce each frame as the camera completes it.

:func:`watch` polls a folder for new frames. A frame is taken only when it is complete:
its size has not changed for ``stable_s`` seconds *and* its FITS structure is whole (every
HDU's header parses and its data end, ``fileinfo()`` ``datLoc + datSpan``, lies within the
file) — a partly written file is waited for, never read half. Each complete frame goes
through the one chain's per-frame work (:func:`zenith_astrometry.chain.reduce_frame`:
read, extraction, identification, apparent places), then the running cycle is re-fitted
(:func:`zenith_astrometry.chain.solve_cycle`) and ``fix.json`` (the cycle document with a
``watch`` section) and the per-frame plot ``fix_per_frame.png`` in the output folder are
replaced, each atomically (:mod:`zenith_astrometry.atomic`). When the station σ reaches the
target, it is said once (stderr, and ``target`` in the document) — the operator's signal to
stop observing. At the end (``max_frames`` frames, ``idle_timeout_s`` without a new frame,
or an interrupt) the cycle's full outputs are written (:func:`zenith_astrometry.chain.
write_cycle`: annotated frames, sidecars, ``fix.json``, plots), file by file atomically.

The fix is the one ``reduce`` gives for the same frames and options: the same functions.
Per-frame latencies (from the moment the frame is seen complete to its per-frame work done,
and to the re-fit and outputs done) are recorded in the document; they are measured in
``benchmarks/bench_speed.py --watch``, never asserted in tests.
"""

from __future__ import annotations

import contextlib
import fnmatch
import logging
import math
import os
import time
from dataclasses import dataclass, field

from zenith_astrometry.exceptions import InputError, SolveError, ZenithError

log = logging.getLogger(__name__)

__all__ = ["FRAME_PATTERNS", "WatchResult", "frame_is_complete", "watch"]

#: file names taken as frames
FRAME_PATTERNS = ("*.fits", "*.fit", "*.fts", "*.fits.fz", "*.fz")


def frame_is_complete(path) -> bool:
    """Whether a FITS file is whole: every header parses and every HDU's data lie within
    the file. A file still being written (or cut short) is not."""
    import warnings

    from astropy.io import fits

    try:
        size = os.path.getsize(path)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with fits.open(path, memmap=False, lazy_load_hdus=False) as hdul:
                if len(hdul) == 0:
                    return False
                for hdu in hdul:
                    info = hdu.fileinfo()
                    if info is None or info["datLoc"] + info["datSpan"] > size:
                        return False
    except (OSError, ValueError, TypeError, KeyError, IndexError):
        return False
    return True


@dataclass
class _Seen:
    size: int
    since: float


@dataclass
class WatchResult:
    """What :func:`watch` did: the last cycle result, the document, per-frame records."""

    result: object                 # chain.CycleResult of the frames so far (None: none)
    document: dict
    frames: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    written: list = field(default_factory=list)
    target_reached_at: int | None = None


def _sigma(station) -> tuple[float, str]:
    """The station σ compared with the target: the larger of Φ and Λ·cos Φ, total (with the
    systematic budget) where the solution has it, else statistical."""
    if station.get("sigma_lat_total_arcsec") is not None:
        return (max(station["sigma_lat_total_arcsec"], station["sigma_lon_total_arcsec"]),
                "total")
    return max(station["sigma_lat_arcsec"], station["sigma_lon_arcsec"]), "statistical"


def watch(in_dir, out_dir, options=None, *, target_sigma_arcsec=None, max_frames=None,
          idle_timeout_s=None, poll_s=0.5, stable_s=1.0, patterns=FRAME_PATTERNS,
          stop_at_target=False, clock=time.monotonic, sleep=time.sleep) -> WatchResult:
    """Reduce frames as they arrive in ``in_dir``; the running fix in ``out_dir``.

    Parameters
    ----------
    in_dir : the folder the camera writes into (frames taken in name order as they complete).
    out_dir : output folder (not ``in_dir``); created.
    options : :class:`zenith_astrometry.chain.ChainOptions` (or a config path / dict).
    target_sigma_arcsec : the station σ (arcsec, the larger of Φ and Λ·cos Φ) to reach.
    max_frames : stop after this many frames (e.g. the cycle's length).
    idle_timeout_s : stop when no new frame has completed for this long.
    poll_s, stable_s : polling interval; how long a file's size must stay unchanged.
    stop_at_target : stop as soon as the target σ is reached.

    Stops at ``max_frames``, ``idle_timeout_s``, the target (with ``stop_at_target``) or
    KeyboardInterrupt; then writes the cycle's outputs. Raises SolveError when no frame
    could be reduced.
    """
    from zenith_astrometry import atomic, chain

    opts = chain.as_options(options)
    in_dir, out_dir = os.path.abspath(in_dir), os.path.abspath(out_dir)
    if not os.path.exists(in_dir):
        raise InputError(f"the folder to watch {in_dir} does not exist")
    if not os.path.isdir(in_dir):
        raise InputError(f"the folder to watch {in_dir} is not a folder")
    if out_dir == in_dir:
        raise InputError("the output folder must not be the watched folder")
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise InputError(f"the output {out_dir} exists and is not a folder")
    if target_sigma_arcsec is not None and not target_sigma_arcsec > 0:
        raise InputError(f"--target-sigma must be positive, not {target_sigma_arcsec}")
    # writable (and room for a cycle) before any frame is reduced; a folder this run
    # creates is removed again if nothing is written into it
    atomic.check_writable(out_dir)
    created = not os.path.exists(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    try:
        return _watch(in_dir, out_dir, opts, target_sigma_arcsec, max_frames,
                      idle_timeout_s, poll_s, stable_s, patterns, stop_at_target, clock,
                      sleep)
    except BaseException:
        if created:
            with contextlib.suppress(OSError):
                os.rmdir(out_dir)  # only when empty
        raise


def _watch(in_dir, out_dir, opts, target_sigma_arcsec, max_frames, idle_timeout_s, poll_s,
           stable_s, patterns, stop_at_target, clock, sleep) -> WatchResult:
    from zenith_astrometry import atomic, chain

    seen: dict[str, _Seen] = {}
    done: set[str] = set()
    good, skipped, records = [], [], []
    result = None
    reached = None
    last_new = clock()
    doc: dict = {}

    def update():
        nonlocal result, reached, doc
        try:
            result = chain.solve_cycle(good, opts, skipped=skipped)
        except ZenithError as exc:
            log.warning("no cycle fit yet: %s", exc)
            return
        st = result.solution.station()
        sig, kind = _sigma(st)
        if reached is None and target_sigma_arcsec is not None and sig <= target_sigma_arcsec:
            reached = len(good)
            log.info("TARGET REACHED: σ %.4f″ ≤ %.4f″ after %d frame(s)", sig,
                     target_sigma_arcsec, reached)
        doc = chain.outputs_document(result)
        doc["watch"] = _watch_doc(in_dir, records, target_sigma_arcsec, reached, sig, kind)
        atomic.write_json(os.path.join(out_dir, "fix.json"), doc)
        if opts.plots:
            from zenith_astrometry.plots import plot_fix_per_frame

            plot_fix_per_frame(result.solution, os.path.join(out_dir, "fix_per_frame.png"),
                               tan=result.tan)
        log.info("%d frame(s): Φ %.7f° ± %.4f″, Λ %.7f° ± %.4f″ (%s σ %.4f″%s)", len(good),
                 st["lat_deg"], st["sigma_lat_arcsec"], st["lon_deg"],
                 st["sigma_lon_arcsec"], kind, sig,
                 "" if target_sigma_arcsec is None else f", target {target_sigma_arcsec}″")

    try:
        while True:
            now = clock()
            names = sorted(n for n in os.listdir(in_dir)
                           if any(fnmatch.fnmatch(n.lower(), p) for p in patterns))
            ready = []
            for n in names:
                if n in done:
                    continue
                p = os.path.join(in_dir, n)
                try:
                    size = os.path.getsize(p)
                except OSError:
                    continue
                s = seen.get(n)
                if s is None or s.size != size:
                    seen[n] = _Seen(size, now)
                    continue
                if now - s.since >= stable_s and frame_is_complete(p):
                    ready.append(n)
            for n in ready:
                if max_frames is not None and len(done) >= max_frames:
                    break
                done.add(n)
                p = os.path.join(in_dir, n)
                t0 = clock()
                rec = {"file": p, "status": "reduced"}
                try:
                    fs = chain.reduce_frame(p, opts)
                    good.append(fs)
                    rec["n_used"] = len(fs.stars)
                except Exception as exc:  # a bad frame never stops the watch
                    skip = chain.log_skip(chain.skip_record(p, exc), log)
                    skipped.append(skip)
                    rec.update(status="skipped", reason=skip["reason"])
                t1 = clock()
                rec["frame_latency_s"] = t1 - t0
                records.append(rec)
                if rec["status"] == "reduced":
                    update()
                rec["update_latency_s"] = clock() - t1
                last_new = clock()
                if stop_at_target and reached is not None:
                    break
            if max_frames is not None and len(done) >= max_frames:
                break
            if stop_at_target and reached is not None:
                break
            if idle_timeout_s is not None and clock() - last_new >= idle_timeout_s:
                log.info("no new frame for %.0f s: stopping", idle_timeout_s)
                break
            sleep(poll_s)
    except KeyboardInterrupt:
        log.info("interrupted: writing the outputs of %d frame(s)", len(good))
    if not good:
        raise SolveError("no frame could be reduced" + (
            ": " + "; ".join(f"{os.path.basename(s['file'])}: {s['reason']}"
                             for s in skipped[:3]) if skipped else ""))
    if result is None:
        update()
    written = []
    if result is not None:
        written = chain.write_cycle(result, out_dir, opts.but(fix_json=False))
        st = result.solution.station()
        sig, kind = _sigma(st)
        doc = chain.outputs_document(result)
        doc["watch"] = _watch_doc(in_dir, records, target_sigma_arcsec, reached, sig, kind)
        path = os.path.join(out_dir, "fix.json")
        atomic.write_json(path, doc)
        written.append(path)
    return WatchResult(result=result, document=doc, frames=records, skipped=skipped,
                       written=written, target_reached_at=reached)


def _watch_doc(in_dir, records, target, reached, sig, kind) -> dict:
    lat = [r["frame_latency_s"] for r in records if "frame_latency_s" in r]
    return {"folder": in_dir, "n_seen": len(records),
            "sigma_arcsec": sig if math.isfinite(sig) else None, "sigma_kind": kind,
            "target_sigma_arcsec": target,
            "target_reached": reached is not None, "target_reached_at_frame": reached,
            "frames": [dict(r) for r in records],
            "max_frame_latency_s": max(lat) if lat else None}
