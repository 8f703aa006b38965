"""Campaigns: many turntable cycles (a night of one station, or many stations) on Dask.

A campaign is a set of frame files grouped into cycles, each reduced once through the stage
contract (:mod:`zenith_astrometry.stage`): every frame is read and its stars extracted in a
task of its own (in parallel), then each cycle is identified and solved in one task from
those extractions. The cycles are independent, so a failing cycle is reported with its
reason while the others finish.

Grouping (:func:`group_cycles`), unless a manifest names the cycles:

1. frames are split by **station** (``OBSGEO-B``/``OBSGEO-L`` or ``SITELAT``/``SITELONG``
   rounded to 0.001°, else ``TELESCOP``/``INSTRUME``);
2. within a station, sorted by time (``DATE-AVG``, else ``DATE-OBS``), and split where the
   **gap** between consecutive frames exceeds ``max_gap_s`` (default: 5 × the median gap of
   the station, at least 60 s);
3. each run is cut into cycles by the **turntable-angle sequence**: the shortest period P of
   the ``ROTANGLE`` sequence (``β[i + P] = β[i]`` for all i) is the cycle length. A
   clockwise-then-counter-clockwise cycle (0, 45, …, 315, 315, …, 0) has P = 16; a plain
   two-position cycle P = 2. A run without a period is one cycle.

Results are independent of the scheduler: the serial path (``workers=0``) runs the very same
task functions in-process, so a campaign gives the same fixes with 0, 1 or N workers.

BLAS threads are pinned to one per worker (``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS``,
``MKL_NUM_THREADS``, … set in the environment of the LocalCluster's worker processes), so
that N workers use N cores. Workers of an external scheduler (``scheduler=ADDRESS``) should
be started with the same variables (docs/cli.md, ``campaign``).
"""

from __future__ import annotations

import glob
import json
import logging
import math
import os
import sys
import time as _time
from dataclasses import dataclass, field

import numpy as np
from astropy.io import fits
from astropy.table import Table
from astropy.time import Time, TimeDelta

from zenith_astrometry import atomic
from zenith_astrometry.camera import wrap_lon
from zenith_astrometry.exceptions import InputError, ZenithError

log = logging.getLogger(__name__)

__all__ = [
    "BLAS_ENV",
    "Cycle",
    "FrameHeaderInfo",
    "find_frames",
    "group_cycles",
    "prepare_cycles",
    "read_manifest",
    "run_campaign",
    "scan_frames",
    "turntable_period",
]

#: environment of every worker process: one BLAS / OpenMP thread each
BLAS_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "BLIS_NUM_THREADS": "1",
    "VECLIB_MAXIMUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
}

FRAME_PATTERNS = ("*.fits", "*.fit", "*.fts", "*.fits.gz", "*.fits.fz", "*.fz")


@dataclass
class FrameHeaderInfo:
    """What grouping needs from one frame's header.

    Attributes
    ----------
    path : the file.
    time : approximate mid-exposure (``DATE-AVG``, else ``DATE-OBS`` + ``EXPTIME``/2), as an
        astropy Time in the header's time scale (only differences matter for grouping).
    rotation_deg : ``ROTANGLE`` (deg), NaN when absent.
    station : station key (see the module docstring).
    """

    path: str
    time: Time | None
    rotation_deg: float
    station: str


@dataclass
class Cycle:
    """One cycle of a campaign: a name, its station and its frame files (in time order)."""

    name: str
    station: str
    files: list[str]
    notes: list[str] = field(default_factory=list)
    #: the cycle's folder name under the output folder (:func:`validate.safe_name` of the
    #: name, made unique in the campaign); set by :func:`run_campaign`
    folder: str = ""
    #: frames left out before extraction, ``{"file", "reason"}`` (e.g. duplicates)
    skipped: list[dict] = field(default_factory=list)


def find_frames(paths) -> list[str]:
    """Frame files in the given folders (FITS, sorted) and files (kept as given)."""
    out: list[str] = []
    for p in paths:
        p = os.fspath(p)
        if os.path.isdir(p):
            found = set()
            for pat in FRAME_PATTERNS:
                found.update(glob.glob(os.path.join(p, pat)))
            out.extend(sorted(found))
        elif os.path.isfile(p):
            out.append(p)
        else:
            raise InputError(f"{p} is neither a folder nor a file")
    if not out:
        raise InputError("no FITS frames found in " + ", ".join(map(str, paths)))
    return out


def _first_image_header(path):
    import warnings

    with warnings.catch_warnings():
        # only the header is read here; truncated data are refused when the frame is read
        warnings.filterwarnings("ignore", message="File may have been truncated")
        # a file that is no FITS is refused with one line (OSError below), not a warning
        warnings.filterwarnings("ignore", category=fits.verify.VerifyWarning)
        return _first_image_header_of(path)


