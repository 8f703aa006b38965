"""A live fix in the field: reduce each frame as the camera completes it.

:func:`watch` polls a folder for new frames. A frame is taken only when it is complete:
its writer has closed it (or moved it into the folder) and it is unchanged since — seen
through Linux's inotify (:class:`_CloseEvents`), without a wait — or, where those events
are not seen (another system, a network file system, a file already there, a file written
again after its close), its size has not changed for ``stable_s`` seconds; *and* its FITS
structure is whole (every HDU's header parses and its data end, ``fileinfo()`` ``datLoc +
datSpan``, lies within the file) — a partly written file is waited for, never read half.
Between looks the loop sleeps ``poll_s`` at most: less when a file's ``stable_s`` ends
sooner, and it wakes at once on a close event. Each complete frame goes
through the one chain's per-frame work (:func:`zenith_astrometry.chain.reduce_frame`:
read, extraction, identification, apparent places), then the running cycle is re-fitted
(:func:`zenith_astrometry.chain.solve_cycle`) and ``fix.json`` (the cycle document with a
``watch`` section) and the per-frame plot ``fix_per_frame.png`` in the output folder are
replaced, each atomically (:mod:`zenith_astrometry.atomic`). The re-fit runs off the frame
path, in a forked process (it shares the frames reduced so far without copying them), so
the next frame is taken while it runs; a re-fit starts when the previous one is done, with
every frame reduced by then (where processes cannot be forked, and with
``background=False``, it runs in line after each frame). When the station σ reaches the
target, it is said once (stderr, and ``target`` in the document) — the operator's signal to
stop observing. At the end (``max_frames`` frames, ``idle_timeout_s`` without a new frame,
or an interrupt) the cycle's full outputs are written (:func:`zenith_astrometry.chain.
write_cycle`: annotated frames, sidecars, ``fix.json``, plots), file by file atomically.

The fix is the one ``reduce`` gives for the same frames and options: the same functions.
Per-frame latencies (from the moment the frame is seen complete to its per-frame work done;
from the file's last modification, i.e. the camera's last write, to the same moment; and
from then to the first re-fit with it and its outputs done) are recorded in the document;
they are measured in ``benchmarks/bench_speed.py --watch``, never asserted in tests.
"""

from __future__ import annotations

import contextlib
import fnmatch
import logging
import math
import os
import sys
import time
from dataclasses import dataclass, field

from zenith_astrometry.exceptions import InputError, SolveError, ZenithError

log = logging.getLogger(__name__)

__all__ = ["FRAME_PATTERNS", "WatchResult", "frame_is_complete", "warm_up", "watch"]

#: inotify's event bits (linux/inotify.h): the writer closed a file it had open for
#: writing; a file was moved into the folder; the event queue overflowed
_IN_CLOSE_WRITE, _IN_MOVED_TO, _IN_Q_OVERFLOW = 0x8, 0x80, 0x4000


