"""Inputs from outside the frames: GNSS event times, tiltmeter series, the station register.

Observatories often log what the frame headers lack or get wrong: the GNSS time of each
exposure (an event log of the camera's shutter signal) and a tiltmeter series recorded
apart from the camera. This module reads them (formats in docs/deliverables.md) and turns
them, with the station register (:mod:`zenith_astrometry.stations`), into overrides of a
frame's metadata before it is reduced (:class:`FrameInputs`):

* :func:`read_event_log` → :class:`EventLog`: per frame file name the UTC instant of
  mid-exposure (or of the exposure start, converted with the header's ``EXPTIME``);
* :func:`read_tilt_series` → :class:`TiltSeries`: raw tiltmeter readings (arcsec) against UTC,
  linearly interpolated to a frame's mid-exposure and corrected by the instrument file's
  ``[tiltmeter]`` table exactly as the header's ``TILTX``/``TILTY`` are (docs/frames.md);
* :meth:`FrameInputs.apply` applies station, then time, then tilt (the tilt at the corrected
  time) to a :class:`~zenith_astrometry.frames.FrameData`.

Times: ISO 8601 (``2024-03-01T18:30:00.125``), in UTC unless the file says otherwise
(``scale`` = ``utc``, ``tai``, ``gps`` or ``tt``). Tilts in arcsec along the sensor's
+x/+y in the same convention as ``TILTX``/``TILTY`` (docs/frames.md).
"""

from __future__ import annotations

import csv
import logging
import os
from dataclasses import dataclass, field

import numpy as np

from zenith_astrometry.exceptions import InputError

log = logging.getLogger(__name__)

__all__ = ["EventLog", "FrameInputs", "TiltSeries", "read_event_log", "read_tilt_series"]

#: a frame's mid-exposure may lie this far (s) beyond the ends of a tilt series
TILT_EXTRAPOLATE_S = 0.0
#: the GNSS time of a frame and its header time further apart than this (s) are logged
TIME_WARN_S = 1.0


def _to_utc(values, scale, src):
    from astropy.time import Time, TimeDelta

    scale = str(scale).lower()
    try:
        if scale == "gps":
            # a GPS clock reads TAI − 19 s: the instant it reads G is TAI G + 19 s
            t = Time(list(values), format="isot", scale="tai") + TimeDelta(19.0, format="sec")
        elif scale in ("utc", "tai", "tt"):
            t = Time(list(values), format="isot", scale=scale)
        else:
            raise InputError(f"{src}: unknown time scale {scale!r} (utc, tai, gps, tt)")
    except ValueError:
        for k, v in enumerate(values):
            try:
                Time(v, format="isot", scale="utc")
            except ValueError:
                raise InputError(f"{src}: cannot read the time {v!r} (data row {k + 1}) as "
                                 "ISO 8601, e.g. 2024-03-01T18:30:00.125") from None
        raise InputError(f"{src}: cannot read the times as ISO 8601") from None
    return t.utc


def _rows(path, required):
    if not os.path.isfile(path):
        raise InputError(f"{path} does not exist")
    with open(path, newline="", encoding="utf-8") as fh:
        lines = [ln for ln in fh if ln.strip() and not ln.lstrip().startswith("#")]
    reader = csv.DictReader(lines, skipinitialspace=True)
    cols = [c.strip() for c in (reader.fieldnames or [])]
    missing = [c for c in required if c not in cols]
    if missing:
        raise InputError(f"{path}: needs the column(s) {missing} (has {cols})")
    rows = []
    for i, row in enumerate(reader, start=2):
        if None in row:
            raise InputError(f"{path}: row {i}: more values than columns")
        rows.append((i, {k.strip(): (v or "").strip() for k, v in row.items()}))
    if not rows:
        raise InputError(f"{path}: no rows")
    return rows


@dataclass
class EventLog:
    """GNSS event times per frame file name (the base name, compared exactly).

    ``times`` maps name → astropy ``Time`` (UTC); ``instant`` is ``"mid"`` (the time is
    mid-exposure) or ``"start"`` (the exposure start: mid = start + EXPTIME/2).
    """

    times: dict
    instant: str = "mid"
    path: str = "event log"

    def mid_exposure(self, frame):
        """The mid-exposure UTC instant of a FrameData from the log, or None when the log
        does not list its file."""
        from astropy.time import TimeDelta

        t = self.times.get(os.path.basename(str(frame.path)))
        if t is None:
            return None
        if self.instant == "start":
            if frame.exptime is None:
                raise InputError(f"{frame.path}: the event log {self.path} gives the exposure "
                                 "start but the frame has no EXPTIME")
            t = t + TimeDelta(float(frame.exptime) / 2.0, format="sec")
        return t