def _first_image_header_of(path):
    with fits.open(path, memmap=True) as hdul:
        for hdu in hdul:
            if hdu.is_image and hdu.header.get("NAXIS", 0) >= 2:
                hdr = hdu.header.copy()
                if hdu is not hdul[0]:
                    from zenith_astrometry.frames import inherit_primary

                    inherit_primary(hdr, hdul[0].header)
                return hdr
    raise InputError(f"{path} holds no image")


def _degrees(value):
    """A header angle (number or sexagesimal string, degrees) or None."""
    if value is None:
        return None
    try:
        return float(value)
    except (TypeError, ValueError):
        pass
    try:
        from astropy.coordinates import Angle

        return float(Angle(str(value).strip(), unit="deg").deg)
    except Exception:
        return None


def header_info(path: str, instrument=None) -> FrameHeaderInfo:
    """Read the grouping keywords of one frame (header only).

    ``instrument`` (TOML file or dict, docs/frames.md) maps keyword names as for reading the
    frame: its ``[keywords]`` entries for ``date_avg``, ``date_obs``, ``exptime``,
    ``rotation_deg``, ``site_lat``, ``site_lon`` are used first.
    """
    from zenith_astrometry.frames import FIELDS, load_instrument

    cfg = load_instrument(instrument)
    mapped = cfg.get("keywords", {})

    def lookup(name):
        keys = ([mapped[name]] if name in mapped else []) + list(FIELDS.get(name, ()))
        for k in keys:
            if k in hdr and str(hdr[k]).strip():
                return hdr[k]
        return cfg.get("defaults", {}).get(name)

    try:
        hdr = _first_image_header(path)
    except OSError as exc:
        raise InputError(f"{path} cannot be read as FITS: {exc}") from None
    t = None
    for name in ("date_avg", "date_obs"):
        value = lookup(name)
        if value is None:
            continue
        try:
            t = Time(str(value).strip(), format="isot", scale="utc")
        except ValueError:
            continue
        exptime = lookup("exptime")
        if name == "date_obs" and exptime is not None:
            t = t + TimeDelta(float(exptime) / 2.0, format="sec")
        break
    rot = lookup("rotation_deg")
    rot = float(rot) if rot is not None else float("nan")
    lat, lon = _degrees(lookup("site_lat")), _degrees(lookup("site_lon"))
    if lat is not None and lon is not None:
        station = f"{lat:+.3f},{float(wrap_lon(lon)):+.3f}"
    else:
        station = str(hdr.get("TELESCOP", hdr.get("INSTRUME", "station")))
    return FrameHeaderInfo(path=path, time=t, rotation_deg=rot, station=station)


def turntable_period(angles_deg, tol_deg: float = 0.5) -> int:
    """Shortest period P of a turntable-angle sequence (``β[i + P] ≈ β[i]`` for all i).

    Returns ``len(angles)`` when the sequence has no shorter period. A period P counts only
    when at least max(2, P/2) frames repeat it (so that one complete cycle is not cut where
    its last angle happens to equal its first). Angles are compared modulo 360° within
    ``tol_deg``; NaN (no ``ROTANGLE``) never matches.
    """
    a = np.asarray(angles_deg, dtype=float)
    n = len(a)
    for p in range(1, n):
        # a period needs evidence: at least half a cycle (and two frames) seen again
        if n - p < max(2, math.ceil(p / 2)):
            break
        d = np.abs(wrap_lon(a[p:] - a[:-p]))
        if np.all(d <= tol_deg):
            if p == 1 and n > 1:
                # one turntable angle throughout: no rotation cycle to cut
                return n
            return p
    return n