class _CloseEvents:
    """The names of files closed after writing in (or moved into) one folder, from Linux's
    inotify (libc's ``inotify_init1`` / ``inotify_add_watch`` through ctypes). Where inotify
    is not available (another system, no libc symbol, the watch refused) ``active`` is
    False and nothing is ever reported: the caller falls back on the size-stable rule."""

    def __init__(self, folder):
        self.fd = None
        if not sys.platform.startswith("linux"):
            return
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            fd = libc.inotify_init1(os.O_NONBLOCK | os.O_CLOEXEC)
            if fd < 0:
                return
            if libc.inotify_add_watch(fd, os.fsencode(folder),
                                      _IN_CLOSE_WRITE | _IN_MOVED_TO) < 0:
                os.close(fd)
                return
            self.fd = fd
        except (OSError, AttributeError):  # no inotify here: the stable rule alone
            self.fd = None

    @property
    def active(self) -> bool:
        return self.fd is not None

    def drain(self) -> list[str]:
        """The names reported since the last call (in order; empty when inactive)."""
        import struct

        names = []
        while self.fd is not None:
            try:
                buf = os.read(self.fd, 65536)
            except BlockingIOError:
                break
            except OSError:
                self.close()
                break
            off = 0
            while off + 16 <= len(buf):
                _wd, mask, _cookie, n = struct.unpack_from("iIII", buf, off)
                name = buf[off + 16:off + 16 + n].rstrip(b"\0")
                off += 16 + n
                if name and mask & (_IN_CLOSE_WRITE | _IN_MOVED_TO):
                    names.append(os.fsdecode(name))
        return names

    def wait(self, timeout: float) -> None:
        """Sleep up to ``timeout`` seconds, less when an event comes."""
        import select

        if self.fd is None:
            time.sleep(max(0.0, timeout))
            return
        try:
            select.select([self.fd], [], [], max(0.0, timeout))
        except (OSError, ValueError):
            time.sleep(max(0.0, timeout))

    def close(self) -> None:
        if self.fd is not None:
            with contextlib.suppress(OSError):
                os.close(self.fd)
            self.fd = None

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
          stop_at_target=False, clock=time.monotonic, sleep=time.sleep,
          background=True, close_events=True) -> WatchResult:
    """Reduce frames as they arrive in ``in_dir``; the running fix in ``out_dir``.

    Parameters
    ----------
    in_dir : the folder the camera writes into (frames taken in name order as they complete).
    out_dir : output folder (not ``in_dir``); created.
    options : :class:`zenith_astrometry.chain.ChainOptions` (or a config path / dict).
    target_sigma_arcsec : the station σ (arcsec, the larger of Φ and Λ·cos Φ) to reach.
    max_frames : stop after this many frames (e.g. the cycle's length).
    idle_timeout_s : stop when no new frame has completed for this long.
    poll_s, stable_s : the longest sleep between looks at the folder; how long a file's
        size must stay unchanged when its writer's close is not seen.
    close_events : take a file as soon as its writer has closed it (inotify, Linux), when
        it is unchanged since and whole; False: the size-stable rule for every file.
    stop_at_target : stop as soon as the target σ is reached.
    background : re-fit the cycle in a forked process, off the frame path (False: in line
        after each frame).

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
                      sleep, background, close_events)
    except BaseException:
        if created:
            with contextlib.suppress(OSError):
                os.rmdir(out_dir)  # only when empty
        raise


def _watch(in_dir, out_dir, opts, target_sigma_arcsec, max_frames, idle_timeout_s, poll_s,
           stable_s, patterns, stop_at_target, clock, sleep, background,
           close_events) -> WatchResult:
    events = _CloseEvents(in_dir) if close_events else None
    try:
        return _watch_loop(in_dir, out_dir, opts, target_sigma_arcsec, max_frames,
                           idle_timeout_s, poll_s, stable_s, patterns, stop_at_target, clock,
                           sleep, background, events)
    finally:
        if events is not None:
            events.close()


def _watch_loop(in_dir, out_dir, opts, target_sigma_arcsec, max_frames, idle_timeout_s,
                poll_s, stable_s, patterns, stop_at_target, clock, sleep, background,
                events) -> WatchResult:
    from zenith_astrometry import atomic, chain

    warm_up(opts)
    frame_opts = opts.but(screen=False)   # the screening fit is done after the latency
    seen: dict[str, _Seen] = {}
    closed: dict[str, tuple] = {}   # name -> (size, mtime_ns) when its writer closed it
    done: set[str] = set()
    good, skipped, records = [], [], []
    reached = None
    last_new = clock()
    refit = _Refit(in_dir, out_dir, opts, target_sigma_arcsec, background)

    def collect(report):
        """A finished re-fit: the target, and the update latency of its frames."""
        nonlocal reached
        if report is None:
            return
        now = clock()
        for rec in records[:report["n_records"]]:
            if "update_latency_s" not in rec and "_t_done" in rec:
                rec["update_latency_s"] = now - rec["_t_done"]
        if report.get("sigma") is None:
            return
        if reached is None and target_sigma_arcsec is not None and \
                report["sigma"] <= target_sigma_arcsec:
            reached = report["n_good"]
            log.info("TARGET REACHED: σ %.4f″ ≤ %.4f″ after %d frame(s)", report["sigma"],
                     target_sigma_arcsec, reached)

    try:
        while True:
            collect(refit.poll())
            if events is not None:
                for n in events.drain():
                    with contextlib.suppress(OSError):
                        st = os.stat(os.path.join(in_dir, n))
                        closed[n] = (st.st_size, st.st_mtime_ns)
            now = clock()
            names = sorted(n for n in os.listdir(in_dir)
                           if any(fnmatch.fnmatch(n.lower(), p) for p in patterns))
            ready = []
            for n in names:
                if n in done:
                    continue
                p = os.path.join(in_dir, n)
                try:
                    st = os.stat(p)
                except OSError:
                    continue
                size = st.st_size
                # closed by its writer and not written since: no wait for a stable size
                by_close = closed.get(n) == (size, st.st_mtime_ns)
                s = seen.get(n)
                if s is None or s.size != size:
                    seen[n] = s = _Seen(size, now)
                    if not by_close:
                        continue
                if by_close or now - s.since >= stable_s:
                    t_check = clock()
                    if frame_is_complete(p):
                        ready.append((n, clock() - t_check, "close" if by_close else "stable"))
            for n, check_s, how in ready:
                if max_frames is not None and len(done) >= max_frames:
                    break
                done.add(n)
                p = os.path.join(in_dir, n)
                t0, c0 = clock(), time.process_time()
                wait_s = None
                with contextlib.suppress(OSError):
                    # from the camera's last write (the file's modification time, the wall
                    # clock) to the frame taken: the completeness wait (stable_s, the
                    # polling, the check of its structure)
                    wait_s = max(0.0, time.time() - os.stat(p).st_mtime)
                rec = {"file": p, "status": "reduced", "complete_check_s": check_s,
                       "complete_by": how, "refit_running": refit.running}
                fs = None
                try:
                    fs = chain.reduce_frame(p, frame_opts)
                    good.append(fs)
                    rec["n_used"] = len(fs.stars)
                    rec["steps"] = {k: dict(v) for k, v in fs.timings.items()}
                except Exception as exc:  # a bad frame never stops the watch
                    skip = chain.log_skip(chain.skip_record(p, exc), log)
                    skipped.append(skip)
                    rec.update(status="skipped", reason=skip["reason"])
                t1 = clock()
                rec["frame_latency_s"] = t1 - t0
                rec["frame_cpu_s"] = time.process_time() - c0
                if wait_s is not None:
                    rec["wait_s"] = wait_s
                    rec["arrival_latency_s"] = wait_s + rec["frame_latency_s"]
                if fs is not None and opts.screen:
                    # the frame's screening fit (what reduce's frame workers do with the
                    # frame's work) after its stars are in: it belongs to the cycle re-fit
                    fs.screen = chain._screen_frame(fs, opts)
                if rec["status"] == "reduced":
                    rec["_t_done"] = t1
                else:
                    rec["update_latency_s"] = None      # no re-fit for a skipped frame
                records.append(rec)
                last_new = clock()
                # the re-fit with the frames so far, unless one is running (then the next
                # one, started when it is done, takes this frame too)
                collect(refit.start(good, skipped, records))
                if stop_at_target and reached is not None:
                    break
            if good and not refit.running and refit.n_good < len(good):
                collect(refit.start(good, skipped, records))
            if max_frames is not None and len(done) >= max_frames:
                break
            if stop_at_target and reached is not None:
                break
            if idle_timeout_s is not None and clock() - last_new >= idle_timeout_s:
                log.info("no new frame for %.0f s: stopping", idle_timeout_s)
                break
            # until the next look: poll_s, or less when a file's stable_s ends sooner
            now = clock()
            pause = min([poll_s] + [s.since + stable_s - now for n, s in seen.items()
                                    if n not in done and s.since + stable_s > now])
            if events is not None and events.active:
                events.wait(pause)       # woken at once by a close event
            else:
                sleep(pause)
    except KeyboardInterrupt:
        log.info("interrupted: writing the outputs of %d frame(s)", len(good))
    finally:
        collect(refit.wait())  # no running re-fit may replace the final fix.json
    if not good:
        raise SolveError("no frame could be reduced" + (
            ": " + "; ".join(f"{os.path.basename(s['file'])}: {s['reason']}"
                             for s in skipped[:3]) if skipped else ""))
    # the final fit of every frame taken, in this process (as reduce's)
    try:
        result = chain.solve_cycle(good, opts, skipped=skipped)
    except ZenithError as exc:
        log.warning("no cycle fit: %s", exc)
        result = None
    written, doc = [], {}
    if result is not None:
        st = result.solution.station()
        sig, kind = _sigma(st)
        if reached is None and target_sigma_arcsec is not None and sig <= target_sigma_arcsec:
            reached = len(good)
            log.info("TARGET REACHED: σ %.4f″ ≤ %.4f″ after %d frame(s)", sig,
                     target_sigma_arcsec, reached)
        t = clock()
        written = chain.write_cycle(result, out_dir, opts.but(fix_json=False))
        for rec in records:
            if "update_latency_s" not in rec and "_t_done" in rec:
                rec["update_latency_s"] = t - rec["_t_done"]
        doc = chain.outputs_document(result)
        doc["watch"] = _watch_doc(in_dir, records, target_sigma_arcsec, reached, sig, kind)
        path = os.path.join(out_dir, "fix.json")
        atomic.write_json(path, doc)
        written.append(path)
    for rec in records:
        rec.pop("_t_done", None)
    return WatchResult(result=result, document=doc, frames=records, skipped=skipped,
                       written=written, target_reached_at=reached)


#: (frames, skipped, records, refit) of the re-fit a forked process runs (:class:`_Refit`)
_REFIT_STATE: tuple | None = None


class _Refit:
    """The running cycle re-fit with its outputs (``fix.json``, ``fix_per_frame.png``), in a
    forked process off the frame path, one at a time; in line where processes cannot be
    forked (or ``background`` is False)."""

    def __init__(self, in_dir, out_dir, opts, target, background):
        import multiprocessing as mp

        from zenith_astrometry import chain

        self.in_dir, self.out_dir, self.opts, self.target = in_dir, out_dir, opts, target
        self.ctx = (mp.get_context("fork") if background and
                    "fork" in mp.get_all_start_methods() and not chain._in_dask_worker()
                    else None)
        self.proc = self.conn = None
        self.n_good = 0          # frames of the last re-fit started

    @property
    def running(self) -> bool:
        return self.proc is not None

    def start(self, good, skipped, records):
        """Start a re-fit with ``good`` unless one is running; returns the report of a
        re-fit done in line (else None)."""
        global _REFIT_STATE
        if self.proc is not None:
            return None
        self.n_good = len(good)
        state = (list(good), list(skipped), [dict(r) for r in records], self)
        if self.ctx is None:
            return _refit_report(*state)
        _REFIT_STATE = state
        try:
            recv, send = self.ctx.Pipe(duplex=False)
            self.proc = self.ctx.Process(target=_refit_child, args=(send,), daemon=True)
            self.proc.start()
            send.close()
            self.conn = recv
        finally:
            _REFIT_STATE = None
        return None

    def poll(self):
        """The report of a finished background re-fit, or None."""
        if self.proc is None or (self.proc.is_alive() and not self.conn.poll()):
            return None
        return self._join()

    def wait(self):
        return None if self.proc is None else self._join()

    def _join(self):
        try:
            report = self.conn.recv()
        except (EOFError, OSError):
            report = None
        self.proc.join()
        if report is None:
            log.warning("the re-fit process ended without a report (exit code %s)",
                        self.proc.exitcode)
        self.conn.close()
        self.proc = self.conn = None
        return report


def _refit_child(conn):
    from zenith_astrometry.chain import worker_init

    worker_init()
    try:
        report = _refit_report(*_REFIT_STATE)
    except BaseException as exc:  # reported to the parent, which goes on watching
        report = {"n_records": 0, "n_good": 0, "sigma": None,
                  "error": f"{type(exc).__name__}: {exc}"}
        log.warning("re-fit failed: %s", report["error"])
    conn.send(report)
    conn.close()


def _refit_report(good, skipped, records, refit) -> dict:
    """Re-fit ``good``, replace ``fix.json`` and ``fix_per_frame.png`` (atomically); the
    report the watch loop needs (the σ, how many frames and records it covered)."""
    from zenith_astrometry import atomic, chain

    report = {"n_records": len(records), "n_good": len(good), "sigma": None}
    opts = refit.opts
    try:
        result = chain.solve_cycle(good, opts, skipped=skipped)
    except ZenithError as exc:
        log.warning("no cycle fit yet: %s", exc)
        return report
    st = result.solution.station()
    sig, kind = _sigma(st)
    reached = len(good) if refit.target is not None and sig <= refit.target else None
    for r in records:
        r.pop("_t_done", None)
    doc = chain.outputs_document(result)
    doc["watch"] = _watch_doc(refit.in_dir, records, refit.target, reached, sig, kind)
    atomic.write_json(os.path.join(refit.out_dir, "fix.json"), doc)
    if opts.plots:
        from zenith_astrometry.plots import plot_fix_per_frame

        plot_fix_per_frame(result.solution, os.path.join(refit.out_dir, "fix_per_frame.png"),
                           tan=result.tan)
    log.info("%d frame(s): Φ %.7f° ± %.4f″, Λ %.7f° ± %.4f″ (%s σ %.4f″%s)", len(good),
             st["lat_deg"], st["sigma_lat_arcsec"], st["lon_deg"], st["sigma_lon_arcsec"],
             kind, sig, "" if refit.target is None else f", target {refit.target}″")
    report["sigma"] = sig
    return report


def warm_up(options=None) -> None:
    """Load what the per-frame work needs before the first frame arrives — the modules
    (extraction, identification, the solver, the plots), the Earth-orientation table and
    the catalogue store — so that a frame's latency is its own work alone."""
    from zenith_astrometry import chain

    opts = chain.as_options(options)
    chain.preload(opts)   # the frame work's modules, Earth-orientation table, store index
    chain.warm_writing(opts)   # the re-fit's and the final outputs' modules, pyplot
    _warm_extraction(opts)
    if opts.catalog is None:
        from zenith_astrometry import catalog

        try:   # opens (memory-maps) the store; a missing store is reported per frame
            catalog.cone(0.0, 89.9, 0.05, mag_limit=opts.mag_limit, store=opts.store)
        except ZenithError:
            pass