def read_event_log(path, *, instant: str = "mid", scale: str | None = None) -> EventLog:
    """Read a GNSS event log: CSV with columns ``file`` and ``utc`` (ISO 8601).

    An optional column ``instant`` (``mid`` or ``start``, the same on every row) and a
    comment line ``# scale: gps`` (or ``scale=``) override the arguments. File names are
    compared by base name; a name listed twice is an error.
    """
    path = os.fspath(path)
    rows = _rows(path, ("file", "utc"))
    scale = scale or _comment_scale(path) or "utc"
    instants = {r["instant"] for _, r in rows if r.get("instant")}
    if len(instants) > 1:
        raise InputError(f"{path}: the instant column mixes {sorted(instants)}")
    if instants:
        instant = instants.pop()
    if instant not in ("mid", "start"):
        raise InputError(f"{path}: instant must be 'mid' or 'start', not {instant!r}")
    names = []
    for i, r in rows:
        if not r["file"] or not r["utc"]:
            raise InputError(f"{path}: row {i}: file and utc must not be empty")
        names.append(os.path.basename(r["file"]))
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise InputError(f"{path}: frame {sorted(dup)[0]!r} is listed twice")
    times = _to_utc([r["utc"] for _, r in rows], scale, path)
    return EventLog(times=dict(zip(names, times, strict=True)), instant=instant, path=path)


def _comment_scale(path):
    with open(path, encoding="utf-8") as fh:
        for ln in fh:
            s = ln.strip()
            if s.startswith("#"):
                body = s.lstrip("#").strip().lower().replace("=", ":")
                if body.startswith("scale:"):
                    return body.split(":", 1)[1].strip()
    return None


@dataclass
class TiltSeries:
    """Raw tiltmeter readings (arcsec) against time: ``seconds`` (s after ``t0``, an
    astropy Time in UTC), strictly increasing."""

    t0: object
    seconds: np.ndarray
    tilt_x: np.ndarray
    tilt_y: np.ndarray
    path: str = "tilt series"
    max_gap_s: float | None = None

    def at(self, time) -> tuple[float, float]:
        """Raw readings linearly interpolated to ``time`` (astropy Time).

        Raises InputError when ``time`` lies outside the series, or between two samples
        further apart than ``max_gap_s``.
        """
        s = float((time.utc - self.t0).to_value("s"))
        if s < self.seconds[0] - TILT_EXTRAPOLATE_S or s > self.seconds[-1] + \
                TILT_EXTRAPOLATE_S:
            raise InputError(f"{time.utc.isot} lies outside the tilt series {self.path} "
                             f"({self.t0.isot} to {_iso(self.t0, self.seconds[-1])})")
        k = int(np.clip(np.searchsorted(self.seconds, s), 1, len(self.seconds) - 1))
        gap = self.seconds[k] - self.seconds[k - 1]
        if self.max_gap_s is not None and gap > self.max_gap_s:
            raise InputError(f"{time.utc.isot} falls in a gap of {gap:.0f} s of the tilt "
                             f"series {self.path} (more than {self.max_gap_s:g} s)")
        return (float(np.interp(s, self.seconds, self.tilt_x)),
                float(np.interp(s, self.seconds, self.tilt_y)))


def _iso(t0, seconds):
    from astropy.time import TimeDelta

    return (t0 + TimeDelta(float(seconds), format="sec")).isot