def group_cycles(infos: list[FrameHeaderInfo], *, max_gap_s: float | None = None,
                 tol_deg: float = 0.5) -> list[Cycle]:
    """Group frames into cycles by station, time gaps and the turntable-angle sequence.

    Parameters
    ----------
    infos : the frames' header information (:func:`header_info`).
    max_gap_s : a gap longer than this (s) between consecutive frames of a station starts a
        new run; default 5 × the station's median gap, at least 60 s.
    tol_deg : tolerance for equal turntable angles (deg).

    Returns
    -------
    list of Cycle, named ``<station-index>-<NNN>`` in time order per station.
    """
    by_station: dict[str, list[FrameHeaderInfo]] = {}
    for info in infos:
        by_station.setdefault(info.station, []).append(info)
    cycles: list[Cycle] = []
    for si, (station, items) in enumerate(sorted(by_station.items())):
        timed = [i for i in items if i.time is not None]
        untimed = [i for i in items if i.time is None]
        if untimed:
            # without times only the manifest (or the order given) can group them
            cycles.append(Cycle(name=f"s{si}-untimed", station=station,
                                files=[i.path for i in untimed],
                                notes=["frames without DATE-OBS/DATE-AVG kept as one cycle"]))
        if not timed:
            continue
        timed.sort(key=lambda i: i.time.jd)
        jd = np.array([i.time.jd for i in timed])
        gaps = np.diff(jd) * 86400.0
        if max_gap_s is None:
            med = float(np.median(gaps)) if len(gaps) else 0.0
            gap_limit = max(60.0, 5.0 * med)
        else:
            gap_limit = float(max_gap_s)
        runs, start = [], 0
        for k, g in enumerate(gaps):
            if g > gap_limit:
                runs.append(timed[start:k + 1])
                start = k + 1
        runs.append(timed[start:])
        n = 0
        for run in runs:
            angles = [i.rotation_deg for i in run]
            p = turntable_period(angles, tol_deg)
            for c0 in range(0, len(run), p):
                chunk = run[c0:c0 + p]
                notes = []
                if len(chunk) < p:
                    notes.append(f"incomplete cycle: {len(chunk)} of {p} positions")
                cycles.append(Cycle(name=f"s{si}-{n:03d}", station=station,
                                    files=[i.path for i in chunk], notes=notes))
                n += 1
    return cycles


def read_manifest(path: str) -> list[Cycle]:
    """Cycles from a manifest: a CSV/ECSV table with columns ``file``, ``cycle`` and
    optionally ``station``, or JSON ``{"cycles": {"NAME": [files...]}, "station": ...}``.

    File names are relative to the manifest's folder and must stay inside it
    (:func:`zenith_astrometry.validate.inside`: absolute names and ``..`` are refused, the
    whole manifest with them, before any frame is read). Within a cycle the order of the
    manifest is kept; a file named twice in one cycle is used once (with a note).
    """
    from zenith_astrometry import validate

    path = os.fspath(path)
    base = os.path.dirname(os.path.abspath(path))
    if not os.path.exists(path):
        raise InputError(f"manifest {path} does not exist")
    if not os.path.isfile(path):
        raise InputError(f"manifest {path} is not a file")

    def resolve(f, cycle):
        if not isinstance(f, str) or not f.strip():
            raise InputError(f"manifest {path}: cycle {cycle!r} names {f!r}, not a file name")
        try:
            return str(validate.inside(base, f.strip(), f"manifest {path}: frame"))
        except validate.ConfinementError as exc:
            raise validate.ConfinementError(f"{exc} (frames must lie in the manifest's "
                                            "folder)") from None

    raw: dict[str, tuple[str, list]] = {}
    if path.lower().endswith(".json"):
        try:
            with open(path, encoding="utf-8") as fh:
                doc = json.load(fh)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"manifest {path} is not valid JSON: {exc}") from None
        if not isinstance(doc, dict) or not isinstance(doc.get("cycles"), dict):
            raise InputError(f"manifest {path} needs an object {{\"cycles\": {{name: [files]}}}}")
        station = doc.get("station", "")
        if not isinstance(station, str | int | float) or isinstance(station, bool):
            raise InputError(f"manifest {path}: \"station\" must be a name, not {station!r}")
        for k, v in doc["cycles"].items():
            if not isinstance(v, list):
                raise InputError(f"manifest {path}: cycle {k!r} must be a list of file names, "
                                 f"not {type(v).__name__} {v!r}"[:300])
            raw[str(k)] = (str(station), v)
    else:
        try:
            fmt = "ascii.ecsv" if path.lower().endswith(".ecsv") else "ascii.csv"
            t = Table.read(path, format=fmt)
        except Exception as exc:
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise InputError(f"manifest {path} cannot be read as a table: {msg}") from None
        for col in ("file", "cycle"):
            if col not in t.colnames:
                raise InputError(f"manifest {path} has no column {col!r} (columns: "
                                 f"{', '.join(t.colnames) or 'none'})")
        for i, row in enumerate(t):
            if np.ma.is_masked(row["cycle"]) or np.ma.is_masked(row["file"]):
                raise InputError(f"manifest {path}: row {i + 1} has an empty file or cycle")
            name = str(row["cycle"])
            station = str(row["station"]) if "station" in t.colnames else ""
            raw.setdefault(name, (station, []))[1].append(str(row["file"]))
    cycles = []
    for name, (station, files) in raw.items():
        if not name.strip():
            raise InputError(f"manifest {path}: a cycle has an empty name")
        if not files:
            raise InputError(f"manifest {path}: cycle {name!r} names no file")
        resolved, notes = [], []
        for f in files:
            r = resolve(f, name)
            if r in resolved:
                notes.append(f"{os.path.basename(r)} named twice: used once")
                continue
            resolved.append(r)
        cycles.append(Cycle(name=name, station=station, files=resolved, notes=notes))
    if not cycles:
        raise InputError(f"manifest {path} names no cycle")
    return cycles