def _warm_extraction(opts) -> None:
    """The extraction once on a small synthetic sky (three Gaussian stars on Gaussian noise),
    for what its functions import or set up on their first call (not at module import).
    Its result is thrown away; whatever it raises is ignored (a real frame reports it)."""
    import warnings

    import numpy as np

    from zenith_astrometry import extraction

    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[:128, :128]
    sky = rng.normal(1000.0, 10.0, (128, 128))
    for x0, y0 in ((40.0, 40.0), (90.0, 70.0), (60.0, 100.0)):
        sky += 5000.0 * np.exp(-((xx - x0) ** 2 + (yy - y0) ** 2) / (2 * 1.6**2))
    kw = {**opts.instrument.get("extraction", {}), **opts.extract}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            extraction.extract(sky.astype(np.float32), method=opts.method, **kw)
        except Exception:  # a warm-up only
            pass


def _watch_doc(in_dir, records, target, reached, sig, kind) -> dict:
    lat = [r["frame_latency_s"] for r in records if "frame_latency_s" in r]
    return {"folder": in_dir, "n_seen": len(records),
            "sigma_arcsec": sig if math.isfinite(sig) else None, "sigma_kind": kind,
            "target_sigma_arcsec": target,
            "target_reached": reached is not None, "target_reached_at_frame": reached,
            "frames": [{k: v for k, v in r.items() if not k.startswith("_")}
                       for r in records],
            "max_frame_latency_s": max(lat) if lat else None}