def read_tilt_series(path, *, scale: str | None = None,
                     max_gap_s: float | None = 60.0) -> TiltSeries:
    """Read a tiltmeter series: CSV with columns ``utc`` (ISO 8601), ``tilt_x``, ``tilt_y``
    (raw readings, arcsec). Times must increase strictly; ``# scale: …`` as for
    :func:`read_event_log`. ``max_gap_s``: a frame between two samples further apart is an
    error (None: no limit)."""
    path = os.fspath(path)
    rows = _rows(path, ("utc", "tilt_x", "tilt_y"))
    scale = scale or _comment_scale(path) or "utc"
    vals = []
    for i, r in rows:
        try:
            vals.append((float(r["tilt_x"]), float(r["tilt_y"])))
        except ValueError:
            raise InputError(f"{path}: row {i}: tilt_x, tilt_y must be numbers "
                             f"(arcsec), not {r['tilt_x']!r}, {r['tilt_y']!r}") from None
    t = _to_utc([r["utc"] for _, r in rows], scale, path)
    sec = np.asarray((t - t[0]).to_value("s"), float)
    v = np.asarray(vals, float)
    if not np.all(np.isfinite(v)):
        raise InputError(f"{path}: tilt values must be finite")
    if len(sec) > 1 and not np.all(np.diff(sec) > 0):
        k = rows[int(np.argmin(np.diff(sec))) + 1][0]
        raise InputError(f"{path}: row {k}: times must increase strictly")
    return TiltSeries(t0=t[0], seconds=sec, tilt_x=v[:, 0], tilt_y=v[:, 1], path=path,
                      max_gap_s=max_gap_s)


@dataclass
class FrameInputs:
    """What a user gives besides the frames, applied to each frame before its reduction.

    Attributes
    ----------
    register : a :class:`~zenith_astrometry.stations.Register` (or its path), or None.
    station : the station name for every frame (``--station``), or None.
    events : an :class:`EventLog` (or its path), or None.
    tilts : a :class:`TiltSeries` (or its path), or None.
    tiltmeter : the instrument file's :class:`~zenith_astrometry.frames.Tiltmeter` (the
        correction of raw readings), default the identity.
    """

    register: object = None
    station: str | None = None
    events: object = None
    tilts: object = None
    tiltmeter: object = None
    notes: list = field(default_factory=list)

    def __post_init__(self):
        from zenith_astrometry.stations import load_register

        if self.register is not None:
            self.register = load_register(self.register)
        elif self.station:
            raise InputError("--station needs a station register (--stations FILE)")
        if self.events is not None and not isinstance(self.events, EventLog):
            self.events = read_event_log(self.events)
        if self.tilts is not None and not isinstance(self.tilts, TiltSeries):
            self.tilts = read_tilt_series(self.tilts)

    @classmethod
    def from_options(cls, stations=None, station=None, events=None, tilts=None):
        """From file paths (the CLI's ``--stations``, ``--station``, ``--events``,
        ``--tilts``); None when none is given."""
        if not any((stations, station, events, tilts)):
            return None
        return cls(register=stations, station=station, events=events, tilts=tilts)

    @property
    def empty(self) -> bool:
        return self.register is None and self.events is None and self.tilts is None

    def apply(self, frame, tiltmeter=None):
        """Apply station, GNSS time and tilt (in that order) to a FrameData; returns the
        register Station or None. Notes go to ``frame.notes``. ``tiltmeter`` (the
        instrument's :class:`~zenith_astrometry.frames.Tiltmeter`) corrects the series'
        raw readings when :attr:`tiltmeter` is not set."""
        station = None
        if self.register is not None:
            station = self.register.apply(frame, name=self.station)
        if self.events is not None:
            t = self.events.mid_exposure(frame)
            if t is None:
                log.warning("%s is not in the event log %s: the header's time is used",
                            os.path.basename(str(frame.path)), self.events.path)
                frame.notes.append("not in the GNSS event log: header time used")
            else:
                if frame.time is not None:
                    dt = float((t - frame.time).to_value("s"))
                    frame.notes.append(f"time from the GNSS event log ({dt:+.3f} s from the "
                                       "header's)")
                    if abs(dt) > TIME_WARN_S:
                        log.warning("%s: the GNSS event time is %+.3f s from the header's",
                                    os.path.basename(str(frame.path)), dt)
                else:
                    frame.notes.append("time from the GNSS event log")
                frame.time = t
        if self.tilts is not None:
            if frame.time is None:
                raise InputError(f"{frame.path}: no time to interpolate the tilt series at")
            rx, ry = self.tilts.at(frame.time)
            tm = self.tiltmeter if self.tiltmeter is not None else tiltmeter
            if tm is None:
                from zenith_astrometry.frames import Tiltmeter

                tm = Tiltmeter.from_table({})
            tx, ty = tm.correct(rx, ry)
            frame.tilt_x_arcsec, frame.tilt_y_arcsec = float(tx), float(ty)
            frame.notes.append(f"tilt from the series {os.path.basename(self.tilts.path)} "
                               f"at mid-exposure: {float(tx):+.3f}″, {float(ty):+.3f}″")
        return station