# --------------------------------------------------------------------------------------------
# tasks (plain functions of plain data, so that any worker can run them)
# --------------------------------------------------------------------------------------------

def campaign_options(options=None):
    """The chain options of a campaign: a :class:`~zenith_astrometry.chain.ChainOptions`,
    or the dict ``{"prepare": {...}, "solve": {...}}`` of :func:`zenith_astrometry.stage.
    prepare_frame` / :func:`~zenith_astrometry.stage.solve_cycle` keyword arguments."""
    from zenith_astrometry import chain, stage

    if isinstance(options, chain.ChainOptions):
        return options
    options = dict(options or {})
    prep = dict(options.get("prepare", {}))
    solve = dict(options.get("solve", {}))
    prep.pop("keep_data", None)
    return stage.options(**{**prep, **solve})


def _extract_task(path: str, opts):
    """One frame through the chain's per-frame part: ``(path, FrameStars | None, reason)``."""
    from zenith_astrometry import chain

    c0 = _time.process_time()
    try:
        fs = chain.reduce_frame(path, opts, keep_data=False)
        fs.identification["cpu_s"] = _time.process_time() - c0
        return path, fs, None
    except (ZenithError, OSError, ValueError) as exc:
        return path, None, str(exc) or type(exc).__name__


def _solve_task(cycle: Cycle, extracted: list, out_dir: str, opts) -> dict:
    """Solve one cycle from its reduced frames and write its outputs: the chain's
    :func:`~zenith_astrometry.chain.solve_cycle` and :func:`~zenith_astrometry.chain.
    write_cycle`, the cycle folder written as one transaction."""
    from zenith_astrometry import chain, validate

    t0 = _time.perf_counter()
    c0 = _time.process_time()
    skipped = list(cycle.skipped) + [{"file": p, "reason": r}
                                     for p, f, r in extracted if f is None]
    frames = [f for _, f, _ in extracted if f is not None]
    record = {"cycle": cycle.name, "station": cycle.station, "n_frames": len(cycle.files),
              "files": list(cycle.files), "skipped": skipped, "notes": list(cycle.notes)}
    if not frames:
        why = "; ".join(f"{os.path.basename(k['file'])}: {k['reason']}" for k in skipped)
        record.update(status="failed", reason=f"no frame of the cycle could be used ({why})",
                      wall_s=_time.perf_counter() - t0)
        return record
    try:
        result = chain.solve_cycle(frames, opts, skipped=skipped)
        cdir = os.path.join(out_dir, cycle.folder or validate.safe_name(cycle.name))
        # one transaction per cycle folder: complete or absent, never half-written
        with atomic.output_folder(cdir, overwrite=True, lock=False, owner="campaign") as tx:
            chain.write_cycle(result, str(tx.path), opts)
        summ = result.summary()
        record.update(status="ok", reason=None, summary=summ, out_dir=cdir,
                      skipped=result.skipped)
        if summ.get("register_station"):     # the register's name replaces the station key
            record["station"] = summ["register_station"]
    except ZenithError as exc:
        record.update(status="failed", reason=str(exc))
    record["wall_s"] = _time.perf_counter() - t0
    # CPU seconds of this task and of the frames' extraction tasks (benchmarks: how many
    # cores the campaign actually obtained)
    record["cpu_s"] = _time.process_time() - c0
    record["extract_cpu_s"] = float(sum(f.identification.get("cpu_s", 0.0) for f in frames))
    return record


# --------------------------------------------------------------------------------------------
# the campaign
# --------------------------------------------------------------------------------------------

def _progress(total, desc, enabled):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, file=sys.stderr, disable=not enabled, unit="task")


#: where the LocalCluster's diagnostics dashboard listens unless the user names an address:
#: this machine only, on a free port (so that two campaigns never clash over port 8787)
DASHBOARD_DEFAULT = "127.0.0.1:0"


def _make_client(workers, scheduler, dashboard=None):
    """A dask.distributed Client: the scheduler at ``scheduler`` or a LocalCluster.

    The LocalCluster's scheduler, workers and dashboard bind 127.0.0.1 (the dashboard has no
    authentication); ``dashboard`` names another address (e.g. ``":8787"`` for every
    interface), ``"none"`` switches it off."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:  # pragma: no cover - the `dask` extra
        raise InputError("campaigns on workers need dask.distributed: "
                         "pip install 'zenith-astrometry[dask]'") from None
    if scheduler:
        try:
            return Client(scheduler, timeout="10s"), None
        except OSError as exc:
            raise InputError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
    import dask

    # the workers' statistical profiler samples every task every 10 ms: CPU the reduction
    # can use (the dashboard still shows tasks and progress)
    with dask.config.set({"distributed.worker.profile.enabled": False}):
        dash = DASHBOARD_DEFAULT if dashboard is None else str(dashboard)
        try:
            cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1,
                                   processes=True, host="127.0.0.1",
                                   dashboard_address=None if dash.lower() == "none" else dash,
                                   env=dict(BLAS_ENV), silence_logs=logging.ERROR)
        except Exception as exc:  # a worker that cannot start, an address in use, …
            log.debug("LocalCluster failed", exc_info=True)
            raise ZenithError(f"cannot start the local Dask cluster of {int(workers)} "
                              f"worker(s) ({_reason(exc)}); --workers 0 runs the campaign "
                              "serially") from None
    return Client(cluster), cluster


def _reason(exc: BaseException) -> str:
    """One line saying why a frame or a cycle failed (the type for unexpected errors)."""
    if isinstance(exc, ZenithError):
        text = str(exc)
    elif isinstance(exc, OSError) and exc.strerror:
        text = f"{exc.strerror}" + (f": {exc.filename}" if exc.filename else "")
    else:
        text = f"{type(exc).__name__}: {exc}"
    lines = text.strip().splitlines()
    return lines[0] if lines else type(exc).__name__


def _extract_safely(path: str, options: dict):
    """:func:`_extract_task`, but any error of one frame (an unreadable file, a library
    failing on odd data) skips that frame with its reason instead of failing its cycle."""
    try:
        return _extract_task(path, options)
    except Exception as exc:  # one bad frame must not stop the batch
        log.debug("frame %s failed", path, exc_info=True)
        return path, None, _reason(exc)


def _solve_safely(cycle: Cycle, extracted: list, out_dir: str, options: dict) -> dict:
    """:func:`_solve_task`; an unexpected error fails this cycle only, with its reason."""
    try:
        return _solve_task(cycle, extracted, out_dir, options)
    except Exception as exc:  # one bad cycle must not stop the batch
        log.debug("cycle %s failed", cycle.name, exc_info=True)
        return _failed_record(cycle, _reason(exc))


def _failed_record(cycle: Cycle, reason: str) -> dict:
    return {"cycle": cycle.name, "station": cycle.station, "n_frames": len(cycle.files),
            "files": list(cycle.files), "skipped": list(cycle.skipped),
            "notes": list(cycle.notes), "status": "failed", "reason": reason}


def scan_frames(files, instrument=None) -> tuple[list[FrameHeaderInfo], list[dict]]:
    """:func:`header_info` of every file; a frame whose header cannot be read is left out
    with its reason (``{"file", "reason"}``) instead of stopping the campaign."""
    infos, skipped = [], []
    for f in files:
        try:
            infos.append(header_info(f, instrument))
        except Exception as exc:  # a bad frame must not stop the batch
            log.debug("header of %s failed", f, exc_info=True)
            skipped.append({"file": f, "reason": _reason(exc)})
    return infos, skipped


def prepare_cycles(cycles: list[Cycle]) -> None:
    """Give each cycle a safe, unique folder name and leave out duplicated frames.

    A frame whose bytes equal those of an earlier frame of the same cycle (the same frame
    under two names) is skipped with its reason: counted twice it would shrink σ. A frame
    shared by two cycles is noted.
    """
    from zenith_astrometry import validate

    folders = validate.unique_names([c.name for c in cycles], "cycle name",
                                    reserved=RESERVED_NAMES, fallback="cycle")
    digests: dict[str, str | None] = {}
    owner: dict[str, str] = {}
    for c, folder in zip(cycles, folders, strict=True):
        c.folder = folder
        if folder != c.name:
            c.notes.append(f"written to the folder {folder!r} (the name is not a safe "
                           "folder name)")
        seen: dict[str, str] = {}
        keep = []
        for f in c.files:
            if f not in digests:
                try:
                    digests[f] = validate.content_digest(f) if os.path.isfile(f) else None
                except OSError:
                    digests[f] = None
            d = digests[f]
            if d is not None and d in seen:
                c.skipped.append({"file": f, "reason": f"the same frame as "
                                  f"{os.path.basename(seen[d])} (identical content): used "
                                  "once, counted twice it would shrink the σ"})
                continue
            if d is not None:
                seen[d] = f
                if d in owner and owner[d] != c.name:
                    c.notes.append(f"{os.path.basename(f)} is also a frame of cycle "
                                   f"{owner[d]!r}")
                owner.setdefault(d, c.name)
            keep.append(f)
        c.files = keep


#: top-level names of a campaign's output folder (no cycle folder may take them)
RESERVED_NAMES = ("cycles.ecsv", "cycles.csv", "campaign.json", "fix_vs_time.png",
                  "nights.json", "nights.csv", atomic.MARKER)


def expected_bytes(cycles: list[Cycle]) -> int:
    """A campaign's output size, estimated: the annotated copies (about the inputs' size,
    with star tables and sidecars) plus 1 MB per cycle."""
    total = 0
    for c in cycles:
        for f in c.files:
            try:
                total += os.path.getsize(f)
            except OSError:
                pass
    return int(1.2 * total) + (1 << 20) * len(cycles)


def run_campaign(cycles: list[Cycle], out_dir: str, *, workers: int = 1,
                 scheduler: str | None = None, progress: bool = True,
                 options: dict | None = None, overwrite: bool = False,
                 dashboard: str | None = None, skipped_files=None, extract=None,
                 extra: dict | None = None) -> dict:
    """Reduce the cycles of a campaign and write the per-cycle table and plot.

    Parameters
    ----------
    cycles : the cycles (:func:`group_cycles` or :func:`read_manifest`).
    out_dir : output folder: one sub-folder per cycle (annotated frames, ``fix.json``),
        ``cycles.ecsv`` / ``cycles.csv`` (one row per cycle), ``campaign.json`` and
        ``fix_vs_time.png``. Written as one transaction (:func:`atomic.output_folder`):
        checked before any computation, each cycle folder complete or absent, the whole
        moved in at the end; an interrupted campaign leaves the folder as it was.
    workers : worker processes of the LocalCluster; 0 runs the same tasks serially in this
        process (no Dask).
    scheduler : address of an existing dask.distributed scheduler (overrides ``workers``).
    progress : tqdm progress bars on stderr.
    options : :class:`~zenith_astrometry.chain.ChainOptions` (or the dict of
        :func:`campaign_options`).
    overwrite : replace an earlier run's results in ``out_dir``.
    dashboard : address of the LocalCluster's dashboard (default 127.0.0.1 on a free port;
        ``"none"``: no dashboard).
    skipped_files : frames left out before grouping (:func:`scan_frames`), reported in the
        summary.
    extract : the per-frame task: called as ``extract(path, options)``, it returns the
        triple (path, FrameStars or None, reason); default: the chain's
        :func:`~zenith_astrometry.chain.reduce_frame`. The re-solve of stored star tables
        (:func:`zenith_astrometry.starcache.resolve`) gives its own (picklable for Dask
        workers).
    extra : more keys of the summary (e.g. ``resolved_from``, ``notes`` of a re-solve).

    Returns
    -------
    dict : the campaign summary (also written to ``campaign.json``; keys in docs/cli.md).
    """
    options = campaign_options(options)
    prepare_cycles(cycles)
    files = sorted({f for c in cycles for f in c.files})
    try:
        with atomic.output_folder(out_dir, overwrite=overwrite, owner="campaign",
                                  expected_bytes=expected_bytes(cycles), inputs=files) as tx:
            summary = _run(cycles, files, str(tx.path), workers, scheduler, progress,
                           options, dashboard, tx, extract or _extract_safely)
            summary["skipped_files"] = list(skipped_files or [])
            summary.update(extra or {})
            if summary["n_ok"] == 0:
                # a failed run: the transaction is dropped, an earlier run's results in
                # --out stay exactly as they were (the summary still names every failure)
                raise _NothingSolved(summary)
            _write_json(os.path.join(tx.path, "campaign.json"), summary)
    except _NothingSolved as exc:
        summary = exc.summary
        summary.update(table=None, plot=None, exchange=None, geojson=None, reports={},
                       written=False, nights=None)
        for r in summary["cycles"]:
            if "out_dir" in r:
                r["out_dir"] = None
        return summary
    summary["written"] = True
    return summary


class _NothingSolved(Exception):
    def __init__(self, summary):
        super().__init__("no cycle could be solved")
        self.summary = summary


def _run(cycles, files, out_dir, workers, scheduler, progress, options, dashboard, tx,
         extract):
    t0 = _time.perf_counter()
    records: list[dict] = []
    startup = 0.0
    if scheduler is None and int(workers) <= 0:
        mode = "serial"
        with _progress(len(files) + len(cycles), "campaign", progress) as bar:
            extracted = {}
            for f in files:
                extracted[f] = extract(f, options)
                tx.checkpoint("extract")
                bar.update(1)
            for c in cycles:
                records.append(_solve_safely(c, [extracted[f] for f in c.files], out_dir,
                                             options))
                tx.checkpoint("write")
                bar.update(1)
    else:
        from dask.distributed import as_completed

        client, cluster = _make_client(workers, scheduler, dashboard)
        startup = _time.perf_counter() - t0
        mode = f"dask:{scheduler}" if scheduler else f"dask:LocalCluster({int(workers)})"
        try:
            n_workers = len(client.scheduler_info().get("workers", {}))
            log.info("campaign on %s with %d workers", mode, n_workers)
            ext = {f: client.submit(extract, f, options, key=f"extract-{i}-{f}",
                                    pure=False)
                   for i, f in enumerate(files)}
            solves = {client.submit(_solve_safely, c, [ext[f] for f in c.files], out_dir,
                                    options, key=f"solve-{c.folder}", pure=False): c
                      for c in cycles}
            by_name = {}
            with _progress(len(solves), "cycles", progress) as bar:
                for fut in as_completed(list(solves)):
                    c = solves[fut]
                    try:
                        by_name[c.folder] = fut.result()
                    except Exception as exc:  # a worker crash
                        by_name[c.folder] = _failed_record(c, _reason(exc))
                    bar.set_postfix_str(f"{c.name}: {by_name[c.folder]['status']}")
                    bar.update(1)
                    tx.checkpoint("write")
            records = [by_name[c.folder] for c in cycles]
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    # the exchange table, GeoJSON and night reports, from the cycles' folders (still in the
    # transaction's working folder)
    deliverables = _deliverables(records, out_dir) if any(
        r["status"] == "ok" for r in records) else {"exchange": None, "geojson": None,
                                                    "reports": {}}
    nights = _night_means(records, out_dir, tx)
    for r in records:
        if r.get("out_dir"):
            r["out_dir"] = tx.final_path(r["out_dir"])
    wall = _time.perf_counter() - t0
    table = cycle_table(records)
    _write_table(table, out_dir)
    plot = None
    if any(r["status"] == "ok" for r in records):
        plot = os.path.join(out_dir, "fix_vs_time.png")
        refs = {r["station"]: r["summary"]["reference_dov"] for r in records
                if r["status"] == "ok" and r["summary"].get("reference_dov")}
        plot_fix_vs_time(table, plot, reference=refs or None)
    return {
        "n_cycles": len(cycles),
        "n_ok": sum(r["status"] == "ok" for r in records),
        "n_failed": sum(r["status"] != "ok" for r in records),
        "n_frames": len(files),
        "mode": mode,
        "wall_s": wall,
        "startup_s": startup,
        "out_dir": str(tx.final),
        "table": os.path.join(tx.final, "cycles.ecsv"),
        "plot": tx.final_path(plot) if plot else None,
        "exchange": deliverables["exchange"] and tx.final_path(deliverables["exchange"]),
        "geojson": deliverables["geojson"] and tx.final_path(deliverables["geojson"]),
        "reports": {k: tx.final_path(v) for k, v in deliverables["reports"].items()},
        "nights": nights,
        "cycles": [_cycle_json(r) for r in records],
    }


def _night_means(records: list[dict], out_dir: str, tx) -> dict | None:
    """The night means of the solved cycles (:func:`zenith_astrometry.combine.
    combine_fixes` over their ``fix.json``: per station and local night Φ, Λ, ξ, η with
    internal and external σ, and the register's reference DOV compared where the fixes
    carry one), written as ``nights.json`` and ``nights.csv``; None without a solved
    cycle."""
    from zenith_astrometry import combine

    fixes = [os.path.join(r["out_dir"], "fix.json") for r in records
             if r["status"] == "ok" and r.get("out_dir")]
    fixes = [f for f in fixes if os.path.isfile(f)]
    if not fixes:
        return None
    try:
        groups = combine.combine_fixes(fixes)
    except ZenithError as exc:
        log.warning("no night means: %s", exc)
        return None
    for g in groups:      # the cycles' fix.json where they will be
        for c in g["cycles"]:
            if c.get("source"):
                c["source"] = tx.final_path(c["source"])
    paths = combine.write_means(groups, out_dir)
    return {"json": tx.final_path(paths["json"]), "csv": tx.final_path(paths["csv"]),
            "means": groups}


def _deliverables(records: list[dict], out_dir: str) -> dict:
    """The exchange table ``dov.csv``, ``dov.geojson`` and one HTML report per night
    (``report_<YYYY-MM-DD>.html``) of the solved cycles (docs/deliverables.md)."""
    from zenith_astrometry import export, report

    rows = export.campaign_rows([_cycle_json(r) for r in records])
    entries = []
    for r in records:
        if r["status"] != "ok":
            continue
        try:
            with open(os.path.join(r["out_dir"], "fix.json")) as fh:
                doc = json.load(fh)
        except (OSError, ValueError) as exc:
            log.warning("cycle %s: no fix.json for the report: %s", r["cycle"], exc)
            continue
        entries.append(report.CycleEntry(r["cycle"], r.get("station"), doc,
                                         plot_dir=r["out_dir"],
                                         reference=r["summary"].get("reference_dov")))
    return {"exchange": export.write_exchange_csv(rows, os.path.join(out_dir, "dov.csv")),
            "geojson": export.write_geojson(rows, os.path.join(out_dir, "dov.geojson")),
            "reports": report.write_night_reports(out_dir, entries)}


def _cycle_json(r: dict) -> dict:
    s = r.get("summary") or {}
    return {
        "cycle": r["cycle"], "station": r.get("station"), "status": r["status"],
        "reason": r.get("reason"), "n_frames": r.get("n_frames"),
        "n_used": s.get("n_frames"), "skipped": r.get("skipped", []),
        "notes": r.get("notes", []),
        "time_utc": s.get("time_utc"),
        "lat_deg": s.get("lat_deg"), "lon_deg": s.get("lon_deg"),
        "sigma_lat_arcsec": s.get("sigma_lat_arcsec"),
        "sigma_lon_arcsec": s.get("sigma_lon_arcsec"),
        "xi_arcsec": s.get("xi_arcsec"), "eta_arcsec": s.get("eta_arcsec"),
        "sigma_xi_arcsec": s.get("sigma_xi_arcsec"),
        "sigma_eta_arcsec": s.get("sigma_eta_arcsec"),
        "n_stars": s.get("n_stars"), "n_rejected": s.get("n_rejected"),
        "rms_px": s.get("rms_px"), "corr_lat_lon": s.get("corr_lat_lon"),
        "sigma_xi_total_arcsec": s.get("sigma_xi_total_arcsec"),
        "sigma_eta_total_arcsec": s.get("sigma_eta_total_arcsec"),
        "geodetic_lat_deg": s.get("geodetic_lat_deg"),
        "geodetic_lon_deg": s.get("geodetic_lon_deg"), "height_m": s.get("height_m"),
        "reference_dov": s.get("reference_dov"),
        "out_dir": r.get("out_dir"), "wall_s": r.get("wall_s"),
        "cpu_s": (r.get("cpu_s") or 0.0) + (r.get("extract_cpu_s") or 0.0),
    }


#: columns of the per-cycle table, with units
TABLE_COLUMNS = [
    ("cycle", None), ("station", None), ("status", None), ("time_utc", None),
    ("n_frames", None), ("n_used", None), ("lat_deg", "deg"), ("sigma_lat_arcsec", "arcsec"),
    ("lon_deg", "deg"), ("sigma_lon_arcsec", "arcsec"), ("xi_arcsec", "arcsec"),
    ("sigma_xi_arcsec", "arcsec"), ("eta_arcsec", "arcsec"), ("sigma_eta_arcsec", "arcsec"),
    ("n_stars", None), ("n_rejected", None), ("rms_px", "pix"), ("reason", None),
]


def cycle_table(records: list[dict]) -> Table:
    """The per-cycle table (Φ, Λ, ξ, η with σ, star counts, rms) of campaign records."""
    rows = [_cycle_json(r) for r in records]
    cols = {}
    for name, unit in TABLE_COLUMNS:
        vals = [row.get(name) for row in rows]
        if unit is not None or name in ("n_frames", "n_used", "n_stars", "n_rejected"):
            arr = np.array([np.nan if v is None else float(v) for v in vals])
            if unit is None:
                arr = np.array([-1 if not np.isfinite(v) else int(v) for v in arr])
            cols[name] = arr
        else:
            cols[name] = np.array(["" if v is None else str(v) for v in vals], dtype=str)
    t = Table(cols)
    for name, unit in TABLE_COLUMNS:
        if unit:
            t[name].unit = unit
    t.meta["comments"] = ["zenith_astrometry campaign: one row per cycle",
                          "sigma_lon_arcsec and eta are on the sky (x cos(lat)); "
                          "-1 / nan where a cycle failed"]
    return t


def _write_table(table: Table, out_dir: str) -> None:
    for name, fmt in (("cycles.ecsv", "ascii.ecsv"), ("cycles.csv", "ascii.csv")):
        atomic.write_table(table, os.path.join(out_dir, name), fmt)


def _write_json(path: str, doc: dict) -> None:
    atomic.write_json(path, doc)


def plot_fix_vs_time(table: Table, path: str, reference: dict | None = None) -> None:
    """ξ and η per cycle against time: :func:`zenith_astrometry.plots.plot_dov_time_series`
    (kept here as an alias for one release)."""
    from zenith_astrometry import plots

    plots.plot_dov_time_series(table, path, reference=reference)
